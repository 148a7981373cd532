"""`lerobot-train --policy.type=modattn` through LeRobot's real entry point and plugin discovery:
record + label a tiny panda dataset (1 episode, 64 px, labelled with the recording's own camera
calibration), train a few steps (the loss must go down), then fine-tune the checkpoint onto a 6-joint
robot with `--policy.path` and frozen modules."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from modattn_data.cli import main as modattn_data
from modattn_data.lerobot_compat import tracking_off
from modattn_train.synthetic import make_synthetic_dataset

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
       "TOKENIZERS_PARALLELISM": "false"}
COMMON = [
    "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(),
    "--policy.push_to_hub=false", "--num_workers=0", "--log_freq=4",
]


def _train(args: list[str], log: Path) -> str:
    exe = BIN / "lerobot-train"
    assert exe.exists(), f"{exe} missing: install lerobot (make setup)"
    proc = subprocess.run([str(exe), *COMMON, *args], env=ENV, capture_output=True, text=True, timeout=600)
    log.write_text(proc.stdout + proc.stderr)
    assert proc.returncode == 0, f"lerobot-train failed (log {log}):\n{(proc.stdout + proc.stderr)[-3000:]}"
    return proc.stdout + proc.stderr


def _losses(log: str) -> list[float]:
    return [float(x) for x in re.findall(r"step:\d+ smpl:\S+ ep:\S+ epch:\S+ loss:([0-9.]+)", log)]


def test_plugin_distribution_is_discoverable():
    names = {d.metadata["Name"] for d in importlib.metadata.distributions()}
    assert "lerobot_policy_modattn" in names, (
        "LeRobot finds the policy through the 'lerobot_policy_modattn' distribution: "
        "pip install -e plugins/lerobot_policy_modattn --no-deps (make setup does this)"
    )


@pytest.mark.slow
def test_lerobot_train_on_recorded_labelled_data_and_transfer(tmp_path):
    raw, lab = tmp_path / "raw", tmp_path / "lab"
    assert modattn_data(["record", "--robot", "panda", "--task", "pick", "--episodes", "1",
                         "--root", str(raw), "--camera-size", "64"]) == 0
    # the recording carries its camera's calibration: no --calib
    assert modattn_data(["label", "--root", str(raw), "--out", str(lab)]) == 0

    out_a = tmp_path / "train_a"
    log = _train([
        "--policy.type=modattn", "--dataset.repo_id=local/lab", f"--dataset.root={lab}",
        "--steps=24", "--batch_size=8", "--save_freq=24", f"--output_dir={out_a}",
        "--policy.hierarchical=false", "--policy.optimizer_lr=1e-3",
    ], tmp_path / "train_a.log")
    losses = _losses(log)
    assert len(losses) == 6, log[-2000:]
    assert losses[-1] < losses[0], f"loss did not go down: {losses}"
    ckpt = out_a / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "policy_preprocessor.json").exists()

    # held-out module errors, overall and per target object
    from modattn_data.eval.module_errors import main as module_errors

    report = tmp_path / "modules.json"
    assert module_errors(["--policy", str(ckpt), "--root", str(lab), "--repo-id", "local/lab",
                             "--episodes", "0", "--json", str(report)]) == 0
    res = json.loads(report.read_text())
    for key in ("TAR3D_err_m", "EE3D_err_m", "TAR2D_attn_peak_acc", "LANG_acc", "CTRL_goal_err_m"):
        assert 0 <= res[key] < 10, (key, res[key])
    (obj, per), = res["per_target"].items()  # one pick episode: one target object
    assert per["frames"] == res["frames"] and abs(per["TAR3D_err_m"] - res["TAR3D_err_m"]) < 1e-6

    # robot B: 6 joints + gripper (state 7); LANG/TAR2D/TAR3D frozen, PROPRIO re-created
    syn = tmp_path / "robot_b"
    make_synthetic_dataset(syn, episodes=2, frames=8, image_size=64, state_dim=7)
    out_b = tmp_path / "train_b"
    _train([
        f"--policy.path={ckpt}", "--dataset.repo_id=local/modattn_synthetic", f"--dataset.root={syn}",
        "--steps=4", "--batch_size=4", "--save_freq=4", f"--output_dir={out_b}",
        '--policy.freeze_modules=["LANG","TAR2D","TAR3D"]',
    ], tmp_path / "train_b.log")
    from modattn_train.modeling_modattn import ModAttnPolicy

    a = ModAttnPolicy.from_pretrained(ckpt)
    b = ModAttnPolicy.from_pretrained(out_b / "checkpoints" / "last" / "pretrained_model")
    assert a.config.robot_state_feature.shape == (8,) and b.config.robot_state_feature.shape == (7,)
    assert b.net.proprio[0].in_features == 7
    for name in ("net.blocks.TAR3D.q.weight", "net.decoders.LANG.0.weight", "net.slots.TAR2D"):
        assert torch.equal(a.state_dict()[name], b.state_dict()[name]), f"frozen {name} changed"
    assert not torch.equal(a.state_dict()["net.blocks.EE3D.q.weight"], b.state_dict()["net.blocks.EE3D.q.weight"])
