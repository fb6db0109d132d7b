import pytest

from transfusor_env import LABELS, Label


def test_twelve_classes_in_fixed_order():
    assert len(LABELS) == 12
    assert LABELS[0] == "car-left-less"
    assert LABELS[-1] == "truck-right-over"
    assert [Label.from_index(i).index for i in range(12)] == list(range(12))


def test_parse_accepts_paper_aliases():
    assert Label.parse("car-left-high") == Label("car", "left", "over")
    assert str(Label.parse("Truck-Right-low")) == "truck-right-less"


@pytest.mark.parametrize("text", ["bus-left-over", "car-up-over", "car-left", "car-left-wild"])
def test_bad_label_names_the_valid_choices(text):
    with pytest.raises(ValueError, match="valid choices|one of"):
        Label.parse(text)
