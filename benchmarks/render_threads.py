"""How much of the machine one simulating process uses: rendering and bare expert episodes at
different llvmpipe thread counts (Mesa's software rasteriser, what EGL renders with without a GPU).

    python benchmarks/render_threads.py --camera-size 224 --threads 1 2

For each thread count a fresh process (the count must be set before the EGL context exists) times
`--frames` renders of the workspace camera and `--episodes` Panda pick episodes (`env.step` +
rendering, no recording). If one process is much faster with 2 threads than with 1, one recording
worker already uses both cores, which bounds the speed-up of `record --workers 2` (docs/record.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def measure(camera_size: int, frames: int, episodes: int) -> dict:
    from modattn_data.episode import run_expert_episode
    from modattn_data.scene import make_env

    env = make_env("panda", camera_size=camera_size)
    env.reset()
    t = time.perf_counter()
    for _ in range(frames):
        env.sim.render(camera_name="workspace", width=camera_size, height=camera_size)
    render_ms = 1000 * (time.perf_counter() - t) / frames
    t = time.perf_counter()
    n = 0
    for s in range(episodes):
        n += run_expert_episode(env, "pick", "cube", 100 + s).num_frames
    env.close()
    return {"render_ms": render_ms, "episode_fps": n / (time.perf_counter() - t), "frames": n}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.camera_size, args.frames, args.episodes)))
        return 0
    print(f"panda, {args.camera_size}x{args.camera_size} camera")
    for n in args.threads:
        env = dict(os.environ, LP_NUM_THREADS=str(n))
        out = subprocess.run(
            [sys.executable, __file__, "--child", "--camera-size", str(args.camera_size),
             "--frames", str(args.frames), "--episodes", str(args.episodes)],
            env=env, capture_output=True, text=True, check=True,
        ).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        print(f"  LP_NUM_THREADS={n}: render {r['render_ms']:.1f} ms/frame, "
              f"bare expert episodes {r['episode_fps']:.1f} frames/s ({r['frames']} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
