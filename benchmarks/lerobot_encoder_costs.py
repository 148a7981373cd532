"""CPU cost per frame of what LeRobot's streaming video encoder does for every camera frame.

    python benchmarks/lerobot_encoder_costs.py --camera-size 224 --frames 300

LeRobot's `_CameraEncoderThread` (lerobot/datasets/video_utils.py) runs in a thread of the recording
process and, per frame: converts the array to a PIL image and a `av.VideoFrame`, encodes it, and
updates `RunningQuantileStats` with a downsampled copy. This script times each of those steps on
frames rendered in the scene, with LeRobot's own functions, in the main thread, plus two
alternatives for the conversion and the statistics (what docs/upstream/streaming_encoder_stats.md
proposes). Results: benchmarks/results/lerobot_encoder_costs.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from lerobot.datasets.compute_stats import RunningQuantileStats, auto_downsample_height_width
from PIL import Image

from modattn_data.record.video_codecs import DEFAULT_VIDEO_CODEC, rgb_encoder
from modattn_data.sim.episode import run_expert_episode
from modattn_data.sim.scene import make_env


def scene_frames(n: int, size: int) -> list[np.ndarray]:
    """`n` workspace-camera frames of expert episodes (the recorder's images)."""
    env = make_env("panda", camera_size=size, cameras=("workspace",))
    frames: list[np.ndarray] = []
    seed = 0
    while len(frames) < n:
        run_expert_episode(env, "pick", "cube", seed, on_step=lambda obs, goal: frames.append(obs["workspace_image"].copy()))
        seed += 1
    env.close()
    return frames[:n]


def per_frame_ms(fn, frames: list[np.ndarray]) -> float:
    t0 = time.process_time()
    for f in frames:
        fn(f)
    return 1000 * (time.process_time() - t0) / len(frames)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--results", default=str(Path(__file__).parent / "results"))
    args = p.parse_args(argv)
    frames = scene_frames(args.frames, args.camera_size)

    enc = rgb_encoder(DEFAULT_VIDEO_CODEC)
    out = Path("/tmp/lerobot_encoder_costs.mp4")
    container = av.open(str(out), "w")
    stream = container.add_stream(enc.vcodec, 20, options=enc.get_codec_options(1, as_strings=True))
    stream.pix_fmt, stream.width, stream.height = enc.pix_fmt, args.camera_size, args.camera_size
    stream.time_base = Fraction(1, 20)
    pts = iter(range(10**9))

    def encode(f: np.ndarray) -> None:
        vf = av.VideoFrame.from_ndarray(f, format="rgb24")
        vf.pts = next(pts)
        for packet in stream.encode(vf):
            container.mux(packet)

    stats = RunningQuantileStats()

    def lerobot_stats(f: np.ndarray) -> None:
        small = auto_downsample_height_width(f.transpose(2, 0, 1))
        stats.update(small.transpose(1, 2, 0).reshape(-1, small.shape[0]))

    counts = np.zeros((3, 256), dtype=np.int64)

    def bincount_stats(f: np.ndarray) -> None:  # exact per-channel histograms of the full frame
        for c in range(3):
            counts[c] += np.bincount(f[..., c].ravel(), minlength=256)

    rows = {
        "PIL image + VideoFrame.from_image (LeRobot)": per_frame_ms(lambda f: av.VideoFrame.from_image(Image.fromarray(f)), frames),
        "VideoFrame.from_ndarray (alternative)": per_frame_ms(lambda f: av.VideoFrame.from_ndarray(f, format="rgb24"), frames),
        f"encode ({DEFAULT_VIDEO_CODEC}, 1 thread)": per_frame_ms(encode, frames),
        "RunningQuantileStats.update on the downsampled frame (LeRobot)": per_frame_ms(lerobot_stats, frames),
        "uint8 histogram per channel, np.bincount (alternative)": per_frame_ms(bincount_stats, frames),
    }
    for packet in stream.encode():
        container.mux(packet)
    container.close()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {
        "command": "python " + " ".join([Path(__file__).name, *(argv if argv is not None else sys.argv[1:])]),
        "commit": commit,
        "machine": f"{platform.node()} {platform.machine()}, {len(__import__('os').sched_getaffinity(0))} cores",
        "camera_size": args.camera_size,
        "frames": args.frames,
        "cpu_ms_per_frame": {k: round(v, 3) for k, v in rows.items()},
    }
    res = Path(args.results)
    res.mkdir(parents=True, exist_ok=True)
    (res / "lerobot_encoder_costs.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# LeRobot streaming encoder: CPU per frame ({args.camera_size} px)", "",
             f"`{result['command']}` at {commit} on {result['machine']}, {args.frames} scene frames.", "",
             "| step | CPU ms / frame |", "| --- | --- |"]
    lines += [f"| {k} | {v:.3f} |" for k, v in rows.items()]
    (res / "lerobot_encoder_costs.md").write_text("\n".join(lines) + "\n")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
