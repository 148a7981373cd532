"""The recorder's video codecs on the scene's own frames: encoding and decoding cost, size, quality.

    python benchmarks/video_codecs.py --episodes 3 --camera-size 224

Renders `--episodes` expert episodes (the recorder's episodes 0, 1, ...), keeps every frame, and for
each codec of `modattn-data record --video-codec` (modattn_data/video_codecs.py) encodes them with
the options LeRobot passes to PyAV for that `RGBEncoderConfig` and one encoder thread. Reported per frame:

* encode: CPU time of the encoding (colour conversion included);
* decode: CPU time to decode the whole video in order;
* random access: wall time of LeRobot's `decode_video_frames` (pyav) for one random timestamp,
  as a training sample asks for it (opening the file, seeking to the keyframe, decoding);
* size: bytes per frame of the MP4;
* PSNR: decoded against rendered frames, in dB over all pixels and channels.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def render_frames(robot: str, episodes: int, camera_size: int) -> tuple[list[np.ndarray], int]:
    from modattn_data.record.recorder import EpisodeSpec, RecordConfig
    from modattn_data.sim.episode import run_expert_episode
    from modattn_data.sim.scene import make_env

    cfg = RecordConfig(robot=robot, root="unused", camera_size=camera_size)
    env = make_env(robot, camera_size=camera_size, cameras=tuple(cfg.cameras), render_samples=cfg.render_samples)
    env.reset()
    key = f"{cfg.cameras[0]}_image"
    frames: list[np.ndarray] = []
    for i in range(episodes):
        spec = EpisodeSpec.make(cfg, i)
        episode: list[np.ndarray] = []
        result = run_expert_episode(env, spec.task, spec.target, spec.layout_seed(cfg, 0),
                                    on_step=lambda obs, goal: episode.append(obs[key].copy()))
        frames += episode if result.success else []
    fps = int(env.control_freq)
    env.close()
    return frames, fps


def encode(frames: list[np.ndarray], path: Path, fps: int, codec: str) -> float:
    """Encode with LeRobot's options for the codec; returns CPU seconds."""
    import av

    from modattn_data.record.video_codecs import rgb_encoder

    encoder = rgb_encoder(codec)
    options = encoder.get_codec_options(encoder_threads=1, as_strings=True)
    cpu = time.process_time()
    with av.open(str(path), "w") as container:
        stream = container.add_stream(encoder.vcodec, fps, options=options)
        stream.pix_fmt = encoder.pix_fmt
        stream.height, stream.width = frames[0].shape[:2]
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    return time.process_time() - cpu


def decode_all(path: Path) -> tuple[list[np.ndarray], float]:
    import av

    cpu = time.process_time()
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return frames, time.process_time() - cpu


def random_access(path: Path, num_frames: int, fps: int, samples: int, rng: np.random.Generator) -> float:
    """Mean wall seconds of LeRobot's pyav decoding of one random frame."""
    from lerobot.datasets.video_utils import decode_video_frames

    timestamps = rng.integers(num_frames, size=samples) / fps
    t = time.perf_counter()
    for ts in timestamps:
        decode_video_frames(path, [float(ts)], tolerance_s=1e-4, backend="pyav")
    return (time.perf_counter() - t) / samples


def psnr(reference: list[np.ndarray], decoded: list[np.ndarray]) -> float:
    err = np.mean([np.mean((a.astype(np.float64) - b) ** 2) for a, b in zip(reference, decoded, strict=True)])
    return float(10 * np.log10(255.0**2 / err))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="panda")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--random-samples", type=int, default=200, help="random-access decodes per codec")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from modattn_data.record.video_codecs import DEFAULT_VIDEO_CODEC, VIDEO_CODECS

    frames, fps = render_frames(args.robot, args.episodes, args.camera_size)
    n = len(frames)
    print(f"{args.robot}, {args.episodes} episodes, {n} frames of {args.camera_size}x{args.camera_size} at {fps} fps")
    print(f"  {'codec':10s} {'encode':>12s} {'decode':>12s} {'random access':>14s} {'size':>12s} {'PSNR':>8s}")
    with tempfile.TemporaryDirectory() as work:
        for codec in VIDEO_CODECS:
            path = Path(work) / f"{codec}.mp4"
            enc = encode(frames, path, fps, codec)
            decoded, dec = decode_all(path)
            if len(decoded) != n:
                raise SystemExit(f"{codec}: decoded {len(decoded)} frames of {n}")
            rnd = random_access(path, n, fps, args.random_samples, np.random.default_rng(0))
            name = codec + (" *" if codec == DEFAULT_VIDEO_CODEC else "")
            print(f"  {name:10s} {1000 * enc / n:9.2f} ms {1000 * dec / n:9.2f} ms {1000 * rnd:11.2f} ms "
                  f"{path.stat().st_size / n / 1024:7.2f} KiB {psnr(frames, decoded):6.1f} dB")
    print("  (* the default; per frame: encode and decode CPU time, random access wall time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
