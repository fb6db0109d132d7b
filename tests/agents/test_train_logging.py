import importlib.util
from pathlib import Path

import pytest

from transfusor_agents import train as agents_train


def _pretend_tensorboard(monkeypatch, installed: bool) -> None:
    real_find_spec = importlib.util.find_spec

    def find_spec(name, *args, **kwargs):
        if name == "tensorboard":
            return real_find_spec("json") if installed else None
        return real_find_spec(name, *args, **kwargs)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)


def test_tensorboard_logs_only_when_installed_or_asked(monkeypatch):
    out = Path("policy")
    _pretend_tensorboard(monkeypatch, installed=False)
    assert agents_train.tensorboard_folder(out, None) is None
    assert agents_train.tensorboard_folder(out, False) is None
    with pytest.raises(ValueError, match="tensorboard is not installed"):
        agents_train.tensorboard_folder(out, True)
    _pretend_tensorboard(monkeypatch, installed=True)
    assert agents_train.tensorboard_folder(out, None) == str(out / "tensorboard")
    assert agents_train.tensorboard_folder(out, False) is None


def test_asking_for_missing_tensorboard_is_a_one_line_error(monkeypatch, tmp_path, capsys):
    _pretend_tensorboard(monkeypatch, installed=False)
    argv = ["--env", "highway-fast-v0", "--timesteps", "10", "--out", str(tmp_path / "p"), "--tensorboard"]
    assert agents_train.main(argv) == 2
    assert "tensorboard is not installed" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_bad_env_config_is_one_line_naming_the_option(text, tmp_path, capsys):
    argv = ["--env", "highway-fast-v0", "--timesteps", "10", "--out", str(tmp_path / "p")]
    argv += ["--env-config", text]
    assert agents_train.main(argv) == 2
    assert "--env-config" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
