"""The command line: one parsing style (dataclass configs through `modattn_data.config`), errors
turned into messages and exit codes by `modattn_data.cli` alone."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from modattn_data import cli
from modattn_data.config import parse_config
from modattn_data.errors import ConfigError, DatasetError


@dataclass
class _Options:
    out: Path | None = None
    sim: bool = False
    camera_size: int | None = None
    episodes: list[int] | None = None
    cameras: list[str] = field(default_factory=lambda: ["workspace"])


def test_parse_config_reads_unix_style_options():
    cfg = parse_config(_Options, ["--out", "c.json", "--sim", "--camera-size", "64", "--episodes", "3",
                                   "--cameras", "a", "b"])
    assert cfg == _Options(out=Path("c.json"), sim=True, camera_size=64, episodes=[3], cameras=["a", "b"])
    assert parse_config(_Options, ["--sim", "false", "--cameras", "front"]) == _Options(cameras=["front"])
    with pytest.raises(ConfigError, match="camera"):
        parse_config(_Options, ["--camera-size", "big"])
    with pytest.raises(ConfigError, match="--camera-size takes one value"):
        parse_config(_Options, ["--camera-size", "64", "128"])


def test_run_command_turns_errors_into_exit_codes(capsys):
    def fails(argv):
        raise DatasetError("no label.valid; run `modattn-data label` first")

    def interrupted(argv):
        raise KeyboardInterrupt

    assert cli.run_command("modattn-data x", fails, []) == 2
    assert capsys.readouterr().err == "modattn-data x: error: no label.valid; run `modattn-data label` first\n"
    assert cli.run_command("modattn-data x", interrupted, []) == 130
    assert cli.run_command("modattn-data x", lambda argv: 0, []) == 0


def test_unknown_command_and_usage(capsys):
    assert cli.main(["frobnicate"]) == 2
    assert "valid commands: record, calibrate, label, eval, render" in capsys.readouterr().err
    assert cli.main(["--help"]) == 0
    assert "calibrate" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["calibrate", "eval", "render"])
def test_command_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0 and f"modattn-data {name}" in capsys.readouterr().out


def test_command_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["calibrate", "--sim", "--robot", "r2d2", "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("modattn-data calibrate: error: unknown robot 'r2d2'; valid robots: panda")
    assert cli.main(["calibrate", "--robot", "panda", "--out", str(tmp_path / "c.json")]) == 2
    assert "give exactly one source: --sim" in capsys.readouterr().err
    assert cli.main(["calibrate", "--sim", "--robot", "panda", "--camera-view", "top", "--out", str(tmp_path / "c.json")]) == 2
    assert "unknown --camera-view 'top'; valid views: framed, wide" in capsys.readouterr().err
    assert cli.main(["render", "--policy", str(tmp_path / "nope"), "--root", str(tmp_path), "--out", "v.mp4"]) == 2
    assert "modattn-data render: error: --policy" in capsys.readouterr().err
    assert cli.main(["render", "--policy", str(tmp_path), "--root", str(tmp_path), "--out", "v.mp4"]) == 2
    assert "is not a LeRobot dataset" in capsys.readouterr().err
    assert cli.main(["eval", "--policy", str(tmp_path), "--robot", "panda", "--render-samples", "3"]) == 2
    assert "not a saved LeRobot policy" in capsys.readouterr().err


def test_module_errors_config(tmp_path):
    import json

    from modattn_data.eval.module_errors import ModuleErrorsConfig

    with pytest.raises(ConfigError, match="--policy is required"):
        ModuleErrorsConfig(root=tmp_path).validate()
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    with pytest.raises(ConfigError, match="not a policy checkpoint"):
        ModuleErrorsConfig(policy=ckpt, root=tmp_path).validate()
    (ckpt / "config.json").write_text("{}")
    (ckpt / "model.safetensors").write_text("")
    with pytest.raises(ConfigError, match="not a LeRobot dataset"):
        ModuleErrorsConfig(policy=ckpt, root=tmp_path).validate()
    (tmp_path / "meta").mkdir()
    info = {"total_episodes": 20, "features": {"action": {}}}
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="not labelled: run `modattn-data label"):
        ModuleErrorsConfig(policy=ckpt, root=tmp_path).validate()
    info["features"]["label.valid"] = {}
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))
    cfg = ModuleErrorsConfig(policy=ckpt, root=tmp_path)
    cfg.validate()
    assert cfg.episodes == [18, 19]
    with pytest.raises(ConfigError, match=r"--episodes \[25\] are not in"):
        ModuleErrorsConfig(policy=ckpt, root=tmp_path, episodes=[3, 25]).validate()
    # a checkpoint of another robot (Kinova3: 7 joints + gripper) on a 6-joint arm's recording
    from types import SimpleNamespace

    from modattn_data.eval.module_errors import check_state_size

    config = SimpleNamespace(input_features={"observation.state": SimpleNamespace(shape=(8,))})
    check_state_size(config, {"observation.state": {"shape": [8]}}, tmp_path)
    with pytest.raises(ConfigError, match="expects a 8-long observation.state, but .* has 7"):
        check_state_size(config, {"observation.state": {"shape": [7]}}, tmp_path)
