"""`modattn-data record --policy CKPT --beta B`: a policy in the loop, the expert's goals recorded,
and the result merged with expert recordings by LeRobot's tools."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from modattn_data.cli import main as modattn_data
from modattn_data.contract import (
    DRIVER_EXPERT,
    DRIVER_POLICY,
    RUNS_FILE,
    SIM_DRIVER,
    SIM_EPISODE_SUCCESS,
    STATE,
    feature_meta,
)
from modattn_data.errors import ConfigError
from modattn_data.lerobot_compat import tracking_off
from modattn_data.record import dagger
from modattn_data.record.recorder import RecordConfig, read_runs, record

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
SIZE = 48  # the tiny checkpoint's camera size


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A ModAttn checkpoint trained 2 steps on one labelled pick episode (as tests/test_eval.py's)."""
    tmp = tmp_path_factory.mktemp("ckpt")
    raw, lab = tmp / "raw", tmp / "lab"
    assert modattn_data(["record", "--robot", "panda", "--task", "pick", "--episodes", "1",
                         "--root", str(raw), "--camera-size", str(SIZE), "--quiet"]) == 0
    assert modattn_data(["label", "--root", str(raw), "--out", str(lab)]) == 0  # the recording's calibration
    out = tmp / "train"
    proc = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=modattn", "--dataset.repo_id=local/lab", f"--dataset.root={lab}",
         "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(), "--policy.push_to_hub=false",
         "--num_workers=0", "--steps=2", "--batch_size=4", "--save_freq=2", f"--output_dir={out}"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def _cfg(root: Path, checkpoint: Path, **kw) -> RecordConfig:
    return RecordConfig(**{**dict(root=str(root), robot="panda", task="all", episodes=2, camera_size=SIZE,
                                  policy=str(checkpoint), quiet=True), **kw})


def _frames(root: Path) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))).reset_index(drop=True)


def _capture(monkeypatch) -> dict:
    """The expert's goals and the policy's actions, per episode, as the DAgger loop computes them."""
    got = {"goals": [], "policy": []}
    real_make, real_goal = dagger.make_expert, dagger.policy_goal

    def make_expert(*args, **kwargs):
        expert = real_make(*args, **kwargs)
        goals, real = [], expert.goal
        got["goals"].append(goals)
        got["policy"].append([])

        def goal():
            g = real()
            goals.append(np.array(g, dtype=np.float32))
            return g

        expert.goal = goal
        return expert

    def policy_goal(*args, **kwargs):
        action, modules = real_goal(*args, **kwargs)
        got["policy"][-1].append(np.array(action, dtype=np.float32))
        return action, modules

    monkeypatch.setattr(dagger, "make_expert", make_expert)
    monkeypatch.setattr(dagger, "policy_goal", policy_goal)
    return got


@pytest.fixture(scope="module")
def mixed(checkpoint, tmp_path_factory):
    """beta 0.5, 2 episodes (pick, push) capped at 20 steps, with the expert's and the policy's
    actions captured."""
    mp = pytest.MonkeyPatch()
    got = _capture(mp)
    try:
        root = record(_cfg(tmp_path_factory.mktemp("dagger") / "mixed", checkpoint, beta=0.5, max_steps=20))
    finally:
        mp.undo()
    return root, got


def test_dagger_records_the_experts_goals(mixed):
    root, got = mixed
    frames = _frames(root)
    assert len(frames) == 40 and sorted(frames["episode_index"].unique()) == [0, 1]
    drivers = frames[SIM_DRIVER].to_numpy()
    assert set(drivers) == {DRIVER_EXPERT, DRIVER_POLICY}  # both drove some steps
    for ep in (0, 1):
        rows = frames[frames["episode_index"] == ep]
        action = np.stack(rows["action"])
        np.testing.assert_array_equal(action, np.stack(got["goals"][ep]))  # the expert's goal, every step
        policy = np.stack(got["policy"][ep])
        assert len(policy) == len(rows)  # the policy was queried every step, also when the expert drove
        by_policy = rows[SIM_DRIVER].to_numpy() == DRIVER_POLICY
        assert np.abs(action[by_policy] - policy[by_policy]).max(axis=1).min() > 0  # not the policy's outputs
        assert rows[SIM_EPISODE_SUCCESS].nunique() == 1
    runs = read_runs(root)
    assert len(runs) == 1 and runs[0]["episode_from"] == 0 and runs[0]["episode_to"] == 2
    params, counts = runs[0]["params"], runs[0]["counts"]
    assert params["beta"] == 0.5 and params["max_steps"] == 20 and Path(params["policy"]).is_dir()
    assert params["noise"] is None and params["seed"] == 0 and params["instructions"] == "train"
    assert counts["episodes"] == 2 and counts["frames"] == 40 and sum(counts["endings"].values()) == 2
    assert counts["endings"]["step_cap"] == 2 - counts["successes"]
    # no run parameter in the feature info: it stays mergeable with expert recordings
    recording = feature_meta(json.loads((root / "meta" / "info.json").read_text())["features"], "recording")
    assert not {"seed", "tasks", "instructions", "noise", "policy", "beta"} & set(recording)


def test_endings_are_counted(checkpoint, tmp_path, monkeypatch, capsys):
    """beta 1 (the expert drives): episode 0 is done; in episode 1 the expert is made to run out of
    sound actions after 10 steps; every step is still the expert's."""
    real_make = dagger.make_expert
    made = []

    def make_expert(*args, **kwargs):
        expert = real_make(*args, **kwargs)
        made.append(expert)
        if len(made) == 2:
            real_reason = expert.failure_reason
            expert.failure_reason = lambda s: "forced" if expert.steps > 10 else real_reason(s)
        return expert

    monkeypatch.setattr(dagger, "make_expert", make_expert)
    root = tmp_path / "ends"
    assert modattn_data(["record", "--robot", "panda", "--task", "pick", "--episodes", "2", "--root", str(root),
                         "--camera-size", str(SIZE), "--policy", str(checkpoint), "--beta", "1",
                         "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "endings: done 1, step cap 0, no sound action 1" in printed and "task done in 1 of 2" in printed
    frames = _frames(root)
    assert (frames[SIM_DRIVER] == DRIVER_EXPERT).all()
    success = frames.groupby("episode_index")[SIM_EPISODE_SUCCESS].agg(["min", "max"])
    assert success.to_dict("list") == {"min": [1, 0], "max": [1, 0]}
    assert (frames["episode_index"] == 1).sum() == 10  # the step without a sound action is not recorded
    counts = read_runs(root)[0]["counts"]
    assert counts["endings"] == {"done": 1, "step_cap": 0, "no_sound_action": 1} and counts["successes"] == 1


def test_policy_drives_with_two_workers_and_resume_checks_the_policy(checkpoint, tmp_path):
    root = record(_cfg(tmp_path / "policy", checkpoint, beta=0.0, max_steps=8, workers=2))
    frames = _frames(root)
    assert len(frames) == 16 and (frames[SIM_DRIVER] == DRIVER_POLICY).all()
    assert read_runs(root)[0]["counts"]["endings"]["step_cap"] == 2
    for change, message in [
        (dict(beta=0.5), "beta: dataset has 0.0, this run asks for 0.5"),
        (dict(policy=None, max_steps=None), "policy: dataset has '"),
        (dict(max_steps=9), "max_steps: dataset has 8, this run asks for 9"),
    ]:
        with pytest.raises(ConfigError, match="cannot resume") as e:
            record(_cfg(root, checkpoint, **{"beta": 0.0, "max_steps": 8, "episodes": 3, "resume": True, **change}))
        assert message in str(e.value)


def test_dagger_merges_with_an_expert_recording_and_labels(mixed, tmp_path):
    """`lerobot-edit-dataset --operation.type=merge` of an expert recording and a DAgger one, then
    `modattn-data label` of the result."""
    dag, _ = mixed
    expert = tmp_path / "expert"
    assert modattn_data(["record", "--robot", "panda", "--task", "pick", "--episodes", "1", "--seed", "3",
                         "--root", str(expert), "--camera-size", str(SIZE), "--quiet"]) == 0
    assert (_frames(expert)[SIM_DRIVER] == DRIVER_EXPERT).all() and (_frames(expert)[SIM_EPISODE_SUCCESS] == 1).all()
    merged = tmp_path / "merged"
    proc = subprocess.run(
        [str(BIN / "lerobot-edit-dataset"), "--new_repo_id=local/merged", f"--new_root={merged}",
         "--operation.type=merge", "--operation.repo_ids=[modattn/panda_pick, modattn/panda_all]",
         f"--operation.roots=[{expert}, {dag}]"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    frames = _frames(merged)
    assert sorted(frames["episode_index"].unique()) == [0, 1, 2]
    assert set(frames[SIM_DRIVER]) == {DRIVER_EXPERT, DRIVER_POLICY}
    assert not (merged / RUNS_FILE).exists()  # LeRobot's tools drop it; the feature info stays
    lab = tmp_path / "lab"
    assert modattn_data(["label", "--root", str(merged), "--out", str(lab)]) == 0
    labelled = _frames(lab)
    assert len(labelled) == len(frames) and np.isfinite(np.stack(labelled["label.ee_pos"])).all()
    assert (np.stack(labelled[STATE]) == np.stack(frames[STATE])).all()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--beta", "2"], "--beta must be in [0, 1]"),
        (["--noise", "dart"], "--noise cannot be combined with --policy"),
        (["--camera-size", "32"], "the policy takes 48x48 camera images, but the recording's camera size is 32x32"),
        (["--cameras", "frontview"], "the policy takes the cameras ['workspace'], but this recording renders ['frontview']"),
        (["--robot", "ur5e"], "the policy expects a 8-long observation.state, but ur5e gives 7"),
        (["--max-steps", "0"], "--max-steps must be >= 1"),
    ],
)
def test_bad_policy_inputs_give_clear_errors(args, message, checkpoint, tmp_path, capsys):
    argv = ["record", "--root", str(tmp_path / "x"), "--camera-size", str(SIZE), "--policy", str(checkpoint), *args]
    assert modattn_data(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_policy_folder_and_beta_without_policy(tmp_path, capsys):
    assert modattn_data(["record", "--root", str(tmp_path / "x"), "--policy", str(tmp_path)]) == 2
    assert "is not a saved LeRobot policy (no config.json)" in capsys.readouterr().err
    assert modattn_data(["record", "--root", str(tmp_path / "x"), "--beta", "0.5"]) == 2
    assert "--beta needs --policy" in capsys.readouterr().err
