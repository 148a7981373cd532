"""modattn_data: simulated scene, scripted experts, recorder, calibration and labelling for ModAttn."""

import os as _os

# MuJoCo renders offscreen on the CPU through EGL when there is no display.
if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

# SVT-AV1 (LeRobot's default codec, `record --video-codec libsvtav1`) prints a page of "Svt[info]" per
# episode: errors only.
_os.environ.setdefault("SVT_LOG", "1")

__version__ = "0.1.0"
