"""How much of the machine one simulating process uses: rendering and bare expert episodes at
different llvmpipe thread counts (Mesa's software rasteriser, what EGL renders with without a GPU)
and anti-aliasing settings.

    python benchmarks/render_threads.py --camera-size 224 --threads 1 2 --samples 0 4

For each (samples, threads) pair a fresh process (the thread count must be set before the EGL
context exists) times `--frames` renders of the workspace camera and `--episodes` Panda pick
episodes (`env.step` + rendering, no recording). If one process is much faster with 2 threads than
with 1, one recording worker already uses both cores, which bounds the speed-up of
`record --workers 2`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def measure(camera_size: int, samples: int, frames: int, episodes: int) -> dict:
    import numpy as np

    from modattn_data.sim.episode import run_expert_episode
    from modattn_data.sim.scene import make_env

    env = make_env("panda", camera_size=camera_size, render_samples=samples)
    env.reset()
    env.sim.render(camera_name="workspace", width=camera_size, height=camera_size)
    t = time.perf_counter()
    for _ in range(frames):
        img = env.sim.render(camera_name="workspace", width=camera_size, height=camera_size)
    render_ms = 1000 * (time.perf_counter() - t) / frames
    t = time.perf_counter()
    n = 0
    for s in range(episodes):
        n += run_expert_episode(env, "pick", "cube", 100 + s).num_frames
    fps = n / (time.perf_counter() - t)
    env.close()
    return {"render_ms": render_ms, "episode_fps": fps, "frames": n, "image": img.astype(np.uint8).tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--samples", type=int, nargs="+", default=[0, 4], help="anti-aliasing samples per pixel")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.camera_size, args.child, args.frames, args.episodes)))
        return 0
    import numpy as np

    print(f"panda, {args.camera_size}x{args.camera_size} camera")
    images = {}
    for samples in args.samples:
        for n in args.threads:
            env = dict(os.environ, LP_NUM_THREADS=str(n))
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(samples), "--camera-size", str(args.camera_size),
                 "--frames", str(args.frames), "--episodes", str(args.episodes)],
                env=env, capture_output=True, text=True, check=True,
            ).stdout.strip().splitlines()[-1]
            r = json.loads(out)
            images[samples] = np.asarray(r["image"], dtype=np.int16)
            print(f"  samples={samples} LP_NUM_THREADS={n}: render {r['render_ms']:.1f} ms/frame, "
                  f"bare expert episodes {r['episode_fps']:.1f} frames/s ({r['frames']} frames)")
    ref = max(images)
    for samples, img in sorted(images.items()):
        if samples != ref:
            diff = np.abs(img - images[ref])
            print(f"  image, {samples} vs {ref} samples: mean |difference| {diff.mean():.2f}/255, "
                  f"{100 * (diff.max(-1) > 32).mean():.1f}% of pixels differ by more than 32")
    return 0


if __name__ == "__main__":
    sys.exit(main())
