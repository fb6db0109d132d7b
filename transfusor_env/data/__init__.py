"""highD-format recordings -> lane changes -> labelled dataset."""
