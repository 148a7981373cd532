"""CPU time of the part writer per frame, by how many frames it gets per request and how fast.

    python benchmarks/part_writer_batching.py --camera-size 224 --pace-ms 0 16 --frames-per-request 1 32

Records one expert episode of the scene (the recorder's frames: camera image, state, action,
simulator fields), then, for each (pace, frames per request) pair and `--rounds` times, feeds it
`--episodes` times to a fresh `PartWriter` with the recorder's dataset settings, the sender waiting
`--pace-ms` (busy, like a simulation) after each frame. Reports the writer process's CPU time per
frame (all its threads, the first episode left out) and the sender's own CPU per frame beyond its
waiting. A recording worker with two on two cores sends a frame about every 16 ms; one frame per
request is how the part writer got its frames before FRAMES_PER_REQUEST.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil


def record_frames(camera_size: int) -> list[dict]:
    """One pick episode's frames, as EpisodeRecorder queues them (`record.step_frame`)."""
    from modattn_data.record.recorder import EpisodeSpec, RecordConfig, step_frame
    from modattn_data.sim.episode import run_expert_episode
    from modattn_data.sim.objects import OBJECT_NAMES
    from modattn_data.sim.scene import make_env
    from modattn_data.sim.tasks import TASK_NAMES

    cfg = RecordConfig(root="unused", robot="panda", task="pick", episodes=1, camera_size=camera_size)
    spec = EpisodeSpec.make(cfg, 0)
    env = make_env("panda", camera_size=camera_size)
    env.reset()
    target, task = OBJECT_NAMES.index(spec.target), TASK_NAMES.index(spec.task)
    frames: list[dict] = []

    def on_step(obs: dict, goal: np.ndarray) -> None:
        frame = step_frame(env, cfg.cameras, obs, goal, target, task, spec.instruction)
        frames.append({key: value.copy() if isinstance(value, np.ndarray) else value for key, value in frame.items()})

    for attempt in range(20):
        frames.clear()
        if run_expert_episode(env, spec.task, spec.target, spec.layout_seed(cfg, attempt), on_step=on_step).success:
            break
    env.close()
    return frames


def measure(frames: list[dict], camera_size: int, episodes: int, pace_s: float, per_request: int,
            work: Path) -> tuple[float, float]:
    import modattn_data.record.part_writer as part_writer
    from modattn_data.record.recorder import camera_features, dataset_features
    from modattn_data.record.video_codecs import DEFAULT_VIDEO_CODEC, rgb_encoder

    part_writer.FRAMES_PER_REQUEST = per_request  # read when the writer is made
    features = dataset_features(camera_size, ["workspace"], [f"joint{i}" for i in range(7)])
    shapes = {key: f["shape"] for key, f in camera_features(camera_size, ["workspace"]).items()}
    create = dict(repo_id="bench/part_writer", fps=20, features=features, robot_type="panda", use_videos=True,
                  video_backend="pyav", streaming_encoding=True, encoder_threads=1,
                  rgb_encoder=rgb_encoder(DEFAULT_VIDEO_CODEC))
    writer = part_writer.PartWriter(image_shapes=shapes)
    process = psutil.Process(writer._process.pid)
    try:
        for ep in range(episodes):
            if ep == 1:  # the first episode includes the writer's start: measured from its end
                writer.flush()
                w0, s0 = process.cpu_times(), time.process_time()
            part = work / f"episode_{ep:06d}"
            tmp = part.with_name(part.name + ".tmp")
            writer.begin(tmp, create)
            for frame in frames:
                writer.add_frame(frame)
                end = time.perf_counter() + pace_s
                while time.perf_counter() < end:
                    pass
            writer.save(tmp, part, {})
        writer.flush()
        w1, s1 = process.cpu_times(), time.process_time()
    finally:
        writer.close()
    shutil.rmtree(work, ignore_errors=True)
    n = (episodes - 1) * len(frames)
    writer_ms = 1000 * (w1.user + w1.system - w0.user - w0.system) / n
    sender_ms = 1000 * (s1 - s0) / n - 1000 * pace_s
    return writer_ms, sender_ms


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--pace-ms", type=float, nargs="+", default=[0.0, 16.0])
    p.add_argument("--frames-per-request", type=int, nargs="+", default=[1, 32])
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(argv)
    if args.episodes < 2:
        p.error("--episodes must be at least 2 (the first one is left out)")
    # rendered in a child process: a process that has rendered would spawn its part writers (without
    # shared-memory slots) instead of forking them as the recorder does (modattn_data/processes.py)
    from concurrent.futures import ProcessPoolExecutor

    import lerobot.datasets.lerobot_dataset  # noqa: F401  (before any helper process is forked)

    from modattn_data.record.processes import process_context

    with ProcessPoolExecutor(1, mp_context=process_context()) as pool:
        frames = pool.submit(record_frames, args.camera_size).result()
    print(f"one episode of {len(frames)} frames, {args.camera_size}x{args.camera_size} camera, "
          f"{args.episodes} episodes per measurement (the first left out)", flush=True)
    work = Path(tempfile.mkdtemp(prefix="modattn_part_writer_"))
    results: dict[tuple[float, int], list[tuple[float, float]]] = {}
    for round_ in range(args.rounds):  # rounds interleave the settings: the machine's drift hits all
        for pace in args.pace_ms:
            for k in args.frames_per_request:
                r = measure(frames, args.camera_size, args.episodes, pace / 1000, k, work / "parts")
                results.setdefault((pace, k), []).append(r)
                print(f"  round {round_ + 1}: pace {pace:4.0f} ms, {k:3d} frames per request: writer "
                      f"{r[0]:.2f} ms CPU/frame, sender {r[1]:.3f} ms CPU/frame", flush=True)
    shutil.rmtree(work, ignore_errors=True)
    for (pace, k), rs in results.items():
        print(f"pace {pace:4.0f} ms, {k:3d} frames per request: writer median "
              f"{statistics.median(r[0] for r in rs):.2f} ms CPU/frame (rounds: {', '.join(f'{r[0]:.2f}' for r in rs)}), "
              f"sender median {statistics.median(r[1] for r in rs):.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
