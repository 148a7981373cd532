"""The video codecs `modattn-data record` writes camera streams with, as LeRobot encoder settings.

* `h264` (the default): libx264 at its `ultrafast` preset, constant quality 20, a keyframe every 2
  frames. On this scene's 224 px frames (measured with `benchmarks/video_codecs.py`)
  its quality is at least that of LeRobot's default (PSNR against the rendered frames); it encodes
  about 10 times faster, LeRobot's decoder reads one random frame in about half the time (a
  training sample's video decoding, `benchmarks/data_breakdown.py`: 10-25% less), and the files
  are about 1.4 times larger.
* `libsvtav1`: LeRobot's own default (SVT-AV1, preset 12, quality 30, a keyframe every 2 frames),
  for the smaller files.

Both keep LeRobot's keyframe interval of 2, so that a training sample decodes at most two frames.
"""

from __future__ import annotations

import ctypes
import logging
from pathlib import Path

logger = logging.getLogger(__name__)

AV_LOG_ERROR = 16  # libavutil/log.h

VIDEO_CODECS: dict[str, dict] = {
    "h264": {"vcodec": "h264", "preset": "ultrafast", "crf": 20, "g": 2},
    "libsvtav1": {"vcodec": "libsvtav1"},  # LeRobot's defaults for the rest
}
DEFAULT_VIDEO_CODEC = "h264"


def rgb_encoder(name: str):
    """LeRobot's `RGBEncoderConfig` for codec `name` (a key of VIDEO_CODECS)."""
    from lerobot.configs.video import RGBEncoderConfig

    if name not in VIDEO_CODECS:
        raise ValueError(f"unknown video codec {name!r}; valid codecs: {', '.join(VIDEO_CODECS)}")
    return RGBEncoderConfig(**VIDEO_CODECS[name])


def quiet_ffmpeg_log() -> None:
    """Keep FFmpeg's own messages below errors off stderr in this process.

    LeRobot's streaming encoder hands FFmpeg's log back to FFmpeg's default printer after each
    episode (`av.logging.restore_default_callback`), which prints at FFmpeg's default level: x264's
    per-episode summary and the MP4 muxer's notes, a dozen lines per episode. PyAV's `set_level`
    only filters what PyAV itself forwards, so this sets the level in the libavutil that PyAV
    loaded (`av_log_set_level`). Without it (no such library mapped) nothing changes.
    """
    import av  # noqa: F401  (maps PyAV's libavutil)

    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return
    paths = {line.split()[-1] for line in maps.splitlines() if "/libavutil" in line}
    for path in paths:
        try:
            ctypes.CDLL(path).av_log_set_level(AV_LOG_ERROR)
        except (OSError, AttributeError) as e:
            logger.debug("could not set FFmpeg's log level in %s (%s)", path, e)
