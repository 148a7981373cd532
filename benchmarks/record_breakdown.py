"""Where `modattn-data record` spends its time beyond the simulation: LeRobot's calls, timed one by one.

    python benchmarks/record_breakdown.py --episodes 4 --camera-size 224 --merge-sources 12

1. Records `--episodes` episodes with one `EpisodeRecorder` (one part dataset each) and times every
   call into LeRobot: `LeRobotDataset.create`, `add_frame` (and inside it the hand-over of the image to
   the streaming encoder), `save_episode`, `finalize`, `clear_episode_buffer` (a failed attempt).
   These run in the recorder's part-writer process; the simulating process's side is timed too:
   queueing a frame (`PartWriter.add_frame`) and waiting for the previous part (`PartWriter.save`).
   Also the CPU time per frame of the simulating process and of the part writer (all its threads).
   `--lerobot-embed-images` keeps LeRobot's row-by-row image embedding in `save_episode`, which the
   recorder skips for datasets without image columns (lerobot_speedups.skip_needless_image_embedding).
   `--lerobot-image-stats` keeps LeRobot's per-pixel image statistics in the streaming encoder, which
   the recorder computes from level counts (lerobot_speedups.count_image_statistics).
   `--lerobot-frame-conversion` keeps LeRobot's PIL detour for each frame on its way to the encoder
   (lerobot_speedups.encode_frames_from_arrays); `--lerobot-fingerprints` lets `datasets` hash each
   episode's table in `save_episode` (lerobot_speedups.random_dataset_fingerprints).
2. Times the final merge of `--merge-sources` one-episode parts (copies of the recorded ones): all
   parts at once, as the recorder did before shards, and as it does now (the first 8 merged into a
   shard beforehand, in the background while recording, then one shard + the rest).
   `--lerobot-episode-metadata` lets the merges load each source's episode metadata with LeRobot's
   loader, which the recorder replaces (lerobot_speedups.episode_metadata_from_arrow);
   `--lerobot-appends` lets LeRobot rewrite a destination file for every source appended to it,
   which the recorder's merges avoid (lerobot_speedups.appends_written_once).
3. Times the streaming encoder's image statistics on the first part's frames (decoded from its
   video): LeRobot's `RunningQuantileStats` against `CountingQuantileStats`, CPU per frame, and
   whether their histograms are identical.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import psutil


def _timed(log_dir: Path, owner, name: str, label: str | None = None) -> None:
    """Time every call of owner.name, in whichever process it runs (a JSON line per call)."""
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t, cpu = time.perf_counter(), time.thread_time()
        try:
            return original(*args, **kwargs)
        finally:
            _log_call(log_dir, label or name, time.perf_counter() - t, time.thread_time() - cpu)

    setattr(owner, name, wrapper)


def _log_call(log_dir: Path, name: str, wall: float, cpu: float) -> None:
    with open(log_dir / f"calls_{os.getpid()}.jsonl", "a") as f:
        f.write(json.dumps([name, wall, cpu]) + "\n")


def _read_calls(log_dir: Path) -> dict[str, list[tuple[float, float]]]:
    """{call: [(wall s, CPU s of the calling thread)]}"""
    calls: dict[str, list[tuple[float, float]]] = {}
    for path in sorted(log_dir.glob("calls_*.jsonl")):
        for line in path.read_text().splitlines():
            name, wall, cpu = json.loads(line)
            calls.setdefault(name, []).append((wall, cpu))
    return calls


def _time_image_statistics(part: Path, speedups) -> None:
    """The streaming encoder's per-frame statistics update, on one part's decoded frames."""
    import numpy as np
    from lerobot.datasets.compute_stats import RunningQuantileStats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lerobot_stats = getattr(RunningQuantileStats, "__wrapped__", RunningQuantileStats)
    counting = speedups._running_stats_class()
    ds = LeRobotDataset(part.name, root=part, video_backend="pyav")
    key = ds.meta.camera_keys[0]
    # As the encoder thread passes them: (pixels, channels) uint8, a view of a height-width-channel
    # frame. The layout matters: LeRobot's reductions along the pixel axis are several times faster
    # on channel-major memory.
    frames = [np.ascontiguousarray((ds[i][key].numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0))
              .reshape(-1, 3) for i in range(len(ds))]
    per_frame = {}
    trackers = {}
    for name, cls in (("LeRobot's RunningQuantileStats", lerobot_stats), ("CountingQuantileStats", counting)):
        tracker = cls()
        cpu = time.process_time()
        for frame in frames:
            tracker.update(frame)
        tracker.get_statistics()  # what the encoder reads at the end (the counting class bins then)
        per_frame[name] = 1000 * (time.process_time() - cpu) / len(frames)
        trackers[name] = tracker
    a, b = trackers.values()
    same = all(np.array_equal(x, y) for x, y in zip(a._histograms, b.histograms, strict=True))
    print(f"  image statistics of {key} ({len(frames)} frames of {part.name}), CPU per frame: "
          + ", ".join(f"{name} {ms:.2f} ms" for name, ms in per_frame.items())
          + f"; identical histograms: {'yes' if same else 'NO'}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="panda")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--merge-sources", type=int, default=12)
    p.add_argument("--lerobot-embed-images", action="store_true",
                   help="let save_episode run LeRobot's embed_images (the recorder skips it without image columns)")
    p.add_argument("--lerobot-image-stats", action="store_true",
                   help="let the streaming encoder compute image statistics with LeRobot's own code")
    p.add_argument("--lerobot-episode-metadata", action="store_true",
                   help="let the merges load episode metadata with LeRobot's own loader")
    p.add_argument("--lerobot-appends", action="store_true",
                   help="let the merges rewrite a destination file for every source, as LeRobot does")
    p.add_argument("--lerobot-frame-conversion", action="store_true",
                   help="let the streaming encoder pass each frame through PIL, as LeRobot does")
    p.add_argument("--lerobot-fingerprints", action="store_true",
                   help="let datasets hash each episode's table for its fingerprint, as it does by default")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    import lerobot.datasets.video_utils as video_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import modattn_data.record.lerobot_speedups as speedups
    import modattn_data.record.part_writer as part_writer
    import modattn_data.record.recorder as rec

    # The writer process is forked from this one and looks these up when it starts.
    if args.lerobot_embed_images:
        speedups.skip_needless_image_embedding = lambda: None
    if args.lerobot_image_stats:
        speedups.count_image_statistics = lambda: None
    if args.lerobot_episode_metadata:
        speedups.episode_metadata_from_arrow = contextlib.nullcontext
    if args.lerobot_appends:
        speedups.appends_written_once = contextlib.nullcontext
    if args.lerobot_frame_conversion:
        speedups.encode_frames_from_arrays = lambda: None
    if args.lerobot_fingerprints:
        speedups.random_dataset_fingerprints = lambda: None
    work = Path(tempfile.mkdtemp(prefix="modattn_breakdown_"))
    log_dir = work / "calls"
    log_dir.mkdir()
    for name in ("add_frame", "save_episode", "finalize", "clear_episode_buffer"):
        _timed(log_dir, LeRobotDataset, name)
    _timed(log_dir, video_utils.StreamingVideoEncoder, "feed_frame")
    _timed(log_dir, part_writer.PartWriter, "add_frame", "PartWriter.add_frame (simulating process)")
    _timed(log_dir, part_writer.PartWriter, "save", "PartWriter.save (simulating process)")
    create = LeRobotDataset.create.__func__

    def timed_create(cls, *a, **k):
        t, cpu = time.perf_counter(), time.thread_time()
        try:
            return create(cls, *a, **k)
        finally:
            _log_call(log_dir, "create", time.perf_counter() - t, time.thread_time() - cpu)

    LeRobotDataset.create = classmethod(timed_create)

    cfg = rec.RecordConfig(robot=args.robot, task="all", episodes=args.episodes, root=str(work / "ds"),
                           camera_size=args.camera_size, quiet=True)
    cfg.validate()
    parts = work / "parts"
    parts.mkdir()
    recorder = rec.EpisodeRecorder(cfg)
    writer = psutil.Process(recorder.writer._process.pid)
    cpu_sim0, cpu_writer0 = time.process_time(), sum(writer.cpu_times()[:2])
    t0 = time.perf_counter()
    frames = failed = 0
    for i in range(args.episodes):
        meta = recorder.record(i, parts / f"episode_{i:06d}")
        frames += meta["num_frames"]
        failed += meta["failed_attempts"]
    recorder.flush()
    wall = time.perf_counter() - t0
    cpu_sim, cpu_writer = time.process_time() - cpu_sim0, sum(writer.cpu_times()[:2]) - cpu_writer0
    recorder.close()
    calls = _read_calls(log_dir)
    print(f"{args.robot}, {args.episodes} episodes ({frames} frames, {failed} failed attempts), "
          f"{args.camera_size}x{args.camera_size} camera, {wall:.1f} s")
    print(f"  CPU per frame: simulating process {1000 * cpu_sim / frames:.1f} ms, part writer (all its "
          f"threads) {1000 * cpu_writer / frames:.1f} ms")
    print("  (wall time; the part writer runs at low priority beside the simulation, so its calls also "
          "wait for a core: CPU is the calling thread's own time)")
    for name, ts in calls.items():
        wall, cpu = sum(t for t, _ in ts), sum(c for _, c in ts)
        print(f"  {name:22s} calls {len(ts):5d}  total {wall:7.2f} s  mean {1000 * wall / len(ts):8.2f} ms  "
              f"CPU mean {1000 * cpu / len(ts):8.2f} ms")

    # merging: copies of the recorded parts stand for a longer recording
    recorded = sorted(parts.iterdir())
    many = work / "many"
    many.mkdir()
    sources = []
    for j in range(args.merge_sources):
        d = many / f"episode_{j:06d}"
        shutil.copytree(recorded[j % len(recorded)], d)
        sources.append(d)
    t, cpu = time.perf_counter(), time.process_time()
    rec.merge_parts(cfg, work / "merged_all", sources)
    all_parts, all_cpu = time.perf_counter() - t, time.process_time() - cpu
    n = min(rec.SHARD_EPISODES, len(sources))
    t = time.perf_counter()
    shard = rec.make_shard(cfg, sources[:n])
    shard_s = time.perf_counter() - t
    t = time.perf_counter()
    rec.merge_parts(cfg, work / "merged_shards", [shard] + sources[n:])
    final = time.perf_counter() - t
    print(f"  final merge of {len(sources)} one-episode parts: {all_parts:.2f} s ({all_cpu:.2f} s of CPU)")
    print(f"  with a shard of the first {n} (made beforehand in {shard_s:.2f} s, in the background when "
          f"recording): final merge of 1 shard + {len(sources) - n} parts {final:.2f} s")
    _time_image_statistics(recorded[0], speedups)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
