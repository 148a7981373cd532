"""The scene, the experts and `modattn-data record` (issue: Foundation and record)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from modattn_data.cli import main as cli_main
from modattn_data.errors import ConfigError
from modattn_data.record.recorder import EPISODES_META, RECORDING_META, RecordConfig, record
from modattn_data.sim.episode import SETTLE_STEPS, run_expert_episode
from modattn_data.sim.experts import make_expert
from modattn_data.sim.instructions import VERBS, generate, phrasings, phrasings_in_split, split_of
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.robots import TESTED_ROBOTS
from modattn_data.sim.scene import make_env
from modattn_data.sim.tasks import TASK_NAMES

SIZE = 48  # small camera for fast tests


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> dict[str, Path]:
    """Two-episode recordings (pick then push) on each tested robot."""
    roots = {}
    for robot in TESTED_ROBOTS:
        root = tmp_path_factory.mktemp("rec") / f"{robot}_ds"
        record(RecordConfig(robot=robot, task="all", episodes=2, root=str(root), camera_size=SIZE, quiet=True))
        roots[robot] = root
    return roots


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


def test_render_settings_reach_the_model_and_forking_stops_after_rendering():
    from modattn_data.record.processes import can_fork

    env = make_env("panda", camera_size=32, render_samples=4)
    env.reset()
    model = env.sim.model._model
    assert model.vis.quality.offsamples == 4
    floor = model.geom("floor").matid
    assert model.mat_reflectance[floor] == 0.0  # robosuite's floor has 0.01 (see scene.py)
    assert env.sim._render_context_offscreen.con.offSamples == 4
    # This process now holds a GL driver: a forked helper would hang in Mesa, so none is forked.
    assert not can_fork()
    env.close()
    with pytest.raises(ValueError, match="render_samples must be one of"):
        make_env("panda", camera_size=32, render_samples=3)


def test_part_writer_reports_a_failed_episode(tmp_path):
    from modattn_data.record.part_writer import PartWriter, PartWriterError

    core = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    writer = PartWriter(background=True, core=core)
    try:
        tmp, part = tmp_path / "episode_000000.tmp", tmp_path / "episode_000000"
        features = {"x": {"dtype": "float32", "shape": (2,), "names": None}}
        writer.begin(tmp, dict(repo_id="t/t", fps=20, features=features, use_videos=False))
        writer.add_frame({"x": np.zeros(3, np.float32), "task": "t"})  # wrong shape
        writer.save(tmp, part, {})
        with pytest.raises(PartWriterError, match="writing the episode failed"):
            writer.flush()
        assert not part.exists()
        if sys.platform.startswith("linux"):  # a background writer yields the CPU to the simulation
            from modattn_data.record.processes import BACKGROUND_NICENESS

            assert os.getpriority(os.PRIO_PROCESS, writer._process.pid) == BACKGROUND_NICENESS
            assert os.sched_getaffinity(writer._process.pid) == {core}  # and keeps to its core
        writer.begin(tmp, dict(repo_id="t/t", fps=20, features=features, use_videos=False))
        writer.add_frame({"x": np.ones(2, np.float32), "task": "t"})
        writer.save(tmp, part, {"note.txt": "ok"})
        writer.flush()
        assert (part / "meta" / "note.txt").read_text() == "ok" and not tmp.exists()
    finally:
        writer.close()


def test_part_writer_sends_frames_in_batches_and_in_order(tmp_path):
    from modattn_data.record.part_writer import FRAMES_PER_REQUEST, PartWriter

    writer = PartWriter()
    sent: list[tuple] = []
    put = writer._requests.put
    writer._requests.put = lambda request: (sent.append(request), put(request))
    try:
        tmp, part = tmp_path / "episode_000000.tmp", tmp_path / "episode_000000"
        features = {"x": {"dtype": "float32", "shape": (1,), "names": None}}
        writer.begin(tmp, dict(repo_id="t/t", fps=20, features=features, use_videos=False))
        for i in range(FRAMES_PER_REQUEST + 3):  # a failed attempt: its frames go before the discard
            writer.add_frame({"x": np.array([-1.0], np.float32), "task": "t"})
        writer.discard()
        n = 2 * FRAMES_PER_REQUEST + 5
        for i in range(n):
            writer.add_frame({"x": np.array([i], np.float32), "task": "t"})
        writer.save(tmp, part, {})
        writer.flush()
    finally:
        writer.close()
    kinds = [(r[0], len(r[1])) if r[0] == "frames" else r[0] for r in sent]
    k = FRAMES_PER_REQUEST
    assert kinds == ["begin", ("frames", k), ("frames", 3), "discard", ("frames", k), ("frames", k), ("frames", 5),
                     "save", "close"]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("t/t", root=part)
    assert [ds[i]["x"].item() for i in range(len(ds))] == list(range(n))


_SLOTS_ROUNDTRIP = """
import sys
from pathlib import Path
import numpy as np
import modattn_data.record.part_writer as part_writer
from lerobot.datasets.lerobot_dataset import LeRobotDataset

part_writer.SLOTS_BYTES = 1  # the smallest ring: 8 slots, reused
key, shape = "observation.images.cam", (8, 6, 3)
tmp_path = Path(sys.argv[1])
writer = part_writer.PartWriter(image_shapes={key: shape})
try:
    assert writer._slots is not None and writer._slots.slots == part_writer.MIN_SLOTS
    rng = np.random.default_rng(6)
    images = [rng.integers(0, 256, size=shape).astype(np.uint8) for _ in range(30)]
    features = {key: {"dtype": "image", "shape": shape, "names": ["height", "width", "channels"]},
                "x": {"dtype": "float32", "shape": (1,), "names": None}}
    tmp, part = tmp_path / "episode_000000.tmp", tmp_path / "episode_000000"
    writer.begin(tmp, dict(repo_id="t/t", fps=20, features=features, use_videos=False))
    for i, image in enumerate(images):
        frame = {key: image, "x": np.array([i], np.float32), "task": "t"}
        writer.add_frame(frame)
        assert frame[key] is image  # the caller's frame is left alone
        image[:] = 0  # the slot holds a copy: changing the frame afterwards changes nothing
    writer.save(tmp, part, {})
    writer.flush()
finally:
    writer.close()
rng = np.random.default_rng(6)
ds = LeRobotDataset("t/t", root=part)
for i in range(30):  # PNG in the parquet file: lossless, in order
    expected = rng.integers(0, 256, size=shape).astype(np.uint8)
    got = (ds[i][key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(got, expected, err_msg=f"frame {i}")
    assert ds[i]["x"].item() == i
print("ok")
"""


def test_images_reach_the_part_writer_through_a_ring_of_shared_slots(tmp_path):
    # In a fresh process: this one may have rendered already, and then its helpers are spawned,
    # which send images through the pipe instead (part_writer.FrameSlots).
    out = subprocess.run([sys.executable, "-c", _SLOTS_ROUNDTRIP, str(tmp_path)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_image_embedding_is_skipped_only_when_nothing_needs_it(tmp_path, monkeypatch):
    import datasets
    import lerobot.datasets.dataset_writer as dataset_writer
    from PIL import Image

    from modattn_data.record.lerobot_speedups import skip_needless_image_embedding

    lerobot_embed_images = dataset_writer.embed_images
    monkeypatch.setattr(dataset_writer, "embed_images", lerobot_embed_images)  # restored after the test
    skip_needless_image_embedding()
    skip_needless_image_embedding()  # twice wraps LeRobot's function once
    ours = dataset_writer.embed_images
    assert ours is not lerobot_embed_images and ours.__wrapped__ is lerobot_embed_images

    # Videos are not columns: without image features the table LeRobot would rebuild is the same.
    plain = datasets.Dataset.from_dict(
        {"action": [[0.5, 1.0]] * 3, "index": [0, 1, 2]},
        features=datasets.Features({"action": datasets.Sequence(datasets.Value("float32"), length=2),
                                    "index": datasets.Value("int64")}),
    )
    assert ours(plain) is plain
    assert lerobot_embed_images(plain).with_format("arrow")[:].equals(plain.with_format("arrow")[:])

    # With an image column LeRobot's function runs: the file's bytes end up in the table.
    Image.new("RGB", (4, 4), (255, 0, 0)).save(tmp_path / "red.png")
    images = datasets.Dataset.from_dict({"image": [str(tmp_path / "red.png")]},
                                        features=datasets.Features({"image": datasets.Image()}))
    embedded = ours(images).with_format("arrow")[:]
    assert embedded.column("image")[0]["bytes"].as_py() == (tmp_path / "red.png").read_bytes()
    assert embedded.equals(lerobot_embed_images(images).with_format("arrow")[:])


def _encode_small_video(root: Path, frames: list[np.ndarray]) -> list[bytes]:
    """Frames through LeRobot's streaming encoder (as the part writer runs it); the video's packets."""
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from modattn_data.record.video_codecs import rgb_encoder

    size = frames[0].shape[0]
    features = {"observation.images.cam": {"dtype": "video", "shape": (size, size, 3),
                                           "names": ["height", "width", "channels"]}}
    ds = LeRobotDataset.create(repo_id="test/enc", root=root, fps=20, features=features, use_videos=True,
                               video_backend="pyav", streaming_encoding=True, encoder_threads=1,
                               rgb_encoder=rgb_encoder("h264"))
    for frame in frames:
        ds.add_frame({"observation.images.cam": frame, "task": "t"})
    ds.save_episode()
    ds.finalize()
    (video,) = sorted(root.glob("videos/**/*.mp4"))
    with av.open(str(video)) as container:
        return [bytes(packet) for packet in container.demux(video=0) if packet.size]


def test_frames_reach_the_encoder_without_pil_and_encode_the_same(tmp_path, monkeypatch):
    import lerobot.datasets.video_utils as video_utils

    from modattn_data.record.lerobot_speedups import encode_frames_from_arrays

    monkeypatch.setattr(video_utils, "Image", video_utils.Image)  # restored after the test
    monkeypatch.setattr(video_utils, "av", video_utils.av)
    rng = np.random.default_rng(4)
    base = rng.integers(0, 256, size=(48, 48, 3)).astype(np.uint8)
    # contiguous frames and flipped views (robosuite's images can be views of the rendered buffer)
    frames = [np.roll(base, i, axis=1) for i in range(6)] + [np.roll(base, i, axis=0)[::-1] for i in range(6)]
    theirs = _encode_small_video(tmp_path / "lerobot", frames)
    encode_frames_from_arrays()
    encode_frames_from_arrays()  # twice installs once
    assert not isinstance(video_utils.Image._real, type(video_utils.Image))
    assert type(video_utils.Image.fromarray(frames[-1])).__name__ == "_ArrayImage"  # the short way is taken
    ours = _encode_small_video(tmp_path / "ours", frames)
    assert len(ours) == len(frames) and ours == theirs
    # Anything but an RGB uint8 array is PIL's and PyAV's as before.
    gray = video_utils.Image.fromarray(base[..., 0])
    assert gray.mode == "L" and video_utils.av.VideoFrame.from_image(gray.convert("RGB")).format.name == "rgb24"
    assert video_utils.av.open is __import__("av").open


def test_datasets_in_the_part_writer_get_random_fingerprints(monkeypatch):
    import datasets
    import datasets.arrow_dataset as arrow_dataset

    from modattn_data.record.lerobot_speedups import random_dataset_fingerprints

    monkeypatch.setattr(arrow_dataset, "generate_fingerprint", arrow_dataset.generate_fingerprint)
    table = {"index": list(range(50))}
    hashed = datasets.Dataset.from_dict(table)._fingerprint
    assert datasets.Dataset.from_dict(table)._fingerprint == hashed  # datasets hashes the table
    random_dataset_fingerprints()
    random_dataset_fingerprints()
    a, b = datasets.Dataset.from_dict(table), datasets.Dataset.from_dict(table)
    assert len({a._fingerprint, b._fingerprint, hashed}) == 3
    assert a.with_format("arrow")[:].equals(b.with_format("arrow")[:])


def test_level_counts_equal_bincount_for_any_channel_count():
    from modattn_data.record.lerobot_speedups import level_counts

    rng = np.random.default_rng(5)
    for channels in (1, 3, 4, 6):  # 6: more than OpenCV takes, counted with NumPy
        batch = rng.integers(0, 256, size=(5000, channels)).astype(np.uint8)
        batch[:100] = 255  # the top level
        expected = np.stack([np.bincount(batch[:, i], minlength=256) for i in range(channels)])
        got = level_counts(batch)
        assert got.dtype == np.int64 and got.shape == (channels, 256)
        np.testing.assert_array_equal(got, expected)
    frame = rng.integers(0, 256, size=(24, 32, 3)).astype(np.uint8)  # a strided (pixels, channels) view
    view = frame.transpose(2, 0, 1).transpose(1, 2, 0).reshape(-1, 3)[::2]
    np.testing.assert_array_equal(level_counts(view), np.stack([np.bincount(view[:, i], minlength=256) for i in range(3)]))


def test_image_statistics_from_level_counts_match_lerobot(monkeypatch):
    import lerobot.datasets.compute_stats as compute_stats

    from modattn_data.record.lerobot_speedups import count_image_statistics

    lerobot_stats = compute_stats.RunningQuantileStats
    monkeypatch.setattr(compute_stats, "RunningQuantileStats", lerobot_stats)  # restored after the test
    count_image_statistics()
    count_image_statistics()  # twice installs once
    ours = compute_stats.RunningQuantileStats
    assert ours is not lerobot_stats and ours.__wrapped__ is lerobot_stats

    rng = np.random.default_rng(3)
    # Frames as the encoder thread passes them, (pixels, channels) uint8. Some stay inside the range
    # seen so far (their counts wait), others widen it in either direction (the histograms are
    # re-binned on the way).
    widths = [0, 0, 0, 1, 0, 2, 2, 4, 3]
    frames = [rng.integers(100 - 20 * w, 130 + 25 * w, size=(64 * 48, 3)).astype(np.uint8) for w in widths]
    frames[2][:, 1] = 7  # a constant channel in one frame
    theirs_tracker, ours_tracker = lerobot_stats(), ours()
    for i, frame in enumerate(frames):
        theirs_tracker.update(frame)
        ours_tracker.update(frame)
        if i == 4:  # read on the way: binning what is pending early changes nothing
            for h_theirs, h_ours in zip(theirs_tracker._histograms, ours_tracker.histograms, strict=True):
                np.testing.assert_array_equal(h_theirs, h_ours)
    theirs, got = theirs_tracker.get_statistics(), ours_tracker.get_statistics()
    for h_theirs, h_ours in zip(theirs_tracker._histograms, ours_tracker.histograms, strict=True):
        np.testing.assert_array_equal(h_theirs, h_ours)
    assert theirs.keys() == got.keys()
    for key in theirs:
        assert got[key].dtype == theirs[key].dtype and got[key].shape == theirs[key].shape, key
        if key in ("mean", "std"):  # LeRobot sums float32 squares: its std is off by about 1e-4
            np.testing.assert_allclose(got[key], theirs[key], rtol=1e-3, err_msg=key)
        else:
            np.testing.assert_array_equal(got[key], theirs[key], err_msg=key)
    exact = np.concatenate(frames).astype(np.float64)
    np.testing.assert_allclose(got["mean"], exact.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(got["std"], exact.std(axis=0), rtol=1e-5)

    # Anything but uint8 goes through LeRobot's code: bit for bit the same.
    values = rng.normal(size=(200, 4)).astype(np.float32)
    a, b = lerobot_stats(), ours()
    a.update(values)
    b.update(values)
    for key, value in a.get_statistics().items():
        np.testing.assert_array_equal(b.get_statistics()[key], value, err_msg=key)
    # A float batch after 8-bit ones: the pending counts are binned before LeRobot's update.
    a, b = lerobot_stats(), ours()
    for tracker in (a, b):
        tracker.update(frames[0])
        tracker.update(frames[5].astype(np.float32))
    for h_theirs, h_ours in zip(a._histograms, b.histograms, strict=True):
        np.testing.assert_array_equal(h_theirs, h_ours)
    for key, value in a.get_statistics().items():
        if key in ("mean", "std"):
            np.testing.assert_allclose(b.get_statistics()[key], value, rtol=1e-3, err_msg=key)
        else:
            np.testing.assert_array_equal(b.get_statistics()[key], value, err_msg=key)


def test_camera_sees_the_table_upright():
    env = make_env("panda", camera_size=64)
    env.layout_rng = np.random.default_rng(0)
    obs = env.reset()
    img = obs["workspace_image"]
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


@pytest.mark.parametrize("robot", TESTED_ROBOTS)
def test_recording_loads_with_stock_lerobot(recorded, robot):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = recorded[robot]
    ds = LeRobotDataset(f"modattn/{robot}_all", root=root, video_backend="pyav")
    assert ds.num_episodes == 2 and ds.fps == 20
    feats = ds.meta.features
    env = make_env(robot, cameras=())
    n_joints = len(env.arm_joint_names())
    assert feats["observation.state"]["names"] == env.arm_joint_names() + ["gripper"]
    assert feats["action"]["names"] == ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    item = ds[0]
    assert tuple(item["observation.images.workspace"].shape) == (3, SIZE, SIZE)
    assert tuple(item["observation.state"].shape) == (n_joints + 1,)
    assert tuple(item["action"].shape) == (7,)
    assert tuple(item["sim.object_pos"].shape) == (3 * len(OBJECT_NAMES),)
    # The instruction is the frame's task, and episode metadata sits beside it.
    episodes = [json.loads(line) for line in (root / "meta" / EPISODES_META).read_text().splitlines()]
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert [e["task"] for e in episodes] == ["pick", "push"]
    assert item["task"] == episodes[0]["instruction"]
    assert {"robot", "target", "seed", "layout", "expert_success"} <= set(episodes[0])
    recording = json.loads((root / "meta" / RECORDING_META).read_text())
    assert recording["robot"] == robot and recording["video_codec"] == "h264"
    assert feats["observation.images.workspace"]["info"]["video.codec"] == "h264"
    # Ground truth is consistent: the target position is the target's entry in the object list.
    obj = item["sim.object_pos"].reshape(-1, 3)[int(item["sim.target_index"])]
    np.testing.assert_allclose(obj.numpy(), item["sim.target_pos"].numpy(), atol=1e-6)
    # Actions are absolute goals in the base frame near the EE, not deltas.
    assert np.linalg.norm(item["action"][:3].numpy() - item["sim.ee_pos"].numpy()) < 0.1
    env.close()


def test_same_seed_gives_identical_frames(recorded, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    again = tmp_path / "again"
    record(RecordConfig(robot="panda", task="all", episodes=1, root=str(again), camera_size=SIZE, quiet=True))
    a = LeRobotDataset("modattn/panda_all", root=recorded["panda"], video_backend="pyav")
    b = LeRobotDataset("modattn/panda_all", root=again, video_backend="pyav")
    n = b.num_frames
    cols = ["observation.state", "action", "sim.ee_pos", "sim.object_pos"]
    ta = a.hf_dataset.with_format("numpy")[:n]
    tb = b.hf_dataset.with_format("numpy")[:n]
    for c in cols:
        np.testing.assert_array_equal(ta[c], tb[c])
    for idx in (0, n // 2, n - 1):
        np.testing.assert_array_equal(
            a[idx]["observation.images.workspace"].numpy(), b[idx]["observation.images.workspace"].numpy()
        )


def test_workers_give_the_same_episodes(recorded, tmp_path):
    import pandas as pd

    par = tmp_path / "par"
    record(RecordConfig(robot="ur5e", task="all", episodes=2, root=str(par), camera_size=SIZE, workers=2, quiet=True))
    one = pd.concat(pd.read_parquet(p) for p in sorted((recorded["ur5e"] / "data").rglob("*.parquet")))
    two = pd.concat(pd.read_parquet(p) for p in sorted((par / "data").rglob("*.parquet")))
    np.testing.assert_array_equal(np.stack(one["action"]), np.stack(two["action"]))
    np.testing.assert_array_equal(np.stack(one["observation.state"]), np.stack(two["observation.state"]))
    assert list(one["episode_index"]) == list(two["episode_index"])


def test_workers_get_the_last_episodes_in_the_order_that_ends_soonest(tmp_path):
    """Episodes go to free workers by index; the last few in the order expected to end the
    recording soonest, from the lengths of finished episodes of the same task (else of all)."""
    from modattn_data.record.recorder import EpisodeOrder, EpisodeSpec

    cfg = RecordConfig(robot="panda", task="all", episodes=12, root=str(tmp_path / "ds"))
    assert [EpisodeSpec.make(cfg, i).task for i in (0, 1, 2, 8, 9, 10, 11)] == [
        "pick", "push", "putdown", "putdown", "pick", "push", "putdown"]

    def done(i, frames, now):
        order.finished({"episode_index": i, "task": EpisodeSpec.make(cfg, i).task, "num_frames": frames}, now)

    # Two workers A and B, 0.1 s per frame: a pick is 40 frames, a push 50, a putdown 70.
    order = EpisodeOrder(cfg, [0, 1, 2, 8, 9, 10, 11], final_window=3)
    assert [order.pop(0.0), order.pop(0.0)] == [0, 1]  # A, B
    assert order.expected_frames(2) == 0.0  # nothing finished yet
    done(0, 40, 4.0)
    assert order.expected_frames(2) == 40.0  # no putdown finished: the mean of all
    assert order.pop(4.0) == 2  # A; five left, more than the final window: by index
    done(1, 50, 5.0)
    assert order.pop(5.0) == 8  # B, a putdown expected to end at 12 s
    done(2, 70, 11.0)
    assert order.expected_frames(11) == 70.0
    # A is free at 11 s with a pick (4 s), a push (5 s) and a putdown (7 s) left. The putdown first
    # (longest first) would end the recording at 21 s; the pick first lets it end at 20 s.
    assert order.pop(11.0) == 9
    done(8, 70, 12.0)
    assert order.pop(12.0) == 11  # B: the putdown now ends at 19 s, A's push at 20 s
    assert order.pop(15.0) == 10 and not order

    # With nothing finished, the last ones keep their index order.
    fresh = EpisodeOrder(cfg, [3, 1, 2], final_window=4)
    assert [fresh.pop(0.0) for _ in range(3)] == [1, 2, 3]


def test_resume_after_kill_keeps_finished_episodes(tmp_path):
    root = tmp_path / "killed"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, "-m", "modattn_data.cli", "record", "--robot", "kinova3", "--task", "pick",
           "--episodes", "3", "--root", str(root), "--camera-size", "32", "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = root.with_name(root.name + ".parts")
    deadline = time.time() + 240
    while time.time() < deadline and not list(parts.glob("episode_000000")):
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (parts / "episode_000000").exists(), "the first episode should have finished before the kill"
    assert not (root / "meta" / "info.json").exists()
    # Without --resume the interrupted recording is not silently overwritten.
    with pytest.raises(ConfigError, match="--resume"):
        record(RecordConfig(robot="kinova3", task="pick", episodes=3, root=str(root), camera_size=32, quiet=True))
    first = (parts / "episode_000000" / "meta" / EPISODES_META).read_text()
    record(RecordConfig(robot="kinova3", task="pick", episodes=3, root=str(root), camera_size=32, resume=True, quiet=True))
    episodes = [json.loads(line) for line in (root / "meta" / EPISODES_META).read_text().splitlines()]
    assert len(episodes) == 3 and json.loads(first)["layout"] == episodes[0]["layout"]
    assert not parts.exists()
    # Resuming with another robot is refused with the reason.
    with pytest.raises(ConfigError, match="robot"):
        record(RecordConfig(robot="panda", task="pick", episodes=4, root=str(root), camera_size=32, resume=True, quiet=True))


def test_finished_units_and_stale_parts(tmp_path):
    from modattn_data.record.recorder import _drop_parts_inside_shards, finished_units

    for name in ("episode_000000", "episode_000001", "shard_000000_000001", "episode_000002", "episode_000003.tmp"):
        (tmp_path / name).mkdir()
    _drop_parts_inside_shards(tmp_path)
    assert [(a, b, d.name) for a, b, d in finished_units(tmp_path)] == [
        (0, 1, "shard_000000_000001"), (2, 2, "episode_000002")]


def test_background_shards_and_resume_give_the_same_dataset(recorded, tmp_path, monkeypatch):
    """Shards merged while recording, and a run killed between writing a shard and deleting its
    parts, end in the same dataset as a plain recording."""
    import shutil

    import pandas as pd

    import modattn_data.record.recorder as rec

    monkeypatch.setattr(rec, "SHARD_EPISODES", 2)
    root = tmp_path / "sharded"
    cfg = RecordConfig(robot="panda", task="all", episodes=3, root=str(root), camera_size=SIZE, quiet=True)
    cfg.validate()
    parts = rec.parts_dir_for(root)
    parts.mkdir(parents=True)
    recorder = rec.EpisodeRecorder(cfg)
    try:
        dirs = [parts / f"episode_{i:06d}" for i in range(2)]
        for i, d in enumerate(dirs):
            recorder.record(i, d)
        recorder.flush()  # the last part is written in the background
        kept = tmp_path / "stale"
        shutil.copytree(dirs[1], kept)
        shard = rec.make_shard(cfg, dirs)
        assert shard.name == "shard_000000_000001" and not dirs[0].exists()
        shutil.copytree(kept, dirs[1])  # as if killed before the parts were deleted
    finally:
        recorder.close()
    record(RecordConfig(robot="panda", task="all", episodes=3, root=str(root), camera_size=SIZE, resume=True,
                        quiet=True))
    eps = [json.loads(line) for line in (root / "meta" / EPISODES_META).read_text().splitlines()]
    assert [e["episode_index"] for e in eps] == [0, 1, 2] and [e["task"] for e in eps] == ["pick", "push", "putdown"]
    ref = pd.concat(pd.read_parquet(p) for p in sorted((recorded["panda"] / "data").rglob("*.parquet")))
    got = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))
    got = got[got["episode_index"] < 2]
    np.testing.assert_array_equal(np.stack(ref["action"]), np.stack(got["action"]))
    assert list(ref["episode_index"]) == list(got["episode_index"])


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
    ],
)
def test_bad_inputs_give_clear_errors(args, message, tmp_path, capsys):
    args = [str(tmp_path / a) if a == "X" else a for a in args]
    assert cli_main(["record", *args]) == 2
    assert message in capsys.readouterr().err


def test_lerobot_default_codec_records_and_resumes_only_with_it(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "av1"
    record(RecordConfig(robot="panda", task="pick", episodes=1, root=str(root), camera_size=SIZE,
                        video_codec="libsvtav1", quiet=True))
    ds = LeRobotDataset("modattn/panda_pick", root=root, video_backend="pyav")
    assert ds.meta.features["observation.images.workspace"]["info"]["video.codec"] == "av1"
    assert tuple(ds[0]["observation.images.workspace"].shape) == (3, SIZE, SIZE)
    with pytest.raises(ConfigError, match="video_codec: dataset has 'libsvtav1', this run asks for 'h264'"):
        record(RecordConfig(robot="panda", task="pick", episodes=2, root=str(root), camera_size=SIZE, resume=True,
                            quiet=True))
    # recordings from before the option were written with LeRobot's default
    meta = root / "meta" / RECORDING_META
    old = json.loads(meta.read_text())
    del old["video_codec"]
    meta.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="video_codec: dataset has 'libsvtav1'"):
        record(RecordConfig(robot="panda", task="pick", episodes=2, root=str(root), camera_size=SIZE, resume=True,
                            quiet=True))


def test_ffmpeg_messages_stay_off_stderr():
    """LeRobot hands FFmpeg's log back to FFmpeg's printer after each episode; x264 then prints a
    summary per video unless the recorder's processes lower FFmpeg's level."""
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


def test_episode_metadata_from_arrow_matches_lerobot(recorded, tmp_path):
    import lerobot.datasets.dataset_metadata as dataset_metadata
    from lerobot.datasets.io_utils import load_episodes

    from modattn_data import lerobot_speedups

    lerobot_loader = dataset_metadata.load_episodes
    with lerobot_speedups.episode_metadata_from_arrow():
        with lerobot_speedups.episode_metadata_from_arrow():  # nested, as concurrent merges do
            pass
        assert dataset_metadata.load_episodes is not lerobot_loader
        for root in recorded.values():
            ours, theirs = dataset_metadata.load_episodes(root), load_episodes(root)
            assert ours.column_names == theirs.column_names and ours.features == theirs.features
            assert ours.data.table.equals(theirs.data.table)
            assert not any(c.startswith("stats/") for c in ours.column_names)
            assert ours[-1] == theirs[-1]
        with pytest.raises(FileNotFoundError, match="does not contain any parquet file"):
            dataset_metadata.load_episodes(tmp_path)
    assert dataset_metadata.load_episodes is lerobot_loader


def test_existing_dataset_is_not_overwritten(recorded):
    with pytest.raises(ConfigError, match="already holds a dataset with 2 episodes"):
        record(RecordConfig(robot="panda", task="all", episodes=3, root=str(recorded["panda"]), camera_size=SIZE, quiet=True))


def test_background_merges_grow_in_tiers_and_take_all_in_the_final_stretch(tmp_path, monkeypatch):
    import modattn_data.record.recorder as rec

    monkeypatch.setattr(rec, "SHARD_EPISODES", 2)

    def units(*names):
        return [(*rec._unit_range(tmp_path / n), tmp_path / n) for n in names]

    def merge(names, final_stretch=False):
        return [d.name for d in rec._next_merge(units(*names), final_stretch)]

    # two parts make a shard, two shards of the same size a larger one; gaps split runs
    assert merge(["episode_000000", "episode_000001"]) == ["episode_000000", "episode_000001"]
    assert merge(["shard_000000_000001", "episode_000002", "episode_000004"]) == []
    assert merge(["shard_000000_000001", "shard_000002_000003", "episode_000004"]) == [
        "shard_000000_000001", "shard_000002_000003"]
    # the final stretch merges the longest run of consecutive units at once
    assert merge(["shard_000000_000003", "episode_000004", "episode_000006"], final_stretch=True) == [
        "shard_000000_000003", "episode_000004"]
    assert merge(["shard_000000_000003"], final_stretch=True) == []
    # a shard inside a larger one (a run killed before deleting its sources) is dropped
    for name in ("shard_000000_000001", "shard_000000_000003", "episode_000003", "episode_000004"):
        (tmp_path / name).mkdir()
    rec._drop_parts_inside_shards(tmp_path)
    assert [d.name for _, _, d in rec.finished_units(tmp_path)] == ["shard_000000_000003", "episode_000004"]


def _dataset_files(root: Path) -> dict[str, object]:
    """Every file of a dataset: parquet files as (table, row groups), videos as their packets, the
    rest as bytes."""
    import av
    import pyarrow.parquet as pq

    files = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        name = str(path.relative_to(root))
        if path.suffix == ".parquet":
            files[name] = (pq.read_table(path), pq.read_metadata(path).num_row_groups)
        elif path.suffix == ".mp4":
            with av.open(str(path)) as container:
                files[name] = [(p.pts, p.dts, p.duration, bytes(p)) for p in container.demux(video=0) if p.size]
        else:
            files[name] = path.read_bytes()
    return files


@pytest.mark.parametrize("rotate", [False, True], ids=["one-file", "new-files"])
def test_merge_appends_written_once_match_lerobot(recorded, tmp_path, monkeypatch, rotate):
    import lerobot.datasets.aggregate as aggregate

    from modattn_data import lerobot_speedups

    source = recorded["panda"]
    roots = [source] * 5
    video = next(source.glob("videos/**/*.mp4")).stat().st_size / 2**20
    data = aggregate.get_parquet_file_size_in_mb(next(source.glob("data/**/*.parquet")))
    # new-files: LeRobot starts a new file after every three sources (a fourth would pass the size)
    sizes = {"video_files_size_in_mb": 3.5 * video, "data_files_size_in_mb": 3.5 * data} if rotate else {}
    with lerobot_speedups.appends_written_once():  # installs the deferring functions
        pass
    concatenate = lerobot_speedups._aggregate_originals["concatenate_video_files"]
    concatenations = []  # the inputs of each concatenation LeRobot's function runs inside the block

    def counted(inputs, *args, **kwargs):
        concatenations.append(len(inputs))
        return concatenate(inputs, *args, **kwargs)

    merged = {}
    for how in ("lerobot", "once"):
        if how == "once":
            monkeypatch.setitem(lerobot_speedups._aggregate_originals, "concatenate_video_files", counted)
        out = tmp_path / how
        with lerobot_speedups.appends_written_once() if how == "once" else contextlib.nullcontext():
            aggregate.aggregate_datasets(repo_ids=["t/m"] * len(roots), aggr_repo_id="t/m", roots=roots,
                                         aggr_root=out, **sizes)
        merged[how] = _dataset_files(out)
    lerobot_files, once_files = merged["lerobot"], merged["once"]
    assert list(once_files) == list(lerobot_files)
    videos = [name for name in lerobot_files if name.endswith(".mp4")]
    assert len(videos) == (2 if rotate else 1) and len(lerobot_files[videos[0]]) > 0
    for name, content in lerobot_files.items():
        if name.endswith(".parquet"):
            assert once_files[name][0].equals(content[0]) and once_files[name][1] == content[1], name
        else:
            assert once_files[name] == content, name
    # one concatenation per destination file (LeRobot's appends: one per source after the first)
    assert concatenations == ([3, 2] if rotate else [5])
    # outside the block LeRobot's own appends run again
    assert not lerobot_speedups._pending.active and not lerobot_speedups._pending.videos
