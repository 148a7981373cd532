"""`modattn-data eval`: a policy trained through `lerobot-train` is rolled out in the scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from modattn_data.cli import main as modattn_data
from modattn_data.lerobot_compat import tracking_off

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
         "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(), "--policy.push_to_hub=false",
         "--num_workers=0", "--steps=2", "--batch_size=4", "--save_freq=2", f"--output_dir={out}"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_eval_rolls_out_and_reports(checkpoint, tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["eval", "--policy", str(checkpoint), "--robot", "panda", "--episodes", "2",
            "--max-steps", "12", "--out", str(out), "--quiet"]
    assert modattn_data(argv) == 0
    printed = capsys.readouterr().out
    assert "success rate:" in printed and "95% CI" in printed and "module errors: TAR3D" in printed
    assert "failures:" in printed
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 2
    assert [e["task"] for e in res["episodes"]] == ["pick", "push"]
    for i, e in enumerate(res["episodes"]):
        assert e["index"] == i and e["steps"] == 12 and isinstance(e["success"], bool)
        assert (e["failure"] is None) == e["success"]
        # Module errors are real distances to the simulator's truth, in cm: positive and finite.
        assert 0 < e["TAR3D_cm"] < 500 and 0 < e["EE3D_cm"] < 500 and 0 < e["DISP_cm"] < 500
        assert e["LANG_acc"] is None or 0.0 <= e["LANG_acc"] <= 1.0
        # LANG's probability of the target: a softmax value, present exactly where LANG's accuracy is
        assert (e["LANG_p"] is None) == (e["LANG_acc"] is None)
        assert e["LANG_p"] is None or 0.0 < e["LANG_p"] <= 1.0
    s = res["summary"]
    assert 0.0 <= s["success_rate"] <= 1.0 and s["episodes"] == 2
    lo, hi = s["success_ci95"]
    assert 0.0 <= lo <= s["success_rate"] <= hi <= 1.0
    assert sum(s["failures"].values()) == 2 - s["successes"]
    assert set(s["tasks"]) == {"pick", "push"} and s["tasks"]["pick"]["episodes"] == 1
    assert s["seed"] == 0 and s["instructions"] == "eval" and s["episodes_per_task"] is None
    assert s["run"]["argv"] == ["modattn-data", *argv] and s["run"]["machine"]["cpu_count"] >= 1
    assert s["run"]["git_commit"] is None or len(s["run"]["git_commit"]) == 40
    md = (out / "results.md").read_text()
    assert "| pick | 1 |" in md and "| push | 1 |" in md and "| all | 2 |" in md and "never_reached" in md


def test_eval_workers_and_resume(checkpoint, tmp_path):
    """--workers 2 plays the same episodes as one process; each finished episode is kept in
    <out>/episodes/, and --resume plays only the missing ones (of the same evaluation only)."""
    base = ["eval", "--policy", str(checkpoint), "--robot", "panda", "--episodes", "3", "--max-steps", "8", "--quiet"]
    one, two = tmp_path / "one", tmp_path / "two"
    assert modattn_data([*base, "--out", str(one)]) == 0
    assert modattn_data([*base, "--out", str(two), "--workers", "2"]) == 0
    a, b = (json.loads((d / "results.json").read_text()) for d in (one, two))
    keys = ("index", "task", "target", "instruction", "seed", "steps", "success")
    assert [[e[k] for k in keys] for e in a["episodes"]] == [[e[k] for k in keys] for e in b["episodes"]]
    for x, y in zip(a["episodes"], b["episodes"]):
        assert x["EE3D_cm"] == pytest.approx(y["EE3D_cm"], abs=0.5)
    assert b["summary"]["workers"] == 2 and b["summary"]["resumed_episodes"] == 0
    assert sorted(p.name for p in (one / "episodes").iterdir()) == ["0000.json", "0001.json", "0002.json", "plan.json"]
    # an interrupted run: episode 1 never finished
    (one / "episodes" / "0001.json").unlink()
    kept = (one / "episodes" / "0002.json").read_text()
    assert modattn_data([*base, "--out", str(one), "--resume"]) == 0
    r = json.loads((one / "results.json").read_text())
    assert r["summary"]["resumed_episodes"] == 2 and [e["index"] for e in r["episodes"]] == [0, 1, 2]
    assert (one / "episodes" / "0002.json").read_text() == kept
    assert [[e[k] for k in keys] for e in r["episodes"]] == [[e[k] for k in keys] for e in a["episodes"]]
    # --resume of another evaluation (other layouts) is refused; without --resume it starts over
    assert modattn_data([*base, "--out", str(one), "--resume", "--seed", "3"]) == 2
    assert modattn_data([*base, "--out", str(one), "--episodes", "1"]) == 0
    assert sorted(p.name for p in (one / "episodes").iterdir()) == ["0000.json", "plan.json"]


def test_eval_video_draws_the_module_overlay(checkpoint, tmp_path):
    import av

    out = tmp_path / "ev"
    assert modattn_data(["eval", "--policy", str(checkpoint), "--robot", "panda", "--task", "pick", "--episodes", "1",
                         "--max-steps", "6", "--video", "--video-size", "128", "--out", str(out), "--quiet"]) == 0
    with av.open(str(out / "episode_000.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 6 and frames[0].shape == (128, 128, 3)


def test_eval_episode_counts():
    from modattn_data.eval.closed_loop import EvalConfig

    assert EvalConfig().n_episodes == 90
    assert EvalConfig(task="push").n_episodes == 30
    assert EvalConfig(episodes_per_task=4).n_episodes == 12
    assert EvalConfig(episodes=7, episodes_per_task=4).n_episodes == 7


def test_eval_summary_tables():
    from modattn_data.eval.closed_loop import format_summary, results_markdown, summarise

    def ep(task, success, failure=None, tar=None, lang=(None, None)):
        return {"task": task, "success": success, "failure": failure, "TAR3D_cm": tar, "EE3D_cm": None,
                "DISP_cm": None, "LANG_acc": lang[0], "LANG_p": lang[1]}

    results = ([ep("pick", True, tar=2.0, lang=(1.0, 0.98))] * 3 + [ep("pick", False, "dropped", 4.0, (0.5, 0.4))] * 9
               + [ep("push", False, "timeout")])
    s = summarise(results)
    pick = s["tasks"]["pick"]
    assert (pick["episodes"], pick["successes"]) == (12, 3)
    assert pick["success_ci95"][0] == pytest.approx(0.0889, abs=5e-4) and pick["success_ci95"][1] == pytest.approx(0.5323, abs=5e-4)
    assert pick["failures"]["dropped"] == 9 and pick["failures"]["timeout"] == 0 and pick["TAR3D_cm"] == pytest.approx(3.5)
    assert s["failures"] == {**pick["failures"], "timeout": 1} and s["episodes"] == 13 and "putdown" not in s["tasks"]
    s.update(robot="panda", seed=0, instructions="eval", policy="ckpt", run={"argv": ["modattn-data", "eval"], "git_commit": None})
    text = format_summary(s)
    assert "pick     3/12 25.0% [8.9-53.2%]  failures: dropped 9" in text and "push     0/1" in text
    md = results_markdown(s)
    assert "| pick | 12 | 3 | 25.0 [8.9, 53.2] | 0 | 0 | 0 | 9 | 0 | 0 | 0 | 3.50 | n/a | n/a | 62.5 | 0.5450 |" in md
    assert "| push | 1 | 0 | 0.0 [0.0, 79.3] | 0 | 0 | 0 | 0 | 0 | 0 | 1 | n/a | n/a | n/a | n/a | n/a |" in md
    assert "LANG 62.5% correct (target probability 0.545)" in text  # the 12 episodes with LANG


def test_eval_overrides_the_checkpoints_action_execution(checkpoint, tmp_path, capsys):
    out = tmp_path / "ens"
    argv = ["eval", "--policy", str(checkpoint), "--robot", "panda", "--episodes", "1", "--max-steps", "4",
            "--n-action-steps", "1", "--temporal-ensemble-coeff", "0.01", "--out", str(out), "--quiet"]
    assert modattn_data(argv) == 0
    s = json.loads((out / "results.json").read_text())["summary"]
    assert s["action_execution"] == {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved.get("temporal_ensemble_coeff") is None  # the checkpoint itself is left as it was
    capsys.readouterr()
    assert modattn_data(["eval", "--policy", str(checkpoint), "--episodes", "1", "--n-action-steps", "3",
                         "--temporal-ensemble-coeff", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "needs n_action_steps=1" in err and "add --n-action-steps 1" in err


def test_eval_plays_the_camera_view_it_is_given(checkpoint, tmp_path, capsys):
    out = tmp_path / "wide"
    argv = ["eval", "--policy", str(checkpoint), "--robot", "panda", "--episodes", "1", "--max-steps", "3",
            "--out", str(out), "--quiet"]
    assert modattn_data([*argv, "--camera-view", "wide"]) == 0
    assert json.loads((out / "results.json").read_text())["summary"]["camera_view"] == "wide"
    capsys.readouterr()
    assert modattn_data([*argv, "--resume"]) == 2  # the episodes were played with another view
    assert "it differs in camera_view" in capsys.readouterr().err


def test_eval_refuses_a_policy_of_another_robot(checkpoint, capsys):
    assert modattn_data(["eval", "--policy", str(checkpoint), "--robot", "ur5e", "--episodes", "1"]) == 2
    assert "trained on another robot" in capsys.readouterr().err


def test_eval_bad_inputs(tmp_path, capsys):
    assert modattn_data(["eval", "--robot", "panda"]) == 2
    assert "--policy is required" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--robot", "panda"]) == 2
    assert "not a saved LeRobot policy" in capsys.readouterr().err
    (tmp_path / "config.json").write_text("{}")
    assert modattn_data(["eval", "--policy", str(tmp_path), "--episodes-per-task", "0"]) == 2
    assert "--episodes-per-task must be >= 1" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--video", "--video-size", "65"]) == 2
    assert "--video-size must be an even number" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    assert modattn_data(["eval", "--policy", str(tmp_path), "--camera-view", "top"]) == 2
    assert "unknown --camera-view 'top'; valid views: framed, wide" in capsys.readouterr().err


def test_lerobot_eval_runs_the_scene(checkpoint, tmp_path):
    """LeRobot's own `lerobot-eval` loads the checkpoint by --policy.path and rolls it out in
    `--env.type=modattn` (registered by the plugin distribution)."""
    out = tmp_path / "le"
    proc = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=modattn", "--env.task=pick",
         "--env.camera_size=48", "--env.episode_length=6", "--eval.n_episodes=2", "--eval.batch_size=1",
         "--policy.device=cpu", f"--output_dir={out}"],
        env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
    descriptions = out / "task_descriptions.json"  # LeRobot >= 0.7 records the policy's language input
    if descriptions.exists():
        for text in json.loads(descriptions.read_text()).values():
            assert text not in ("pick", "push", "putdown", "all") and len(text.split()) >= 2, text


def test_env_config_rejects_bad_names():
    from modattn_data.eval.lerobot_env import ModAttnEnvConfig

    with pytest.raises(ValueError, match="valid robots: panda"):
        ModAttnEnvConfig(robot="pandaa")
    with pytest.raises(ValueError, match="valid tasks"):
        ModAttnEnvConfig(task="stack")
    with pytest.raises(ValueError, match="render_samples must be one of"):
        ModAttnEnvConfig(render_samples=3)
    with pytest.raises(ValueError, match="camera_view must be one of framed, wide"):
        ModAttnEnvConfig(camera_view="top")
    assert ModAttnEnvConfig(camera_view="wide").gym_kwargs["camera_view"] == "wide"
    cfg = ModAttnEnvConfig(robot="ur5e", camera_size=64)
    assert cfg.features["agent_pos"].shape == (7,)
    assert cfg.features_map["pixels/workspace"] == "observation.images.workspace"


def test_gym_env_episodes_follow_the_seed():
    import gymnasium as gym

    from modattn_data.eval import lerobot_env
    from modattn_data.eval.gym_env import GYM_ID, ModAttnGymEnv

    assert lerobot_env.GYM_ID == GYM_ID and GYM_ID in gym.registry

    env = ModAttnGymEnv(robot="panda", task="all", camera_size=32, max_steps=3)
    try:
        tasks = []
        for i in range(3):
            obs, info = env.reset(seed=i)
            tasks.append(info["task"])
            assert obs["pixels"]["workspace"].shape == (32, 32, 3) and obs["pixels"]["workspace"].dtype.name == "uint8"
            assert obs["agent_pos"].shape == (8,)
            assert env.task_description == env.instruction and env.instruction
        assert tasks == ["pick", "push", "putdown"]
        # LeRobot >= 0.7 reads `task_description` from what gym.make returns: no wrapper may hide it
        assert gym.spec(GYM_ID).order_enforce is False
        first = env.reset(seed=1)[0]["agent_pos"], env.task_description
        again = env.reset(seed=1)[0]["agent_pos"], env.task_description
        assert first[1] == again[1]
        hold = np.concatenate([env.env.world_to_base(env.env.grip_site_pos_world()), [0, 0, 0, -1]])
        done = False
        for _ in range(3):
            _, _, terminated, truncated, info = env.step(hold)
            done = terminated or truncated
        assert done and info["is_success"] is False
        with pytest.raises(ValueError, match="7-d goal"):
            env.step(np.zeros(6))
    finally:
        env.close()


def test_one_rollout_loop_for_eval_and_the_gym_env():
    """The scripted expert, played through `Rollout` (what `modattn-data eval` runs) and through the
    Gymnasium env, ends the same pick episode at the same step: once the predicate held SUCCESS_HOLD
    steps, before the cap. Put-down is judged at the end only."""
    from modattn_data.eval.gym_env import ModAttnGymEnv
    from modattn_data.eval.rollout import MAX_STEPS, SUCCESS_HOLD, Rollout, draw_eval_episode
    from modattn_data.sim.experts import make_expert

    gym_env = ModAttnGymEnv(robot="panda", task="pick", camera_size=32)
    try:
        env = gym_env.env
        episode = draw_eval_episode(0, 0, ("pick",), "eval")
        rollout = Rollout(env, ("workspace",))
        rollout.reset(episode)
        expert = make_expert(episode.task, env, episode.target, np.random.default_rng(episode.layout_seed))
        while not rollout.done:
            rollout.step(expert.goal())
        assert rollout.success and rollout.held == SUCCESS_HOLD and rollout.steps < MAX_STEPS["pick"]
        assert rollout.failure is None and len(rollout.trace) == rollout.steps + 1

        obs, info = gym_env.reset(seed=0)
        assert gym_env.instruction == episode.instruction and info["target"] == episode.target
        assert obs["agent_pos"].shape == (8,)
        expert = make_expert(episode.task, env, episode.target, np.random.default_rng(episode.layout_seed))
        steps, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = gym_env.step(expert.goal())
            steps += 1
        assert terminated and not truncated and info["is_success"] and reward == 1.0
        assert steps == rollout.steps

        putdown = Rollout(env, ("workspace",), max_steps=4)
        putdown.reset(draw_eval_episode(0, 2, ("pick", "push", "putdown"), "eval"))
        while not putdown.done:
            putdown.step(np.concatenate([env.world_to_base(env.grip_site_pos_world()), [np.pi, 0, 0, -1]]))
        assert putdown.steps == 4 and putdown.truncated and not putdown.success
        assert putdown.failure == "never_reached"
    finally:
        gym_env.close()


# -- the failure taxonomy -------------------------------------------------------------------------

def _trace(task, steps):
    """A synthetic trace over two objects (target 0), one row per (ee, target pos, other pos,
    target bottom, grasped target, grasped other, predicate)."""
    from modattn_data.eval.failures import EpisodeTrace

    tr = EpisodeTrace(task=task, target=0, objects=("a", "b"), radius=np.array([0.03, 0.03]),
                      size_z=np.array([0.05, 0.05]), table_z=0.8)
    for ee, p0, p1, h0, g0, g1, pred in steps:
        tr.record(ee, np.array([p0, p1]), np.array([h0, 0.0]), np.array([g0, g1]), np.array([g0, g1]), pred)
    return tr


def test_failure_taxonomy_precedence():
    from modattn_data.eval.failures import FAILURE_CATEGORIES, classify_failure

    far, a, b = np.array([0.0, 0.0, 1.2]), np.array([0.3, 0.0, 0.8]), np.array([0.0, 0.3, 0.8])
    at_a = a + [0, 0, 0.03]
    up = lambda p, dz: p + [0, 0, dz]  # noqa: E731
    assert len(set(FAILURE_CATEGORIES)) == 7
    start = (far, a, b, 0.0, False, False, False)
    # A success gets no category, whatever the trace says.
    assert classify_failure(_trace("pick", [start]), True) is None
    assert classify_failure(_trace("pick", [start] * 3), False) == "never_reached"
    # Another object held (and the target never lifted) comes first, even far from the target.
    grab_b = (b, a, b, 0.0, False, True, False)
    assert classify_failure(_trace("pick", [start] + [grab_b] * 3), False) == "wrong_object"
    assert classify_failure(_trace("pick", [start] + [grab_b] * 2), False) == "never_reached"  # < GRASP_MIN_STEPS
    # Reached the target, never held it: grasp failed; held on the table at the end: out of time.
    assert classify_failure(_trace("pick", [start, (at_a, a, b, 0.0, False, False, False)]), False) == "grasp_failed"
    assert classify_failure(_trace("pick", [start, (at_a, a, b, 0.0, True, False, False)]), False) == "timeout"
    lifted = (up(at_a, 0.05), up(a, 0.05), b, 0.05, True, False, False)
    assert classify_failure(_trace("pick", [start, lifted]), False) == "timeout"
    fallen = (up(at_a, 0.05), a, b, 0.0, False, False, False)
    assert classify_failure(_trace("pick", [start, lifted, fallen]), False) == "dropped"
    # Lifted the target and also grasped another one: the target was worked on, not a wrong object.
    assert classify_failure(_trace("pick", [start, lifted] + [grab_b] * 3), False) == "dropped"
    # Put-down: released in the air is a drop; set down (bottom within the rest tolerance) is not.
    in_air = (up(at_a, 0.05), up(a, 0.05), b, 0.05, False, False, False)
    assert classify_failure(_trace("putdown", [start, lifted, in_air, fallen]), False) == "dropped"
    set_down = (at_a, a, b, 0.005, False, False, False)
    assert classify_failure(_trace("putdown", [start, lifted, set_down]), False) == "not_placed"
    assert classify_failure(_trace("putdown", [start, lifted]), False) == "not_placed"  # still held at the end
    # Push: the other object moved more than the target -> wrong object; the target moved but
    # the predicate fails -> off course; it holds but ran out of steps -> timeout.
    pushed_b = (b, a, b + [0.03, 0, 0], 0.0, False, False, False)
    assert classify_failure(_trace("push", [start, pushed_b]), False) == "wrong_object"
    nudged = (at_a, a + [0.02, 0, 0], b, 0.0, False, False, False)
    assert classify_failure(_trace("push", [start, nudged]), False) == "pushed_off_course"
    pushed = (at_a, a + [0.06, 0, 0], b, 0.0, False, False, True)
    assert classify_failure(_trace("push", [start, pushed]), False) == "timeout"
    assert classify_failure(_trace("push", [start, (at_a, a, b, 0.0, False, False, False)]), False) == "timeout"


@pytest.fixture(scope="module")
def scene():
    """The scene without cameras: the taxonomy reads the simulator, not images."""
    from modattn_data.sim.scene import make_env

    env = make_env("panda", camera_size=32, cameras=(), use_camera_obs=False, has_offscreen_renderer=False)
    yield env
    env.close()


def _play(env, episode, policy, max_steps):
    """Roll `policy(rollout, memory) -> goal` out through `Rollout` (no trained policy involved)."""
    from modattn_data.eval.rollout import Rollout

    rollout = Rollout(env, (), max_steps=max_steps)
    rollout.reset(episode)
    memory: dict = {}
    while not rollout.done:
        rollout.step(policy(rollout, memory))
        k = rollout.trace.target  # the one-pass contact scan agrees with robosuite's grasp check
        assert rollout.trace.grasped[-1][k] == env.is_grasping(episode.target)
    assert len(rollout.trace) == rollout.steps + 1
    return rollout


def _expert_of(env, task, target, open_gripper=lambda rollout, memory: False):
    from modattn_data.sim.experts import make_expert

    def policy(rollout, memory):
        expert = memory.setdefault("expert", make_expert(task, env, target))
        goal = expert.goal()
        if open_gripper(rollout, memory):
            goal[6] = -1.0
        return goal

    return policy


def test_failure_taxonomy_of_scripted_pick_rollouts(scene):
    from modattn_data.eval.failures import LIFTED_HEIGHT
    from modattn_data.eval.rollout import draw_eval_episode
    from modattn_data.sim.objects import OBJECT_NAMES

    env = scene
    episode = draw_eval_episode(0, 0, ("pick",), "eval")

    def hold(rollout, memory):
        return np.concatenate([env.world_to_base(env.grip_site_pos_world()), [np.pi, 0, 0, -1]])

    r = _play(env, episode, hold, 5)
    assert not r.success and r.failure == "never_reached"

    other = next(n for n in OBJECT_NAMES if n != episode.target)
    r = _play(env, episode, _expert_of(env, "pick", other), 90)
    assert not r.success and r.failure == "wrong_object"

    r = _play(env, episode, _expert_of(env, "pick", episode.target, lambda r, m: True), 80)
    assert not r.success and r.failure == "grasp_failed"

    def after_lift(rollout, memory):
        k = rollout.trace.target
        if rollout.trace.grasped[-1][k] and rollout.trace.bottom[-1][k] >= 2 * LIFTED_HEIGHT:
            memory["let_go"] = True
        return memory.get("let_go", False)

    r = _play(env, episode, _expert_of(env, "pick", episode.target, after_lift), 90)
    assert not r.success and r.failure == "dropped"

    r = _play(env, episode, _expert_of(env, "pick", episode.target), None)
    assert r.success and r.failure is None


def test_failure_taxonomy_of_scripted_push_rollouts(scene):
    from modattn_data.eval.rollout import draw_eval_episode

    env = scene
    episode = draw_eval_episode(0, 3, ("pick", "push"), "eval")
    assert episode.task == "push"
    expert = _expert_of(env, "push", episode.target)

    def nudge(rollout, memory):
        """The push expert until the target moved 1.5 cm, then straight up, away from it."""
        pos = np.asarray(rollout.trace.pos)[:, rollout.trace.target, :2]
        if "stop" not in memory and np.linalg.norm(pos[-1] - pos[0]) >= 0.015:
            memory["stop"] = memory["last"].copy()
            memory["stop"][:3] = env.world_to_base(env.grip_site_pos_world()) + [0, 0, 0.1]
        if "stop" in memory:
            return memory["stop"]
        memory["last"] = expert(rollout, memory)
        return memory["last"]

    r = _play(env, episode, nudge, 80)
    assert not r.success and r.failure == "pushed_off_course"
    r = _play(env, episode, _expert_of(env, "push", episode.target), None)
    assert r.success and r.failure is None


def test_lang_accuracy_skips_frames_without_a_target():
    import torch

    from modattn_data.eval.module_errors import class_target_mask

    valid = torch.tensor([True, True, False, True])
    target = torch.tensor([[2], [-1], [3], [0]])
    assert class_target_mask(valid, target).tolist() == [True, False, False, True]
