"""The scene, the experts and `modattn-data record`: shards, workers, resume, Slurm, metadata."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from modattn_data.cli import main as cli_main
from modattn_data.contract import (
    ACTION_YAW_RANGE,
    RUNS_FILE,
    SIM_DRIVER,
    SIM_EPISODE_SUCCESS,
    SIM_LAYOUT_SEED,
    SIM_TARGET_INDEX,
    SIM_TASK_INDEX,
    STATE,
    TASK_NAMES,
    feature_meta,
    image_key,
    with_feature_meta,
)
from modattn_data.errors import ConfigError
from modattn_data.record.recorder import (
    EpisodeSpec,
    ExpertError,
    WRAPPED_YAW_ACTION_DEFINITION,
    RecordConfig,
    read_runs,
    record,
    shards_dir,
)
from modattn_data.record.upgrade import rewrap_action_yaw
from modattn_data.sim.episode import SETTLE_STEPS, run_expert_episode
from modattn_data.sim.experts import make_expert
from modattn_data.sim.instructions import (
    VERBS,
    generate,
    phrasings,
    phrasings_in_split,
    split_of,
)
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.robots import TESTED_ROBOTS
from modattn_data.sim.scene import make_env

SIZE = 32  # small camera for fast tests
REF = dict(robot="panda", task="all", episodes=3, camera_size=SIZE, quiet=True)  # the reference recording
CAMERA = image_key("workspace")


def _cfg(root: Path, **kw) -> RecordConfig:
    return RecordConfig(root=str(root), **{**REF, **kw})


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """Episodes 0..2 (pick, push, putdown) on the panda, one worker, uninterrupted."""
    return record(_cfg(tmp_path_factory.mktemp("ref") / "panda_all"))


def _frames(root: Path) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))).reset_index(drop=True)


def assert_same_episodes(a: Path, b: Path, images_at=(0, -1)) -> None:
    """Same frames (state, action, sim truth, indices, tasks) and the same decoded images."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fa, fb = _frames(a), _frames(b)
    assert len(fa) == len(fb)
    for col in (STATE, "action", "sim.object_pos", SIM_LAYOUT_SEED, "episode_index", "frame_index", "index", "task_index"):
        np.testing.assert_array_equal(np.stack(fa[col]), np.stack(fb[col]), err_msg=col)
    da = LeRobotDataset("modattn/panda_all", root=a, video_backend="pyav")
    db = LeRobotDataset("modattn/panda_all", root=b, video_backend="pyav")
    assert list(da.meta.episodes["length"]) == list(db.meta.episodes["length"])
    for idx in images_at:
        idx %= len(fa)
        assert da[idx]["task"] == db[idx]["task"]
        np.testing.assert_array_equal(da[idx][CAMERA].numpy(), db[idx][CAMERA].numpy())


# ----------------------------------------------------------------------------------------------
# The scene and the experts
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", TESTED_ROBOTS)
def test_scene_builds_and_places_six_objects(robot):
    env = make_env(robot, cameras=())
    env.layout_rng = np.random.default_rng(3)
    env.reset()
    assert [p.name for p in env.layout] == list(OBJECT_NAMES)
    xy = np.array([[p.x, p.y] for p in env.layout])
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            gap = np.linalg.norm(xy[i] - xy[j]) - env.footprint_radius(OBJECT_NAMES[i]) - env.footprint_radius(OBJECT_NAMES[j])
            assert gap > 0.03, (OBJECT_NAMES[i], OBJECT_NAMES[j], gap)
    # Every object is in front of the robot, within reach.
    reach = np.linalg.norm(env.world_to_base(env.object_pos_world())[:, :2], axis=1)
    assert np.all((reach > 0.25) & (reach < 0.75)), reach
    # The layout is physically valid: holding the arm still, nothing moves while objects settle.
    for seed in range(8):
        env.layout_rng = np.random.default_rng(seed)
        env.reset()
        before = env.object_pos_world()
        hold = make_expert("pick", env, "cube").hold_action()
        for _ in range(SETTLE_STEPS):
            env.step(hold)
        moved = np.linalg.norm(env.object_pos_world() - before, axis=1)
        assert moved.max() < 0.005, (seed, dict(zip(OBJECT_NAMES, moved.round(4))))
    env.close()


def test_render_settings_reach_the_model():
    env = make_env("panda", camera_size=32, render_samples=4)
    env.reset()
    model = env.sim.model._model
    assert model.vis.quality.offsamples == 4
    floor = model.geom("floor").matid
    assert model.mat_reflectance[floor] == 0.0  # robosuite's floor has 0.01 (see scene.py)
    assert env.sim._render_context_offscreen.con.offSamples == 4
    env.close()
    with pytest.raises(ValueError, match="render_samples must be one of"):
        make_env("panda", camera_size=32, render_samples=3)


def test_the_camera_view_moves_the_camera_and_its_calibration():
    from modattn_data.label.calibrate import sim_calibration
    from modattn_data.sim.scene import CAMERA_VIEWS

    framed, wide = (sim_calibration("panda", camera_size=64, camera_view=v) for v in ("framed", "wide"))
    # the pose moves by the views' difference, and the wider field of view means a shorter focal length
    moved = np.linalg.norm(np.array(CAMERA_VIEWS["wide"].pos) - CAMERA_VIEWS["framed"].pos)
    assert np.linalg.norm(np.asarray(wide.T_base_cam)[:3, 3] - np.asarray(framed.T_base_cam)[:3, 3]) == pytest.approx(moved)
    assert wide.fx < framed.fx and wide.fx == pytest.approx(32 / np.tan(np.radians(50 / 2)), rel=1e-3)
    with pytest.raises(ValueError, match="camera_view must be one of framed, wide"):
        make_env("panda", camera_size=32, camera_view="top")
    with pytest.raises(ConfigError, match="unknown --camera-view 'top'; valid views: framed, wide"):
        record(_cfg(Path("/nonexistent/never"), camera_view="top"))


def test_camera_sees_the_table_upright():
    env = make_env("panda", camera_size=64)
    env.layout_rng = np.random.default_rng(0)
    img = env.reset()["workspace_image"]
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    # OpenCV convention: the white table fills the bottom of the image, not the top.
    assert img[-8:].mean() > img[:8].mean()
    env.close()


@pytest.mark.parametrize("robot", TESTED_ROBOTS)
def test_expert_succeeds_on_seeded_episodes(robot):
    env = make_env(robot, cameras=())
    for k, task in enumerate(TASK_NAMES):
        target = OBJECT_NAMES[(3 * k + 1) % len(OBJECT_NAMES)]
        result = run_expert_episode(env, task, target, seed=100 + k)
        assert result.success, (robot, task, target, result.final_state)
    env.close()


def test_instruction_templates_and_split():
    rng = np.random.default_rng(0)
    sentences = {generate("pick", "coke", rng) for _ in range(50)}
    assert len(sentences) > 10  # paraphrases vary
    assert all(any(v in s.lower() for v in ("pick", "raise")) for s in sentences)
    assert generate("push", "bread", np.random.default_rng(5)) == generate("push", "bread", np.random.default_rng(5))
    for task in VERBS:
        for obj in OBJECT_NAMES:
            train = {p.key for p in phrasings_in_split(task, obj, "train")}
            evals = {p.key for p in phrasings_in_split(task, obj, "eval")}
            assert train and evals and not (train & evals)
            assert train | evals == {p.key for p in phrasings(task, obj)}
    assert {split_of(p) for p in phrasings("pick", "bottle")} == {"train", "eval"}
    with pytest.raises(ValueError, match="valid tasks"):
        generate("throw", "coke", rng)


# ----------------------------------------------------------------------------------------------
# The recording
# ----------------------------------------------------------------------------------------------
def test_feature_info_survives_lerobot_create_and_aggregate(tmp_path):
    """The project's metadata rides in a feature's `info`: LeRobot 0.6.1's create() takes it and
    aggregate_datasets keeps it."""
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = with_feature_meta({STATE: {"dtype": "float32", "shape": (2,), "names": ["a", "b"]}},
                                 recording={"robot": "panda"}, camera_calibration={"workspace": {"width": 32}})
    roots = []
    for k in range(2):
        ds = LeRobotDataset.create("t/t", fps=20, features=features, root=tmp_path / f"s{k}", use_videos=False)
        for _ in range(3):
            ds.add_frame({STATE: np.full(2, k, np.float32), "task": f"task {k}"})
        ds.save_episode()
        ds.finalize()
        roots.append(tmp_path / f"s{k}")
    aggregate_datasets(["t/t"] * 2, "t/t", roots=roots, aggr_root=tmp_path / "all")
    for root in (*roots, tmp_path / "all"):
        feats = json.loads((root / "meta" / "info.json").read_text())["features"]
        assert feature_meta(feats, "recording") == {"robot": "panda"}
        assert feature_meta(feats, "camera_calibration") == {"workspace": {"width": 32}}
    assert LeRobotDataset("t/t", root=tmp_path / "all").num_episodes == 2


def test_recording_loads_with_stock_lerobot_and_carries_its_metadata(reference):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from modattn_data.label.calibration import CameraCalibration

    ds = LeRobotDataset("modattn/panda_all", root=reference, video_backend="pyav")
    assert ds.num_episodes == 3 and ds.fps == 20
    feats = ds.meta.features
    env = make_env("panda", cameras=())
    assert feats[STATE]["names"] == env.arm_joint_names() + ["gripper"]
    env.close()
    assert feats["action"]["names"] == ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    assert feats[CAMERA]["info"]["video.codec"] == "h264"
    item = ds[0]
    assert tuple(item[CAMERA].shape) == (3, SIZE, SIZE)
    assert tuple(item["sim.object_pos"].shape) == (3 * len(OBJECT_NAMES),)
    # per episode: the instruction is the frame's task; task, target and layout seed are per-frame features
    cfg = _cfg(reference)
    cfg.validate()
    frames = _frames(reference)
    for ep in range(3):
        spec = EpisodeSpec.make(cfg, ep)
        first = int(ds.meta.episodes["dataset_from_index"][ep])
        assert ds[first]["task"] == spec.instruction
        assert int(ds[first][SIM_TASK_INDEX]) == TASK_NAMES.index(spec.task) == ep
        assert int(ds[first][SIM_TARGET_INDEX]) == OBJECT_NAMES.index(spec.target)
        seeds = np.stack(frames[SIM_LAYOUT_SEED][frames["episode_index"] == ep]).reshape(-1)
        assert len(np.unique(seeds)) == 1 and int(seeds[0]) in {spec.layout_seed(cfg, a) for a in range(20)}
    # the recording's metadata and the camera's calibration, where LeRobot's tools keep them
    recording = feature_meta(feats, "recording")
    assert recording["robot"] == "panda" and recording["video_codec"] == "h264"
    assert recording["camera_size"] == [SIZE, SIZE] and recording["render"]["samples"] == 0
    calib = CameraCalibration.from_dict(feature_meta(feats, "camera_calibration")["workspace"])
    assert calib.image_size == (SIZE, SIZE)
    # the run's parameters are in the run record, not in the feature info (merge_datasets compares it)
    assert not {"seed", "tasks", "instructions", "noise", "policy", "beta"} & set(recording)
    (run,) = read_runs(reference)
    assert run["params"] == {"seed": 0, "tasks": list(TASK_NAMES), "instructions": "train", "noise": None,
                             "policy": None, "beta": None, "max_steps": None}
    assert (run["episode_from"], run["episode_to"]) == (0, 3)
    assert run["counts"]["episodes"] == 3 and run["counts"]["frames"] == len(frames)
    assert run["counts"]["endings"] == {"done": 3, "step_cap": 0, "no_sound_action": 0}
    # an expert recording: the expert drove every step, and every episode is done
    assert (frames[SIM_DRIVER] == 0).all() and (frames[SIM_EPISODE_SUCCESS] == 1).all()
    # ground truth is consistent: the target position is the target's entry in the object list
    obj = item["sim.object_pos"].reshape(-1, 3)[int(item[SIM_TARGET_INDEX])]
    np.testing.assert_allclose(obj.numpy(), item["sim.target_pos"].numpy(), atol=1e-6)
    # actions are absolute goals in the base frame near the EE, not deltas
    assert np.linalg.norm(item["action"][:3].numpy() - item["sim.ee_pos"].numpy()) < 0.1
    assert not shards_dir(reference).exists()


def test_recordings_with_other_run_parameters_merge_and_label(reference, tmp_path):
    """Recordings of one robot and camera setting with other seeds, tasks or noise have equal
    features (run parameters are in the run record), so LeRobot's merge_datasets takes them; the
    merged dataset loads and labels."""
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    other = record(_cfg(tmp_path / "other", task="pick", episodes=1, seed=5, noise="dart"))
    info = lambda root: json.loads((root / "meta" / "info.json").read_text())  # noqa: E731
    assert info(other)["features"] == info(reference)["features"]
    assert read_runs(other)[0]["params"]["seed"] == 5 and read_runs(other)[0]["params"]["noise"]["pos_std"] == 0.01
    merged = merge_datasets([LeRobotDataset("modattn/panda_all", root=reference, video_backend="pyav"),
                             LeRobotDataset("modattn/panda_pick", root=other, video_backend="pyav")],
                            output_repo_id="local/merged", output_dir=tmp_path / "merged")
    assert merged.meta.total_episodes == 4
    assert feature_meta(merged.meta.features, "recording") == feature_meta(info(reference)["features"], "recording")
    ds = LeRobotDataset("local/merged", root=tmp_path / "merged", video_backend="pyav")
    assert tuple(ds[len(ds) - 1][CAMERA].shape) == (3, SIZE, SIZE)
    assert not (tmp_path / "merged" / RUNS_FILE).exists()
    # a merged dataset has no run record: --resume refuses it (its episodes are no longer (seed, i))
    with pytest.raises(ConfigError, match="has no run record"):
        record(_cfg(tmp_path / "merged", episodes=5, resume=True))
    assert cli_main(["label", "--root", str(tmp_path / "merged"), "--out", str(tmp_path / "lab")]) == 0
    labelled = _frames(tmp_path / "lab")
    assert len(labelled) == ds.num_frames and np.isfinite(np.stack(labelled["label.ee_pos"])).all()


def test_resume_extends_a_recording_with_run_parameters_in_its_feature_info(tmp_path):
    """A dataset recorded before meta/modattn_runs.json kept seed, tasks, instructions and noise in
    the feature info: --resume compares them there, and the new episodes carry them too (so that the
    dataset's features stay equal, as aggregation needs)."""
    root = record(_cfg(tmp_path / "legacy", task="pick", episodes=1))
    info_file = root / "meta" / "info.json"
    info = json.loads(info_file.read_text())
    legacy = {"seed": 0, "tasks": ["pick"], "instructions": "train", "noise": None}
    info["features"] = with_feature_meta(info["features"], recording={**feature_meta(info["features"], "recording"), **legacy})
    info_file.write_text(json.dumps(info, indent=4))
    (root / RUNS_FILE).unlink()
    with pytest.raises(ConfigError, match="seed: dataset has 0, this run asks for 2"):
        record(_cfg(root, task="pick", episodes=2, seed=2, resume=True))
    record(_cfg(root, task="pick", episodes=2, resume=True))
    feats = json.loads(info_file.read_text())["features"]
    assert json.loads(info_file.read_text())["total_episodes"] == 2
    assert {k: feature_meta(feats, "recording")[k] for k in legacy} == legacy
    first, second = read_runs(root)
    assert first["params"] == {**legacy, "policy": None, "beta": None, "max_steps": None} and first["counts"] is None
    assert (first["episode_to"], second["episode_from"], second["episode_to"]) == (1, 1, 2)


def test_upgrade_copies_an_earlier_recording_into_the_current_contract(reference, tmp_path):
    """A recording of an earlier `record` (no sim.driver / sim.episode_success, run parameters in the
    feature info, the action yaw in another 2pi window) is copied by `modattn-data upgrade` into one
    with the current features: the source is left as it was, the expert drove every frame and every
    episode is done, the run parameters are in the run record, the yaw and the action statistics are
    the current recorder's, and the copy merges with a current recording."""
    from lerobot.datasets.dataset_tools import merge_datasets, remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    old = tmp_path / "old"
    remove_feature(LeRobotDataset("modattn/panda_all", root=reference, video_backend="pyav"),
                   [SIM_DRIVER, SIM_EPISODE_SUCCESS], output_dir=old, repo_id="modattn/panda_all")
    info = json.loads((old / "meta" / "info.json").read_text())
    legacy = {"seed": 0, "tasks": ["pick", "push", "putdown"], "instructions": "train", "noise": None}
    recording = {k: v for k, v in feature_meta(info["features"], "recording").items() if k != ACTION_YAW_RANGE}
    recording.update(legacy, action=WRAPPED_YAW_ACTION_DEFINITION)
    info["features"] = with_feature_meta(info["features"], recording=recording)
    (old / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    ref_yaw = np.stack(_frames(reference)["action"])[:, 5]
    rewrap_action_yaw(old, float(np.median(ref_yaw)) - 2 * np.pi)  # about half the frames 2pi lower
    assert np.abs(np.stack(_frames(old)["action"])[:, 5] - ref_yaw).max() > 6
    before = {p: p.read_bytes() for p in old.rglob("*") if p.is_file()}
    with pytest.raises(ConfigError, match="earlier version.*modattn-data upgrade"):
        record(_cfg(old, episodes=4, resume=True))

    new = tmp_path / "new"
    assert cli_main(["upgrade", "--root", str(old), "--out", str(new)]) == 0
    assert {p: p.read_bytes() for p in old.rglob("*") if p.is_file()} == before
    ref_info = json.loads((reference / "meta" / "info.json").read_text())
    new_info = json.loads((new / "meta" / "info.json").read_text())
    assert new_info["features"] == ref_info["features"]
    (run,) = read_runs(new)
    assert run["params"] == {**legacy, "policy": None, "beta": None, "max_steps": None}
    assert (run["episode_from"], run["episode_to"]) == (0, 3)
    frames, ref = _frames(new), _frames(reference)
    assert (np.stack(frames[SIM_DRIVER]) == 0).all() and (np.stack(frames[SIM_EPISODE_SUCCESS]) == 1).all()
    np.testing.assert_allclose(np.stack(frames["action"]), np.stack(ref["action"]), atol=2e-6)
    new_stats = json.loads((new / "meta" / "stats.json").read_text())["action"]
    ref_stats = json.loads((reference / "meta" / "stats.json").read_text())["action"]
    for key in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(new_stats[key], ref_stats[key], atol=1e-5, err_msg=key)
    def episode_means(root: Path) -> np.ndarray:
        return np.stack(pd.concat(pd.read_parquet(p) for p in sorted((root / "meta" / "episodes").rglob("*.parquet")))
                        ["stats/action/mean"])

    np.testing.assert_allclose(episode_means(new), episode_means(reference), atol=1e-5)
    merged = merge_datasets([LeRobotDataset("modattn/panda_all", root=new, video_backend="pyav"),
                             LeRobotDataset("modattn/panda_all", root=reference, video_backend="pyav")],
                            output_repo_id="local/merged", output_dir=tmp_path / "merged")
    assert merged.meta.total_episodes == 6
    # nothing to do on a current recording; --out must not exist
    assert cli_main(["upgrade", "--root", str(new), "--out", str(tmp_path / "again")]) == 2
    assert cli_main(["upgrade", "--root", str(old), "--out", str(new)]) == 2


def test_workers_give_the_same_episodes(reference, tmp_path):
    root = record(_cfg(tmp_path / "two", workers=2))
    assert_same_episodes(reference, root, images_at=(0, 150, -1))
    assert not shards_dir(root).exists()


def test_resume_extends_a_finished_dataset(reference, tmp_path):
    root = record(_cfg(tmp_path / "grow", episodes=1))
    record(_cfg(root, episodes=3, workers=2, resume=True))  # episodes 1 and 2, in two shards
    assert_same_episodes(reference, root, images_at=(0, 120, -1))


def _kill_when(cmd: list[str], ready: callable, timeout: float = 300) -> None:
    """Run `cmd` (its own process group), SIGKILL the whole group once `ready()` holds."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + timeout
    try:
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert ready(), "the recording ended or timed out before the moment of the kill"


def _cli(root: Path, workers: int) -> list[str]:
    return [sys.executable, "-m", "modattn_data.cli", "record", "--robot", REF["robot"], "--task", REF["task"],
            "--episodes", str(REF["episodes"]), "--root", str(root), "--camera-size", str(SIZE),
            "--workers", str(workers), "--quiet"]


def test_resume_after_a_kill_inside_a_shard(reference, tmp_path):
    root = tmp_path / "killed"
    shards = shards_dir(root)
    _kill_when(_cli(root, 1), lambda: (shards / "rank_00000" / "episode_000000" / "meta" / "info.json").exists())
    assert not (root / "meta" / "info.json").exists()
    # without --resume the interrupted recording is not silently overwritten
    with pytest.raises(ConfigError, match="interrupted recording; pass --resume"):
        record(_cfg(root))
    # the interrupted run's parameters are in its plan: another seed is refused
    with pytest.raises(ConfigError, match="seed: dataset has 0, this run asks for 7"):
        record(_cfg(root, seed=7, resume=True))
    record(_cfg(root, resume=True))
    assert_same_episodes(reference, root)
    assert not shards.exists()


def test_resume_after_a_kill_between_shards(reference, tmp_path):
    root = tmp_path / "killed2"
    shards = shards_dir(root)
    # 3 episodes in 2 shards: shard 0 (episode 0) ends first; kill once datatrove has recorded it
    _kill_when(_cli(root, 2), lambda: (shards / "logs" / "record" / "completions" / "00000").exists())
    assert (shards / "shard_00000" / "meta" / "info.json").exists()
    with pytest.raises(ConfigError, match="resume it with --episodes 3 --workers 2 --resume"):
        record(_cfg(root, workers=1, resume=True))
    record(_cfg(root, workers=2, resume=True))
    assert_same_episodes(reference, root)


def test_a_killed_worker_ends_the_recording_with_what_to_do(reference, tmp_path):
    """A worker of the pool killed on its own (the out-of-memory killer) would leave the pool waiting
    forever; the recording ends instead, names the shard, and --resume records the rest."""
    root = tmp_path / "oom"
    pid_file = shards_dir(root) / "pids" / "00001.json"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(_cli(root, 2), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and not pid_file.exists():
            time.sleep(0.2)
        os.kill(json.loads(pid_file.read_text())["pid"], signal.SIGKILL)  # shard 1's worker alone
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 2, err
    assert "the process recording shard 1 (episodes 1..2, pid" in err and "rerun the same command with --resume" in err
    record(_cfg(root, workers=2, resume=True))
    assert_same_episodes(reference, root)


def test_resume_refuses_other_settings_and_says_which(reference):
    with pytest.raises(ConfigError, match="already holds a dataset; pass --resume"):
        record(_cfg(reference, episodes=4))
    for change, message in [
        (dict(robot="ur5e"), "robot: dataset has 'panda', this run asks for 'ur5e'"),
        (dict(camera_size=48), "camera_size: dataset has [32, 32], this run asks for [48, 48]"),
        (dict(task="pick"), "tasks: dataset has ['pick', 'push', 'putdown'], this run asks for ['pick']"),
        (dict(seed=7), "seed: dataset has 0, this run asks for 7"),
        (dict(render_samples=4), "render: dataset has {'samples': 0"),
        (dict(video_codec="libsvtav1"), "video_codec: dataset has 'h264', this run asks for 'libsvtav1'"),
        (dict(noise="dart"), "noise: dataset has None, this run asks for {'pos_std': 0.01"),
        (dict(camera_view="wide"), "camera_view: dataset has 'framed', this run asks for 'wide'"),
    ]:
        with pytest.raises(ConfigError, match="cannot resume") as e:
            record(_cfg(reference, episodes=4, resume=True, **change))
        assert message in str(e.value)
    with pytest.raises(ConfigError, match="already holds 3 episodes, more than --episodes 2"):
        record(_cfg(reference, episodes=2, resume=True))


def test_slurm_dry_run_writes_the_sbatch_scripts(tmp_path):
    root = tmp_path / "cluster"
    argv = ["record", "--robot", "panda", "--episodes", "40", "--root", str(root), "--workers", "5",
            "--executor", "slurm", "--slurm-partition", "cpu-long", "--slurm-cpus-per-task", "8",
            "--slurm-time", "01:30:00", "--dry-run"]
    assert cli_main(argv) == 0
    logs = shards_dir(root) / "logs"
    shards = (logs / "record" / "launch_script.slurm").read_text()
    for line in ("#SBATCH --partition=cpu-long", "#SBATCH --cpus-per-task=8", "#SBATCH --time=01:30:00",
                 "#SBATCH --array=0-4", "#SBATCH --job-name=modattn_record", "launch_pickled_pipeline"):
        assert line in shards.splitlines() or line in shards, line
    aggregate = (logs / "aggregate" / "launch_script.slurm").read_text()
    assert "#SBATCH --array=0-0" in aggregate and "#SBATCH --job-name=modattn_aggregate" in aggregate
    assert not root.exists() and not (shards_dir(root) / "plan.json").exists()  # nothing recorded or planned


def test_expert_that_keeps_failing_gives_a_clear_error(tmp_path, monkeypatch):
    import modattn_data.record.recorder as rec
    from modattn_data.sim import episode

    real = episode.run_expert_episode

    def failing(*args, **kwargs):
        result = real(*args, **kwargs)
        result.success = False
        return result

    monkeypatch.setattr(episode, "run_expert_episode", failing)
    monkeypatch.setattr(rec, "MAX_ATTEMPTS", 2)
    cfg = _cfg(tmp_path / "fail", task="pick", episodes=1)
    cfg.validate()
    recorder = rec.EpisodeRecorder(cfg)
    out = tmp_path / "episode"
    try:
        with pytest.raises(ExpertError, match="expert failed 2 times in a row on episode 0 .*may not suit the scene"):
            recorder.record(0, out)
    finally:
        recorder.close()
    assert not out.exists() and not out.with_name("episode.tmp").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robot", "r2d2", "--root", "X"], "valid robots: panda, ur5e, kinova3"),
        (["--robot", "panda", "--task", "juggle", "--root", "X"], "valid tasks: pick, push, putdown, all"),
        (["--robot", "panda", "--episodes", "0", "--root", "X"], "--episodes must be >= 1"),
        (["--robot", "panda", "--camera-size", "7", "--root", "X"], "between 16 and 1024"),
        (["--robot", "panda", "--camera-size", "99", "--root", "X"], "must be even"),
        (["--robot", "panda"], "--root is required"),
        (["--robot", "panda", "--render-samples", "3", "--root", "X"], "--render-samples must be one of 0, 2, 4, 8"),
        (["--robot", "panda", "--root", "/proc/modattn/x"], "cannot write"),
        (["--robot", "panda", "--video-codec", "vp9", "--root", "X"], "--video-codec must be one of h264, libsvtav1"),
        (["--robot", "panda", "--executor", "k8s", "--root", "X"], "--executor must be local or slurm"),
        (["--robot", "panda", "--executor", "slurm", "--root", "X"], "--executor slurm needs --slurm-partition"),
        (["--robot", "panda", "--noise", "dart,push=3", "--root", "X"], "--noise: cannot read 'push=3'; use none, dart"),
        (["--robot", "panda", "--noise", "pos_std=big", "--root", "X"], "--noise: pos_std='big' is not a number"),
        (["--robot", "panda", "--noise", "push_prob=2", "--root", "X"], "push_prob must be in [0, 1]"),
    ],
)
def test_bad_inputs_give_clear_errors(args, message, tmp_path, capsys):
    args = [str(tmp_path / a) if a == "X" else a for a in args]
    assert cli_main(["record", *args]) == 2
    assert message in capsys.readouterr().err


def test_lerobot_default_codec_records(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = record(_cfg(tmp_path / "av1", task="pick", episodes=1, video_codec="libsvtav1"))
    ds = LeRobotDataset("modattn/panda_pick", root=root, video_backend="pyav")
    assert ds.meta.features[CAMERA]["info"]["video.codec"] == "av1"
    assert tuple(ds[0][CAMERA].shape) == (3, SIZE, SIZE)
    assert feature_meta(ds.meta.features, "recording")["video_codec"] == "libsvtav1"


def test_ffmpeg_messages_stay_off_stderr():
    """LeRobot hands FFmpeg's log back to FFmpeg's printer after each episode; x264 then prints a
    summary per video unless the recorder lowers FFmpeg's level."""
    script = """
import sys, av, numpy as np
from modattn_data.record.video_codecs import quiet_ffmpeg_log, rgb_encoder
if sys.argv[1] == "quiet":
    quiet_ffmpeg_log()
av.logging.restore_default_callback()
encoder = rgb_encoder("h264")
with av.open(sys.argv[2], "w") as container:
    stream = container.add_stream(encoder.vcodec, 20, options=encoder.get_codec_options(1, as_strings=True))
    stream.pix_fmt, stream.width, stream.height = encoder.pix_fmt, 32, 32
    for i in range(4):
        container.mux(stream.encode(av.VideoFrame.from_ndarray(np.full((32, 32, 3), 40 * i, np.uint8), format="rgb24")))
    container.mux(stream.encode())
"""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        runs = {mode: subprocess.run([sys.executable, "-c", script, mode, f"{d}/{mode}.mp4"], capture_output=True,
                                     text=True, check=True) for mode in ("loud", "quiet")}
    assert "[libx264" in runs["loud"].stderr  # the check can fail: without it x264 talks
    assert "[libx264" not in runs["quiet"].stderr
