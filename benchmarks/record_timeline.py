"""Where the time of one `modattn-data record` run goes: start-up, each worker's episodes, the end.

    python benchmarks/record_timeline.py --robot panda --episodes 12 --workers 2 --camera-size 224

Runs `record()` once in this process, after importing the libraries (as the rows of
benchmarks/record_throughput.py do), and reports:

* start-up: from calling `record()` until the first episode starts (the workers' start and scenes);
* per recording process (a worker, or this process with one worker): episodes, frames, seconds
  busy, and CPU per frame of its simulating process and of its part writer (all their threads);
* the tail: from the first recording process running out of episodes until the last episode ends
  (a core has nothing to record meanwhile);
* the end: from the last episode's end until `record()` returns (the last parts written, the final
  merge);
* the merges: those made in the background while recording (shards) and the final one;
* this process's CPU time (with workers it only hands out episodes and merges).

Each episode's line shows which process recorded it, when, and its CPU per frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import psutil


def _log(log_dir: Path, event: dict) -> None:
    with open(log_dir / f"events_{os.getpid()}.jsonl", "a") as f:
        f.write(json.dumps(event) + "\n")


def _instrument(rec, log_dir: Path) -> None:
    """Log every episode and merge, in whichever process it runs (workers and the merger are forked
    from this one and inherit the wrappers)."""
    record_episode = rec.EpisodeRecorder.record

    def timed_record(self, index, part_dir):
        t, cpu = time.time(), time.process_time()
        meta = record_episode(self, index, part_dir)
        writer = psutil.Process(self.writer._process.pid).cpu_times()
        _log(log_dir, {"kind": "episode", "index": index, "pid": os.getpid(), "start": t, "end": time.time(),
                       "cpu": time.process_time() - cpu, "process_cpu": time.process_time(),
                       "writer_cpu": writer.user + writer.system, "frames": meta["num_frames"],
                       "failed": meta["failed_attempts"], "task": meta["task"]})
        return meta

    rec.EpisodeRecorder.record = timed_record
    for name in ("make_shard", "merge_parts"):
        original = getattr(rec, name)

        def timed(*args, _original=original, _name=name, **kwargs):
            t, cpu = time.time(), time.thread_time()
            try:
                return _original(*args, **kwargs)
            finally:
                _log(log_dir, {"kind": _name, "pid": os.getpid(), "start": t, "end": time.time(),
                               "cpu": time.thread_time() - cpu, "sources": len(args[-1])})

        # the one-worker recorder sends make_shard to its merger process by reference
        timed.__module__, timed.__qualname__ = rec.__name__, name
        setattr(rec, name, timed)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="panda")
    p.add_argument("--task", default="all")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--camera-size", type=int, default=224)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    import lerobot.datasets.aggregate  # noqa: F401  (imports outside the timings)
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    import modattn_data.record.recorder as rec

    work = Path(tempfile.mkdtemp(prefix="modattn_timeline_"))
    log_dir = work / "events"
    log_dir.mkdir()
    _instrument(rec, log_dir)
    cfg = rec.RecordConfig(robot=args.robot, task=args.task, episodes=args.episodes, workers=args.workers,
                           camera_size=args.camera_size, root=str(work / "ds"), quiet=True)
    t0, cpu0 = time.time(), time.process_time()
    rec.record(cfg)
    t_end, main_cpu = time.time() - t0, time.process_time() - cpu0
    events = [json.loads(line) for f in sorted(log_dir.iterdir()) for line in f.read_text().splitlines()]
    shutil.rmtree(work, ignore_errors=True)

    episodes = sorted((e for e in events if e["kind"] == "episode"), key=lambda e: e["start"])
    for e in events:
        e["start"] -= t0
        e["end"] -= t0
    frames = sum(e["frames"] for e in episodes)
    print(f"{args.robot}, {args.episodes} episodes ({frames} frames), {args.workers} worker(s), "
          f"{args.camera_size}x{args.camera_size} camera: {t_end:.2f} s, {frames / t_end:.1f} frames/s")
    for e in episodes:
        print(f"  episode {e['index']:4d} ({e['task']:7s}) process {e['pid']}: {e['start']:7.2f} -> {e['end']:7.2f} s, "
              f"{e['frames']:4d} frames, {e['failed']} failed attempts, {1000 * e['cpu'] / e['frames']:5.1f} CPU-ms/frame")
    by_process = defaultdict(list)
    for e in episodes:
        by_process[e["pid"]].append(e)
    last_ends = []
    for pid, eps in by_process.items():
        n = sum(e["frames"] for e in eps)
        busy = sum(e["end"] - e["start"] for e in eps)
        sim_cpu = sum(e["cpu"] for e in eps)
        writer_cpu = max(e["writer_cpu"] for e in eps)  # since the writer started (it writes as episodes end)
        last_ends.append(max(e["end"] for e in eps))
        print(f"  process {pid}: {len(eps)} episodes, {n} frames, busy {busy:.2f} s; CPU per frame: simulation "
              f"{1000 * sim_cpu / n:.1f} ms, part writer {1000 * writer_cpu / n:.1f} ms (until its last episode)")
    print(f"  start-up (until the first episode starts): {episodes[0]['start']:.2f} s")
    print(f"  tail (first recording process out of episodes -> last episode's end): "
          f"{max(last_ends) - min(last_ends):.2f} s")
    print(f"  end (last episode's end -> dataset complete): {t_end - max(last_ends):.2f} s")
    for kind, label in (("make_shard", "background merges (shards)"), ("merge_parts", "final merge")):
        merges = [e for e in events if e["kind"] == kind]
        if merges:
            spans = ", ".join(f"{e['start']:.2f}-{e['end']:.2f} s ({e['sources']} sources, {e['cpu']:.2f} s CPU)"
                              for e in merges)
            print(f"  {label}: {spans}")
    print(f"  this process's CPU: {main_cpu:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
