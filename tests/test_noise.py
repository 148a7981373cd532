"""Noise injection (DART, `record --noise`): the arm executes perturbed goals, the recording keeps the
expert's clean goal for the state the arm is in, and the settings travel with the dataset."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest

from modattn_data.contract import STATE, feature_meta
from modattn_data.errors import ConfigError
from modattn_data.record.recorder import RecordConfig, read_runs, record
from modattn_data.sim import episode as episode_mod
from modattn_data.sim.episode import run_expert_episode
from modattn_data.sim.noise import GoalPerturbation, NoiseSpec
from modattn_data.sim.scene import make_env

PUSHY = NoiseSpec(pos_std=0.005, push_prob=0.1, push_size=(0.03, 0.05), push_steps=5)


def test_spec_parsing():
    assert NoiseSpec.parse("none") is None and NoiseSpec.parse("") is None
    assert NoiseSpec.parse("dart") == NoiseSpec()
    spec = NoiseSpec.parse("dart,push_prob=0.05,push_size=0.01:0.03,push_steps=4")
    assert spec == NoiseSpec(push_prob=0.05, push_size=(0.01, 0.03), push_steps=4)
    assert NoiseSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ConfigError, match="keys calm_radius, calm_scale, max_down, pos_std, push_prob, push_size, push_steps"):
        NoiseSpec.parse("sigma=1")
    with pytest.raises(ConfigError, match="push_size must be LO:HI"):
        NoiseSpec.parse("push_size=0.05:0.01")


def test_perturbation_is_seeded_and_keeps_fingers_off_the_table():
    a = GoalPerturbation(PUSHY, np.random.default_rng(3))
    b = GoalPerturbation(PUSHY, np.random.default_rng(3))
    goal = np.array([0.5, 0.0, 0.1, np.pi, 0.0, 0.0, -1.0])
    outs = [a.apply(goal) for _ in range(200)]
    np.testing.assert_array_equal(np.stack(outs), np.stack([b.apply(goal) for _ in range(200)]))
    offsets = np.stack(outs)[:, :3] - goal[:3]
    assert np.all(offsets[:, 2] >= -PUSHY.max_down - 1e-12)
    assert np.all(np.stack(outs)[:, 3:] == goal[3:])  # orientation and gripper as the expert gave them
    assert np.linalg.norm(offsets[:, :2], axis=1).max() > 0.03  # pushes happened
    np.testing.assert_array_equal(goal, [0.5, 0.0, 0.1, np.pi, 0.0, 0.0, -1.0])  # the goal is not altered


def test_noisy_episode_records_the_clean_expert_goal_for_the_visited_state():
    """Each recorded goal is what the expert decides for the state the arm is actually in (checked
    against a copy of the expert asked at that state), while the arm executed goal + perturbation;
    and the noise did move the arm off the clean run's path."""
    env = make_env("panda", cameras=())
    try:
        recorded, executed, rechecked = [], [], []
        real_make = episode_mod.make_expert
        experts = []

        def keep(*args, **kwargs):
            experts.append(real_make(*args, **kwargs))
            return experts[-1]

        def on_step(obs, goal):
            recorded.append(np.array(goal))
            probe = copy.copy(experts[-1])  # same decision state, before this step's goal() ran
            probe.steps -= 1
            probe.plan = copy.deepcopy(probe.plan)
            rechecked.append(probe.goal())

        real_step = env.step

        def step(action):
            executed.append(np.array(action))
            return real_step(action)

        episode_mod.make_expert = keep
        env.step = step
        try:
            noisy = run_expert_episode(env, "pick", "cube", 11, on_step=on_step, noise=NoiseSpec())
        finally:
            episode_mod.make_expert = real_make
            env.step = real_step
        assert noisy.success, noisy.final_state
        rec = np.stack(recorded)
        np.testing.assert_allclose(np.stack(rechecked), rec, atol=1e-6)
        sent = np.stack(executed[-len(rec):])[:, :3]  # the last len(rec) steps are the expert's
        diff = np.linalg.norm(sent - rec[:, :3], axis=1)
        assert diff.min() > 0 and diff.max() > 0.03  # every step perturbed, with pushes among them

        clean_ee = []
        run_expert_episode(env, "pick", "cube", 11, on_step=lambda o, g: clean_ee.append(g[:3]))
        n = min(len(clean_ee), len(rec))
        assert np.abs(np.stack(clean_ee)[:n] - rec[:n, :3]).max() > 0.01  # other states, so other goals
    finally:
        env.close()


def test_noise_recording_carries_its_settings(tmp_path):
    root = record(RecordConfig(root=str(tmp_path / "noisy"), robot="panda", task="pick", episodes=1,
                               camera_size=32, quiet=True, noise="dart,push_prob=0.08"))
    import json

    info = json.loads((root / "meta" / "info.json").read_text())
    assert "noise" not in feature_meta(info["features"], "recording")  # a run parameter: in the run record
    (run,) = read_runs(root)
    assert NoiseSpec.from_dict(run["params"]["noise"]) == NoiseSpec(push_prob=0.08)
    frames = pd.concat(pd.read_parquet(p) for p in (root / "data").rglob("*.parquet"))
    assert len(frames) > 20 and np.isfinite(np.stack(frames[STATE])).all()
    with pytest.raises(ConfigError, match="noise: dataset has .*push_prob': 0.08.*this run asks for None"):
        record(RecordConfig(root=str(root), robot="panda", task="pick", episodes=2, camera_size=32,
                            quiet=True, resume=True))
