"""Where one training sample's time goes in LeRobot's data pipeline: video decode or the rest.

    python benchmarks/data_breakdown.py --root DATASET --repo-id ID --samples 300

Times `--samples` random `LeRobotDataset.__getitem__` calls (with the action chunk ModAttn trains on,
`--chunk` frames) under cProfile and reports, per sample, the total and the cumulative time of
LeRobot's video decoding (`decode_video_frames`) and of its parquet-row queries
(`_query_hf_dataset`, HF `datasets`). One process, no workers: the cost a data worker pays.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import random
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--repo-id", required=True)
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--chunk", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    fps = LeRobotDatasetMetadata(args.repo_id, root=args.root).fps
    ds = LeRobotDataset(args.repo_id, root=args.root, video_backend="pyav",
                        delta_timestamps={"action": [i / fps for i in range(args.chunk)]})
    rng = random.Random(args.seed)
    idx = [rng.randrange(len(ds)) for _ in range(args.samples)]
    ds[idx[0]]  # warm-up (opens files, caches)
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    for i in idx:
        ds[i]
    prof.disable()
    total = time.perf_counter() - t
    stats = pstats.Stats(prof).stats

    def cumulative(func_name: str) -> float:
        return sum(v[3] for (_, _, name), v in stats.items() if name == func_name)

    n = len(idx)
    decode, rows = cumulative("decode_video_frames"), cumulative("_query_hf_dataset")
    print(f"{args.root} ({len(ds)} frames), {n} random samples, action chunk {args.chunk}")
    print(f"  per sample: {1000 * total / n:.2f} ms in all (under cProfile)")
    print(f"  video decode (decode_video_frames):   {1000 * decode / n:.2f} ms")
    print(f"  parquet rows (_query_hf_dataset):     {1000 * rows / n:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
