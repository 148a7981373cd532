"""`modattn-data eval`: a policy trained through `lerobot-train` is rolled out in the scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from modattn_data.cli import main as modattn_data

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("eval")
    raw, lab, calib = tmp / "raw", tmp / "lab", tmp / "calib.json"
    assert modattn_data(["record", "--robot", "panda", "--task", "pick", "--episodes", "1",
                         "--root", str(raw), "--camera-size", "48", "--quiet"]) == 0
    assert modattn_data(["calibrate", "--sim", "--robot", "panda", "--camera-size", "48", "--out", str(calib)]) == 0
    assert modattn_data(["label", "--root", str(raw), "--calib", str(calib), "--out", str(lab)]) == 0
    out = tmp / "train"
    proc = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=modattn", "--dataset.repo_id=local/lab", f"--dataset.root={lab}",
         "--dataset.video_backend=pyav", "--policy.device=cpu", "--wandb.enable=false", "--policy.push_to_hub=false",
         "--num_workers=0", "--steps=2", "--batch_size=4", "--save_freq=2", f"--output_dir={out}"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_eval_rolls_out_and_reports(checkpoint, tmp_path, capsys):
    out = tmp_path / "ev"
    assert modattn_data(["eval", "--policy", str(checkpoint), "--robot", "panda", "--episodes", "2",
                         "--max-steps", "12", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "success rate:" in printed and "module errors: TAR3D" in printed
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 2
    assert [e["task"] for e in res["episodes"]] == ["pick", "push"]
    for e in res["episodes"]:
        assert e["steps"] == 12 and isinstance(e["success"], bool)
        # Module errors are real distances to the simulator's truth, in cm: positive and finite.
        assert 0 < e["TAR3D_cm"] < 500 and 0 < e["EE3D_cm"] < 500 and 0 < e["DISP_cm"] < 500
    assert 0.0 <= res["summary"]["success_rate"] <= 1.0


def test_eval_refuses_a_policy_of_another_robot(checkpoint, capsys):
    assert modattn_data(["eval", "--policy", str(checkpoint), "--robot", "ur5e", "--episodes", "1"]) == 2
    assert "trained on another robot" in capsys.readouterr().err


def test_eval_bad_inputs(tmp_path, capsys):
    assert modattn_data(["eval", "--robot", "panda"]) == 2
    assert "--policy is required" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--robot", "panda"]) == 2
    assert "not a saved LeRobot policy" in capsys.readouterr().err
