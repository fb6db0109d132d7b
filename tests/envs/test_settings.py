import dataclasses

import gymnasium as gym
import pytest

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.envs.settings import (
    CutInSettings,
    SamplerSettings,
    TransfusorSettings,
    knob_rows,
    knobs_table,
    merge_transfusor_config,
)
from transfusor_env.envs.transfusor_highway import TransfusorHighwayEnv

FAST = "TransfusorHighwayFast-v0"


def test_the_default_config_dict_is_generated_from_the_fields():
    defaults = TransfusorSettings.default_config()
    assert TransfusorHighwayEnv.default_config()["transfusor"] == defaults
    assert list(defaults) == [knob.name for knob in dataclasses.fields(TransfusorSettings)]
    assert defaults["cut_in"] == CutInSettings.default_config()
    assert defaults["cut_in"]["trigger_gap"] == [10.0, 40.0]  # a list in the dict, as highway-env spells it
    defaults["cut_in"]["trigger_gap"].append(1.0)  # a new dict each call: nothing shared to corrupt
    assert TransfusorSettings.default_config()["cut_in"]["trigger_gap"] == [10.0, 40.0]
    settings = TransfusorSettings.from_config(TransfusorSettings.default_config())
    assert settings == TransfusorSettings() and settings.cut_in.trigger_gap == (10.0, 40.0)


def test_settings_are_frozen_and_read_as_attributes():
    settings = TransfusorSettings.from_config(
        merge_transfusor_config(
            TransfusorSettings.default_config(), {"share": 0.5, "cut_in": {"trigger_gap": [5, 20]}}
        )
    )
    assert settings.share == 0.5 and settings.cut_in.trigger_gap == (5, 20)
    assert settings.cut_in.measure_after == 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.share = 0.1


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda: CutInSettings(trigger_gap=(30, 10)),
            r'\["cut_in"\]\["trigger_gap"\] must be \[min, max\] with min <= max, got \(30, 10\)',
        ),
        (lambda: CutInSettings(trigger_gap=5), r"\[\"trigger_gap\"\] must be \[min, max\], got 5"),
        (lambda: CutInSettings(enabled=1), r'\["cut_in"\]\["enabled"\] must be True or False, got 1'),
        (lambda: SamplerSettings(per_bin=0), r"\['per_bin'\] must be an int in 1..1024, got 0"),
        (
            lambda: SamplerSettings(speed_bin_width=float("nan")),
            r"speed_bin_width.*must be a finite number",
        ),
        (
            lambda: TransfusorSettings(share=True),
            r'transfusor"\]\["share"\] must be a finite',
        ),
        (lambda: TransfusorSettings(checkpoint=3), r"\[\"checkpoint\"\] must be None or a path/name, got 3"),
        (lambda: TransfusorSettings(label_mix={}), r"label_mix must be None or a non-empty dict"),
        (lambda: TransfusorSettings(checkpoint="cvae"), r"is a cvae checkpoint"),
    ],
)
def test_every_construction_is_checked(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_a_disabled_environment_does_not_need_a_transfusor_checkpoint():
    assert TransfusorSettings(checkpoint="cvae", enabled=False).checkpoint == "cvae"


def test_merge_names_unknown_keys_and_keeps_the_given_values():
    base = TransfusorSettings.default_config()
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['speed'\] in .*\['sampler'\]"):
        merge_transfusor_config(base, {"sampler": {"speed": 1}})
    with pytest.raises(ValueError, match=r"config\[\"transfusor\"\]\['cut_in'\] must be a dict"):
        merge_transfusor_config(base, {"cut_in": True})
    merged = merge_transfusor_config(base, {"cut_in": {"trigger_gap": (0, 5)}})
    assert merged["cut_in"]["trigger_gap"] == (0, 5) and merged["cut_in"]["enabled"] is True
    assert base == TransfusorSettings.default_config()  # the base is not changed


def test_the_table_lists_every_knob_with_its_default_and_meaning():
    rows = knob_rows()
    names = [name for name, _, _ in rows]
    assert "share" in names and "cut_in.trigger_gap" in names and "sampler.per_bin" in names
    assert len(names) == len(TransfusorSettings.default_config()) - 2 + 4 + 5  # two sections opened up
    assert all(meaning for _, _, meaning in rows)
    table = knobs_table()
    assert "| `cut_in.trigger_gap` | `[10.0, 40.0]` | m, " in table
    assert len(table.splitlines()) == len(rows) + 2


def test_the_environment_builds_its_settings_from_the_config_and_its_edits():
    env = gym.make(FAST, config={"transfusor": {"share": 0.5, "sampler": {"per_bin": 2}}}).unwrapped
    assert env.settings.share == 0.5 and env.settings.sampler.per_bin == 2
    assert env.settings is env.settings  # built once
    env.configure({"transfusor": {"cut_in": {"enabled": False}}})
    assert env.settings.share == 0.5 and not env.settings.cut_in.enabled
    env.config["transfusor"]["cut_in"]["trigger_gap"][1] = 20.0  # an edit in place, as highway-env's users do
    assert env.settings.cut_in.trigger_gap == (10.0, 20.0)
    with pytest.raises(ValueError, match=r"\['share'\] must be a finite number|\[\"share\"\] must be"):
        env.configure({"transfusor": {"share": "most"}})
    assert env.config["transfusor"]["share"] == 0.5  # a rejected override changes nothing


def test_the_old_cut_in_gap_name_is_read_as_trigger_gap_with_a_warning():
    base = TransfusorSettings.default_config()
    with pytest.warns(DeprecationWarning, match=r'\["cut_in"\]\["trigger_gap"\]'):
        merged = merge_transfusor_config(base, {"cut_in": {"gap": [5, 20]}})
    assert merged["cut_in"]["trigger_gap"] == [5, 20] and "gap" not in merged["cut_in"]
    with pytest.raises(ValueError, match=r'\["gap"\] and .*\["trigger_gap"\] are both given'):
        merge_transfusor_config(base, {"cut_in": {"gap": [5, 20], "trigger_gap": [5, 20]}})


def test_the_old_cut_in_gap_name_works_in_gym_make_and_in_place():
    with pytest.warns(DeprecationWarning, match="trigger_gap"):
        env = gym.make(FAST, config={"transfusor": {"cut_in": {"gap": [5, 20]}}}).unwrapped
    assert env.settings.cut_in.trigger_gap == (5, 20)
    env.config["transfusor"]["cut_in"]["gap"] = [1, 2]  # in place under the old name: the edit wins
    with pytest.warns(DeprecationWarning, match="trigger_gap"):
        assert env.settings.cut_in.trigger_gap == (1, 2)
    assert "gap" not in env.config["transfusor"]["cut_in"]  # moved to its new name: no warning again
    env.config["transfusor"]["cut_in"].update(gap=[3, 4], trigger_gap=[5, 6])
    with pytest.raises(ValueError, match="are both given"):
        env.settings  # noqa: B018
