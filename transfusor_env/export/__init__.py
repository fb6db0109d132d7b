"""Exports of episodes to other simulators' formats (OpenSCENARIO / OpenDRIVE)."""
