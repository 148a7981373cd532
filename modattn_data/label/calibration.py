"""The camera calibration file: intrinsics, distortion and the camera pose in the robot base frame.

One JSON file describes one camera of one robot set-up. The labeler projects robot-base-frame
points (end effector, target object) into the image with it; `modattn-data calibrate` writes it
(from the simulated camera, or from checkerboard images of a real camera).

Stable API (used by `modattn-data label`)::

    from modattn_data.label.calibration import CameraCalibration
    calib = CameraCalibration.load("calibration/panda_workspace_224.json")
    calib.check_matches(image_size=(width, height), robot="panda")   # raises CalibrationMismatch
    uv_px, in_front = calib.project(points_base)   # (N, 3) metres -> (N, 2) pixels, (N,) bool
    uv01 = calib.normalize_uv(uv_px)               # -> (N, 2) in [0, 1] inside the image
    visible = calib.in_image(uv_px) & in_front

Conventions (the same as OpenCV's, so a checkerboard calibration drops in unchanged):

- Pixel coordinates: `u` to the right, `v` down, origin at the *centre* of the top-left pixel, so the
  pixel in column `i`, row `j` covers `[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)`. Its index is
  `round(u), round(v)`. The image spans `u` in `[-0.5, W - 0.5)`; `normalize_uv` maps that span to
  `[0, 1)`: `((u + 0.5) / W, (v + 0.5) / H)`, so a G_h x G_w patch is `(floor(v01 * G_h), floor(u01 * G_w))`.
- Camera axes: x right, y down, z forward (optical axis). `T_base_cam` is the 4x4 pose of that
  camera frame in the robot base frame (`p_base = T_base_cam @ p_cam`).
- Distortion coefficients in OpenCV order `(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])`;
  4, 5, 8, 12 or 14 of them, or none (an ideal pinhole camera).

Lengths are metres. `image_size` arguments are `(width, height)` throughout, as in OpenCV.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from modattn_data.errors import ModAttnError

FORMAT_VERSION = 1
SOURCES = ("sim", "checkerboard", "hand-eye")
VALID_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
_ROTATION_TOLERANCE = 1e-4  # |R^T R - I| allowed in a file (ours are exact to ~1e-15)


class CalibrationError(ModAttnError, ValueError):
    """A calibration file or value is malformed."""


class CalibrationMismatch(ModAttnError, ValueError):
    """A calibration is used with images or a robot it was not made for."""


def _robot_key(name: str) -> str:
    """Canonical robot name: the short name for built-in robots (robosuite names accepted), else lower-case."""
    from modattn_data.sim.robots import robot_info

    try:
        return robot_info(name).name
    except ValueError:
        return name.strip().lower()


def _utc_now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


def _as_pose(value, what: str, tolerance: float = _ROTATION_TOLERANCE) -> np.ndarray:
    """Validate a 4x4 rigid transform (orthonormal rotation within `tolerance`, det +1, last row 0 0 0 1)."""
    try:
        pose = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{what} must be a 4x4 matrix of numbers: {e}") from None
    if pose.shape != (4, 4):
        raise CalibrationError(f"{what} must be a 4x4 matrix (list of 4 rows of 4 numbers), got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise CalibrationError(f"{what} contains NaN or infinite values")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise CalibrationError(f"{what}: the last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rot = pose[:3, :3]
    err = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if err > tolerance or np.linalg.det(rot) < 0:
        raise CalibrationError(
            f"{what}: the upper-left 3x3 block is not a rotation (|R^T R - I|max = {err:.2e}, "
            f"det = {np.linalg.det(rot):.6f}); write the pose as a rigid transform with an orthonormal rotation"
        )
    return pose


def _dumps(data: dict) -> str:
    """JSON with one line per field and one line per matrix row (readable diffs)."""
    lines = []
    for key, value in data.items():
        if key == "T_base_cam":
            rows = ",\n".join("    " + json.dumps([float(x) for x in row]) for row in value)
            lines.append(f'  "{key}": [\n{rows}\n  ]')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}"


@dataclass
class CameraCalibration:
    """Calibration of one camera: pinhole intrinsics + distortion + pose in the robot base frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_base_cam: np.ndarray  # 4x4, OpenCV camera axes (x right, y down, z forward)
    robot: str
    camera: str
    source: str  # one of SOURCES
    distortion: list[float] = field(default_factory=list)  # OpenCV order; empty = none
    reprojection_rms_px: float | None = None
    created: str = field(default_factory=_utc_now)
    notes: str = ""

    def __post_init__(self) -> None:
        self.validate()

    # -- validation -------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise `CalibrationError` naming the first invalid field."""
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise CalibrationError(f"{name} must be a positive integer (pixels), got {v!r}")
            setattr(self, name, int(v))
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not math.isfinite(v):
                raise CalibrationError(f"{name} must be a finite number (pixels), got {v!r}")
            setattr(self, name, float(v))
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        try:
            dist = [float(d) for d in (self.distortion or [])]
        except (TypeError, ValueError):
            raise CalibrationError(f"distortion must be a list of numbers, got {self.distortion!r}") from None
        if len(dist) not in VALID_DISTORTION_LENGTHS:
            raise CalibrationError(
                f"distortion must have {', '.join(map(str, VALID_DISTORTION_LENGTHS))} coefficients "
                f"(OpenCV order k1, k2, p1, p2, k3, ...), got {len(dist)}"
            )
        if not all(math.isfinite(d) for d in dist):
            raise CalibrationError(f"distortion coefficients must be finite, got {dist}")
        self.distortion = dist
        self.T_base_cam = _as_pose(self.T_base_cam, "T_base_cam")
        for name in ("robot", "camera"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v.strip():
                raise CalibrationError(f"{name} must be a non-empty string, got {v!r}")
        if self.source not in SOURCES:
            raise CalibrationError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        rms = self.reprojection_rms_px
        if rms is not None:
            is_number = isinstance(rms, (int, float, np.number)) and not isinstance(rms, bool)
            if not is_number or not math.isfinite(rms) or rms < 0:
                raise CalibrationError(f"reprojection_rms_px must be a non-negative number or null, got {rms!r}")
            self.reprojection_rms_px = float(rms)
        if not isinstance(self.created, str) or not self.created:
            raise CalibrationError(f"created must be an ISO-8601 timestamp string, got {self.created!r}")
        if not isinstance(self.notes, str):
            raise CalibrationError(f"notes must be a string, got {self.notes!r}")

    # -- derived quantities -----------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    @property
    def T_cam_base(self) -> np.ndarray:
        """4x4 transform from the robot base frame to the camera frame (`p_cam = T_cam_base @ p_base`)."""
        rot, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ t
        return out

    @property
    def camera_position(self) -> np.ndarray:
        """Camera centre in the robot base frame (metres)."""
        return self.T_base_cam[:3, 3].copy()

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    # -- projection -------------------------------------------------------------------------------
    def to_camera(self, points_base) -> np.ndarray:
        """(N, 3) robot-base-frame points -> (N, 3) camera-frame points."""
        pts = np.asarray(points_base, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        T = self.T_cam_base
        return pts @ T[:3, :3].T + T[:3, 3]

    def project(self, points_base) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) robot-base-frame points into the image.

        Returns `uv_px` (N, 2) float pixel coordinates (OpenCV convention, see the module docstring;
        not clipped to the image) and `in_front` (N,) bool: the point is in front of the camera
        (z_cam > 0) and finite. Points with z_cam <= 0 get the pinhole formula's value, which is
        meaningless: mask them with `in_front`. Distortion is applied when any coefficient is non-zero.
        """
        pts_cam = self.to_camera(points_base)
        n = pts_cam.shape[0]
        finite = np.all(np.isfinite(pts_cam), axis=1)
        z = pts_cam[:, 2]
        in_front = finite & (z > 0)
        uv = np.full((n, 2), np.nan)
        if n == 0:
            return uv, in_front
        if not self.has_distortion:
            with np.errstate(divide="ignore", invalid="ignore"):
                x = pts_cam[:, 0] / z
                y = pts_cam[:, 1] / z
            uv[:, 0] = self.fx * x + self.cx
            uv[:, 1] = self.fy * y + self.cy
            uv[~finite] = np.nan
            return uv, in_front
        import cv2  # only needed for distorted cameras

        # The distortion polynomial is only meaningful in front of the camera; project those points
        # with OpenCV and the rest with the plain pinhole formula (they are flagged not in front).
        dist = np.asarray(self.distortion, dtype=np.float64)
        if in_front.any():
            proj, _ = cv2.projectPoints(
                pts_cam[in_front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, dist
            )
            uv[in_front] = proj.reshape(-1, 2)
        rest = finite & ~in_front
        if rest.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                uv[rest, 0] = self.fx * pts_cam[rest, 0] / z[rest] + self.cx
                uv[rest, 1] = self.fy * pts_cam[rest, 1] / z[rest] + self.cy
        return uv, in_front

    def in_image(self, uv_px) -> np.ndarray:
        """(N,) bool: the pixel coordinates fall inside the image ([-0.5, W - 0.5) x [-0.5, H - 0.5))."""
        uv = np.asarray(uv_px, dtype=float)
        with np.errstate(invalid="ignore"):
            return (
                (uv[:, 0] >= -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height - 0.5)
            )

    def normalize_uv(self, uv_px) -> np.ndarray:
        """Pixel coordinates -> resolution-independent [0, 1) coordinates: `((u + 0.5) / W, (v + 0.5) / H)`."""
        uv = np.asarray(uv_px, dtype=float)
        return (uv + 0.5) / np.array([self.width, self.height], dtype=float)

    # -- compatibility checks ---------------------------------------------------------------------
    def check_matches(self, image_size: tuple[int, int] | None = None, robot: str | None = None) -> None:
        """Raise `CalibrationMismatch` unless the calibration fits images of `image_size` = (width, height)
        and the robot `robot` (short or robosuite name, e.g. "ur5e" or "UR5e"). `None` skips a check."""
        if image_size is not None:
            try:
                w, h = (int(s) for s in image_size)
            except (TypeError, ValueError):
                raise CalibrationMismatch(f"image_size must be (width, height), got {image_size!r}") from None
            if (w, h) != (self.width, self.height):
                raise CalibrationMismatch(
                    f"the calibration is for {self.width}x{self.height} (WxH) images of camera {self.camera!r}, "
                    f"but the images are {w}x{h}; make a calibration at that size "
                    f"(e.g. `modattn-data calibrate --sim --robot {self.robot} --camera {self.camera} "
                    f"--camera-size {w} --out FILE` for the simulated camera)"
                )
        if robot is not None and _robot_key(robot) != _robot_key(self.robot):
            raise CalibrationMismatch(
                f"the calibration is for robot {self.robot!r} but the data is from robot {robot!r}; "
                f"use the calibration made for {robot!r}"
            )

    # -- (de)serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["T_base_cam"] = [[float(x) for x in row] for row in np.asarray(self.T_base_cam)]
        return {"format_version": FORMAT_VERSION, **d}

    @classmethod
    def from_dict(cls, data: dict, *, where: str = "calibration") -> CameraCalibration:
        if not isinstance(data, dict):
            raise CalibrationError(f"{where}: expected a JSON object, got {type(data).__name__}")
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise CalibrationError(
                f"{where}: unsupported format_version {version!r} (this modattn reads version {FORMAT_VERSION})"
            )
        required = ("width", "height", "fx", "fy", "cx", "cy", "T_base_cam", "robot", "camera", "source")
        missing = [k for k in required if k not in data]
        if missing:
            raise CalibrationError(f"{where}: missing field(s) {', '.join(missing)}")
        known = set(required) | {"distortion", "reprojection_rms_px", "created", "notes", "format_version"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CalibrationError(
                f"{where}: unknown field(s) {', '.join(unknown)}; valid fields: {', '.join(sorted(known))}"
            )
        kwargs = {k: v for k, v in data.items() if k != "format_version"}
        try:
            return cls(**kwargs)
        except CalibrationError as e:
            raise CalibrationError(f"{where}: {e}") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        self.validate()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(_dumps(self.to_dict()) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"calibration file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path} is not valid JSON: {e}") from None
        except UnicodeDecodeError:
            raise CalibrationError(f"{path} is not a text (JSON) file") from None
        return cls.from_dict(data, where=str(path))
