"""Labelling throughput: batched FK + projection frames/s, and a whole `label` run on a big dataset.

    .venv/bin/python benchmarks/label_throughput.py [--frames 100000] [--episodes 500] [--robot panda]
        [--work DIR] [--camera-size 32]

1. FK + projection: `ArmKinematics.fk` + `labeling.project_normalised` on random joint vectors,
   best of 3 runs, and pinocchio's per-frame `forwardKinematics` loop on 2,000 frames for reference.
2. Whole run: synthesises a LeRobot dataset of `--frames` frames (joint values from a random walk,
   `sim.target_pos`, a tiny black `--camera-size` video), then times `modattn-data label`
   (`label.label_dataset`) on it: wall clock, imports excluded, video copied as the command does.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_fk(robot: str, n: int) -> dict:
    from modattn_data.label.calibrate import sim_calibration
    from modattn_data.label.compute import project_normalised
    from modattn_data.label.kinematics import ArmKinematics
    from modattn_data.sim.robots import robot_info

    arm = ArmKinematics.for_robosuite(robot_info(robot).robosuite_name)
    calib = sim_calibration(robot, camera_size=224)
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (n, len(arm.joint_names)))
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        ee = arm.fk(q)
        project_normalised(calib, ee)
        best = min(best, time.perf_counter() - t)
    m = 2000
    t = time.perf_counter()
    arm.fk_pinocchio(q[:m])
    t_pin = time.perf_counter() - t
    return {"batched_frames_per_s": n / best, "pinocchio_loop_frames_per_s": m / t_pin}


def synthesise(root: Path, robot: str, frames: int, episodes: int, size: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from modattn_data.label.kinematics import ArmKinematics
    from modattn_data.sim.robots import robot_info

    arm = ArmKinematics.for_robosuite(robot_info(robot).robosuite_name)
    names = arm.joint_names + ["gripper"]
    feats = {
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
        "action": {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]},
        "sim.target_pos": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    }
    feats["observation.images.workspace"] = {
        "dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(f"local/{root.name}", fps=20, features=feats, root=root, robot_type=robot)
    rng = np.random.default_rng(0)
    per = frames // episodes
    home = {"panda": [0, 0.2, 0, -2.0, 0, 2.2, 0.78]}.get(robot, [0.0] * len(arm.joint_names))
    blank = np.zeros((size, size, 3), np.uint8)
    for e in range(episodes):
        n = per if e < episodes - 1 else frames - per * (episodes - 1)
        q = np.asarray(home) + np.cumsum(rng.normal(0, 0.01, (n, len(home))), axis=0)
        ep = {
            "observation.state": np.c_[q, np.ones(n)].astype(np.float32),
            "action": np.c_[np.zeros((n, 6)), np.where(np.arange(n) < n // 2, -1.0, 1.0)].astype(np.float32),
            "sim.target_pos": np.tile([0.5, 0.0, 0.02], (n, 1)).astype(np.float32),
        }
        for i in range(n):
            frame = {k: v[i] for k, v in ep.items()}
            frame["task"] = "pick up the red cube"
            frame["observation.images.workspace"] = blank
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--robot", default="panda")
    p.add_argument("--work", type=Path, default=None, help="scratch directory (default: a temp dir, removed)")
    p.add_argument("--camera-size", type=int, default=32, help="side of the synthetic (black) video, pixels")
    args = p.parse_args()
    if args.frames < args.episodes or args.episodes < 1:
        p.error("need --episodes >= 1 and --frames >= --episodes")
    logging.basicConfig(level=logging.WARNING)

    fk = bench_fk(args.robot, args.frames)
    print(f"FK+projection batched ({args.frames} frames, {args.robot}): {fk['batched_frames_per_s']:,.0f} frames/s")
    print(f"pinocchio forwardKinematics loop (2000 frames): {fk['pinocchio_loop_frames_per_s']:,.0f} frames/s")

    work = args.work or Path(tempfile.mkdtemp(prefix="label_bench_"))
    try:
        src = work / "bench_src"
        out = work / "bench_src_labeled"
        shutil.rmtree(src, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        synthesise(src, args.robot, args.frames, args.episodes, args.camera_size)
        print(f"synthesised {args.frames} frames / {args.episodes} episodes in {time.perf_counter() - t:.1f} s")
        from modattn_data.label.calibrate import sim_calibration
        from modattn_data.label.labeler import LabelConfig, label_dataset

        calib_path = work / "calib.json"
        sim_calibration(args.robot, camera_size=args.camera_size).save(calib_path)
        t = time.perf_counter()
        label_dataset(LabelConfig(root=src, calib=calib_path, out=out))
        dt = time.perf_counter() - t
        print(f"whole label run on {args.frames} frames: {dt:.1f} s ({args.frames / dt:,.0f} frames/s)")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
