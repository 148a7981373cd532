"""One recorder setting on and off, in alternating runs of `record()` (one worker unless `--workers`).

    python benchmarks/record_ab.py --change helper-core --episodes 6 --pairs 4
    python benchmarks/record_ab.py --change frame-batches --workers 2 --episodes 12 --pairs 4

`--change` names what the "off" runs undo:

* helper-core:  the part writer and the shard merger keep to one core (processes.helper_core); off,
                they run at low priority on any core.
* image-stats:  the streaming encoder's image statistics from level counts
                (lerobot_speedups.count_image_statistics); off, LeRobot's own per-pixel code.
* video-codec:  the default codec (video_codecs.DEFAULT_VIDEO_CODEC, h264); off, LeRobot's default
                (libsvtav1).
* merge-metadata: the merges load the parts' episode metadata with pyarrow
                (lerobot_speedups.episode_metadata_from_arrow); off, with LeRobot's loader.
* merge-appends: the merges write each file once (lerobot_speedups.appends_written_once); off,
                LeRobot rewrites a destination file for every source appended to it.
* frame-batches: frames go to the part writer part_writer.FRAMES_PER_REQUEST at a time; off, one
                request per frame.
* helper-priority: with `--workers 2` or more, the part writers and the shard-merging thread run at
                normal priority (the simulations keep every core busy); off, at niceness 19
                (processes.BACKGROUND_NICENESS), as beside a one-worker recording.

Each run is a fresh process, like a row of record_throughput.py (imports before the timing, the
same episodes in every run). The runs alternate on, off, on, off, ..., so that the machine's drift
(large here: see docs/record.md) reaches both alike; the pairs are reported one by one, then how
many the "on" runs won and the median ratio of their frames/s.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHANGES = ("helper-core", "image-stats", "video-codec", "merge-metadata", "merge-appends", "frame-batches",
           "helper-priority")


def _undo(change: str) -> None:
    """Patch this (child) process so that its recording runs without `change`."""
    if change == "helper-core":
        import modattn_data.record.recorder as record

        record.helper_core = lambda: None
    elif change == "image-stats":
        import modattn_data.record.lerobot_speedups as speedups

        speedups.count_image_statistics = lambda: None  # the forked writer looks this up
    elif change == "merge-metadata":
        import contextlib

        import modattn_data.record.lerobot_speedups as speedups

        speedups.episode_metadata_from_arrow = contextlib.nullcontext
    elif change == "merge-appends":
        import contextlib

        import modattn_data.record.lerobot_speedups as speedups

        speedups.appends_written_once = contextlib.nullcontext
    elif change == "frame-batches":
        import modattn_data.record.part_writer as part_writer

        part_writer.FRAMES_PER_REQUEST = 1  # read by each PartWriter when it is made (in forked workers too)
    elif change == "helper-priority":
        from concurrent.futures import ThreadPoolExecutor

        import modattn_data.record.recorder as record
        from modattn_data.record.processes import lower_priority

        class LowPriorityPartWriter(record.PartWriter):  # made in the forked workers
            def __init__(self, background: bool = False, **kwargs):
                super().__init__(background=True, **kwargs)

        record.PartWriter = LowPriorityPartWriter
        start = record.ShardMaker.start

        def start_low_priority(self, kind: str):
            if kind != "thread":
                return start(self, kind)
            # niceness belongs to a thread on Linux: the merging thread lowers its own
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="modattn-shards", initializer=lower_priority)
            return self

        record.ShardMaker.start = start_low_priority


def _child(args) -> None:
    import lerobot.datasets.aggregate  # noqa: F401  (imports outside the timing)
    import lerobot.datasets.lerobot_dataset  # noqa: F401
    from record_throughput import cpu_seconds, timed_record

    from modattn_data.record.recorder import RecordConfig

    if args.child == "off":
        _undo(args.change)
    codec = {"video_codec": "libsvtav1"} if args.child == "off" and args.change == "video-codec" else {}
    cfg = RecordConfig(robot=args.robot, task="all", episodes=args.episodes, camera_size=args.camera_size,
                       root=str(Path(args.workdir) / "ds"), workers=args.workers, quiet=True, **codec)
    cpu0 = cpu_seconds()
    frames, seconds = timed_record(cfg)
    print(json.dumps({"frames": frames, "seconds": seconds, "cpu_seconds": cpu_seconds() - cpu0}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--change", choices=CHANGES, required=True)
    p.add_argument("--robot", default="panda")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--pairs", type=int, default=4)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--child", choices=("on", "off"), default=None, help=argparse.SUPPRESS)
    p.add_argument("--workdir", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.child:
        _child(args)
        return 0

    print(f"{args.robot}, {args.episodes} episodes, {args.camera_size}x{args.camera_size} camera, "
          f"{args.workers} worker(s); on/off: {args.change}", flush=True)
    ratios = []
    for pair in range(args.pairs):
        fps = {}
        for side in ("on", "off"):
            work = Path(tempfile.mkdtemp(prefix="modattn_ab_"))
            cmd = [sys.executable, __file__, "--child", side, "--change", args.change, "--workdir", str(work),
                   "--robot", args.robot, "--episodes", str(args.episodes),
                   "--camera-size", str(args.camera_size), "--workers", str(args.workers)]
            try:
                out = subprocess.run(cmd, capture_output=True, text=True)
            finally:
                shutil.rmtree(work, ignore_errors=True)
            if out.returncode:
                sys.stderr.write(out.stderr[-3000:])
                raise SystemExit(f"the {side!r} run failed (exit {out.returncode})")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            fps[side] = r["frames"] / r["seconds"]
            print(f"  pair {pair + 1}: {side:3s} {r['frames']:5d} frames {r['seconds']:6.1f} s {fps[side]:6.1f} frames/s "
                  f"{1000 * r['cpu_seconds'] / r['frames']:5.1f} CPU-ms/frame", flush=True)
        ratios.append(fps["on"] / fps["off"])
    won = sum(r > 1 for r in ratios)
    print(f"{args.change} on: faster in {won} of {len(ratios)} pairs; frames/s on / off: median "
          f"{statistics.median(ratios):.3f} (pairs: {', '.join(f'{r:.3f}' for r in ratios)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
