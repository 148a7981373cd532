"""`modattn-data calibrate`: write a `CameraCalibration` file (see `modattn_data.label.calibration`).

Two sources:

- ``--sim``: the exact calibration of a camera of the simulated scene (`modattn_data.sim.scene.make_env`),
  read from MuJoCo through robosuite's `camera_utils` and expressed in the robot base frame
  (the `robot0_base` body).
- ``--images DIR``: a real camera from checkerboard images (OpenCV: findChessboardCorners,
  cornerSubPix, calibrateCamera). The camera pose in the robot base frame comes either from one
  image of the board at a known pose in the base frame (``--board-pose FILE``, solvePnP) or from
  hand-eye calibration with the board rigidly held by the end effector and the camera static
  (``--robot-poses FILE``, cv2.calibrateHandEye, eye-to-hand).

The board frame (what ``--board-pose`` gives and ``--robot-poses`` implies): hold the board so its
COLS inner corners run across and the black *outer* corner square is at the top left (with COLS + ROWS
odd, exactly one such orientation exists). The origin is the top-left inner corner, x runs right along
the COLS corners, y down along the ROWS corners, z into the board (away from the printed face).
Detected corners are re-ordered into this frame in every image, whatever order OpenCV returned.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import DEFAULT_CAMERA_VIEW
from modattn_data.errors import ConfigError
from modattn_data.label.calibration import CalibrationError, CameraCalibration

logger = logging.getLogger(__name__)

MIN_IMAGES = 6
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DISTORTION_MODELS = ("opencv5", "radial2", "none")
BASE_BODY = "robot0_base"
INPUT_ROTATION_TOLERANCE = 1e-3  # |R^T R - I| allowed in --board-pose / --robot-poses (rounded numbers)
DETECT_MAX_SIDE = 1280  # the board search runs on images downscaled to this size
MIN_HAND_EYE_ROTATION_DEG = 3.0  # needed spread of the EE orientations about a second axis
HAND_EYE_WARN_MM = 2.0  # warn when the board's pose in the EE frame varies more than this


# ---------------------------------------------------------------------------------------------
# Simulated camera
# ---------------------------------------------------------------------------------------------
def pose_from_pos_mat(pos, mat) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(mat, dtype=float).reshape(3, 3)
    pose[:3, 3] = np.asarray(pos, dtype=float)
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3].T
    out[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return out


def calibration_from_sim(sim, camera: str, width: int, height: int, robot: str) -> CameraCalibration:
    """Exact calibration of the MuJoCo camera `camera` of a robosuite `sim` (after `sim.forward()`).

    Intrinsics from `camera_utils.get_camera_intrinsic_matrix` (fovy, square pixels), shifted by
    -0.5 px to OpenCV's pixel-centre convention (robosuite/OpenGL put the principal point at W/2
    measured from the image's left *edge*). Pose from `camera_utils.get_camera_extrinsic_matrix`
    (already rotated to OpenCV axes: x right, y down, z forward, which matches upright images, i.e.
    `robosuite.macros.IMAGE_CONVENTION = "opencv"`), composed with the inverse pose of `robot0_base`.
    """
    from robosuite.utils import camera_utils

    names = [sim.model.camera_id2name(i) for i in range(sim.model.ncam)]
    if camera not in names:
        raise ConfigError(f"the scene has no camera {camera!r}; its cameras: {', '.join(names)}")
    cam_id = sim.model.camera_name2id(camera)
    body = int(sim.model.cam_bodyid[cam_id])
    if int(sim.model.body_weldid[body]) != 0:  # not welded to the world: it moves with a joint
        raise ConfigError(
            f"camera {camera!r} is mounted on body {sim.model.body_id2name(body)!r}, which moves (e.g. with the arm); "
            "a calibration file holds one fixed camera pose in the base frame — choose a static camera "
            f"({', '.join(n for i, n in enumerate(names) if sim.model.body_weldid[sim.model.cam_bodyid[i]] == 0)})"
        )
    if hasattr(sim.model, "cam_sensorsize") and np.any(np.asarray(sim.model.cam_sensorsize[cam_id]) > 0):
        raise ConfigError(
            f"camera {camera!r} is defined by sensorsize/focal (not fovy); robosuite's intrinsic matrix "
            "ignores those, so this command cannot calibrate it — define the camera with fovy"
        )
    K = camera_utils.get_camera_intrinsic_matrix(sim, camera, height, width)
    T_world_cam = camera_utils.get_camera_extrinsic_matrix(sim, camera)
    base_id = sim.model.body_name2id(BASE_BODY)
    T_world_base = pose_from_pos_mat(sim.data.body_xpos[base_id], sim.data.body_xmat[base_id])
    T_base_cam = invert_pose(T_world_base) @ T_world_cam
    # Re-orthonormalise: the camera quaternion is stored with finite precision (off-diagonals ~1e-7).
    u, _, vt = np.linalg.svd(T_base_cam[:3, :3])
    T_base_cam[:3, :3] = u @ vt
    return CameraCalibration(
        width=width,
        height=height,
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]) - 0.5,
        cy=float(K[1, 2]) - 0.5,
        T_base_cam=T_base_cam,
        robot=robot,
        camera=camera,
        source="sim",
        distortion=[],
        reprojection_rms_px=None,
        notes=f"exact simulated camera (fovy {float(sim.model.cam_fovy[cam_id]):.4f} deg), modattn_data.sim.scene",
    )


def sim_calibration(robot: str, camera: str = "workspace", camera_size: int = 224,
                    camera_view: str = DEFAULT_CAMERA_VIEW) -> CameraCalibration:
    """Build the simulated scene for `robot` (workspace camera in the pose `camera_view`) and return
    the calibration of its camera `camera`."""
    from modattn_data.sim.robots import robot_info
    from modattn_data.sim.scene import make_env

    try:
        info = robot_info(robot)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    # No rendering needed: camera matrices come from the model.
    env = make_env(
        info.name, camera_size=camera_size, cameras=(), use_camera_obs=False, has_offscreen_renderer=False,
        camera_view=camera_view,
    )
    try:
        env.reset()
        env.sim.forward()
        return calibration_from_sim(env.sim, camera, camera_size, camera_size, info.name)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# Checkerboard images
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Board:
    cols: int  # inner corners across
    rows: int  # inner corners down
    square: float  # metres

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) corner positions in the board frame, row-major (OpenCV's order)."""
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = grid * self.square
        return pts


def parse_board(spec: str, square: float) -> Board:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", spec or "")
    if not m:
        raise ConfigError(
            f"cannot parse --board {spec!r}: give the number of INNER corners as COLSxROWS, e.g. --board 9x6"
        )
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 3 or rows < 2 or min(cols, rows) < 2:
        raise ConfigError(f"--board {spec}: need at least 3x2 inner corners")
    if (cols + rows) % 2 == 0:
        raise ConfigError(
            f"--board {spec}: COLS + ROWS must be odd (e.g. 9x6, 7x6) so the board's orientation is unambiguous; "
            "with both even or both odd a 180-degree turn of the board looks the same"
        )
    if not (square > 0 and np.isfinite(square)):
        raise ConfigError(f"--square must be the checker square size in metres (> 0), got {square}")
    if square > 1.0:
        raise ConfigError(f"--square {square}: the square size is in METRES (e.g. 0.025 for 25 mm)")
    return Board(cols, rows, float(square))


def _cell_centre(corners: np.ndarray, cols: int, a: int, b: int) -> np.ndarray:
    """Image position of the centre of the cell between inner corners (a, b) and (a+1, b+1)."""
    idx = [b * cols + a, b * cols + a + 1, (b + 1) * cols + a, (b + 1) * cols + a + 1]
    return corners[idx].mean(axis=0)


def _sample(gray: np.ndarray, xy: np.ndarray, r: int = 1) -> float:
    x, y = int(round(float(xy[0]))), int(round(float(xy[1])))
    h, w = gray.shape
    x0, x1, y0, y1 = max(0, x - r), min(w, x + r + 1), max(0, y - r), min(h, y + r + 1)
    return float(gray[y0:y1, x0:x1].mean())


def canonical_corner_order(corners: np.ndarray, gray: np.ndarray, board: Board) -> np.ndarray:
    """Re-order detected corners ((N, 2), row-major) into the board frame described in the module doc."""
    cols, rows = board.cols, board.rows
    grid = corners.reshape(rows, cols, 2)
    # 1) Handedness: seen from the printed face, (x right, y down) must turn clockwise in the image,
    #    i.e. the 2-D cross product of the x and y directions is positive (image y points down).
    dx = grid[0, -1] - grid[0, 0]
    dy = grid[-1, 0] - grid[0, 0]
    if dx[0] * dy[1] - dx[1] * dy[0] < 0:
        grid = grid[::-1]  # mirror rows
    # 2) Colour: the cell in the +x,+y quadrant of the origin is black. Otherwise the board is turned
    #    by 180 degrees (possible to tell apart because COLS + ROWS is odd).
    flat = grid.reshape(-1, 2)
    first = _sample(gray, _cell_centre(flat, cols, 0, 0))
    nxt = _sample(gray, _cell_centre(flat, cols, 1, 0))
    if first > nxt:
        grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid.reshape(-1, 1, 2), dtype=np.float32)


def detect_corners(gray: np.ndarray, board: Board) -> np.ndarray | None:
    """Sub-pixel inner corners ((N, 1, 2) float32, board-frame order) or None when the board is not found."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    # The detector is slow on large images without a board: search a downscaled copy, refine at full size.
    scale = min(1.0, DETECT_MAX_SIDE / max(gray.shape))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, corners = cv2.findChessboardCorners(small, (board.cols, board.rows), flags)
    if not ok or corners is None or len(corners) != board.cols * board.rows:
        return None
    if scale != 1.0:
        corners = ((corners + 0.5) / scale - 0.5).astype(np.float32)
    pts = corners.reshape(-1, 2)
    spacing = np.linalg.norm(np.diff(pts.reshape(board.rows, board.cols, 2), axis=1), axis=2).min()
    half = int(np.clip(round(0.35 * spacing), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return canonical_corner_order(corners.reshape(-1, 2), gray, board)


def list_images(directory: Path) -> list[Path]:
    if not directory.exists():
        raise ConfigError(f"--images {directory}: no such directory")
    if not directory.is_dir():
        raise ConfigError(f"--images {directory}: not a directory (give the folder holding the checkerboard images)")
    files = sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ConfigError(f"--images {directory}: no images ({', '.join(IMAGE_SUFFIXES)}) in the directory")
    return files


def load_gray_images(files: list[Path]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read images as grayscale; returns ({name: image}, {name: why it could not be read})."""
    import cv2

    images, failed = {}, {}
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            failed[p.name] = "unreadable image file"
        else:
            images[p.name] = img
    return images, failed


def _read_json(path: Path, flag: str):
    if not path.is_file():
        raise ConfigError(f"{flag} {path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{flag} {path}: not valid JSON ({e})") from None


def _pose(value, what: str) -> np.ndarray:
    from modattn_data.label.calibration import _as_pose

    try:
        pose = _as_pose(value, what, tolerance=INPUT_ROTATION_TOLERANCE)
    except CalibrationError as e:
        raise ConfigError(str(e)) from None
    u, _, vt = np.linalg.svd(pose[:3, :3])  # poses typed with few decimals: nearest rotation
    pose[:3, :3] = u @ vt
    return pose


def read_board_pose(path: Path) -> tuple[str, np.ndarray]:
    """`{"image": "<file name in --images>", "T_base_board": 4x4}` (board frame: see module doc)."""
    data = _read_json(path, "--board-pose")
    if not isinstance(data, dict) or "image" not in data or "T_base_board" not in data:
        raise ConfigError(
            f"--board-pose {path}: expected a JSON object with keys \"image\" (an image file name) and "
            "\"T_base_board\" (4x4 pose of the board in the robot base frame, metres)"
        )
    if not isinstance(data["image"], str):
        raise ConfigError(f"--board-pose {path}: \"image\" must be an image file name, got {data['image']!r}")
    return data["image"], _pose(data["T_base_board"], f"--board-pose {path}: T_base_board")


def read_robot_poses(path: Path) -> dict[str, np.ndarray]:
    """`{"T_base_ee": {"<image file name>": 4x4, ...}}`: end-effector pose in the base frame per image."""
    data = _read_json(path, "--robot-poses")
    if not isinstance(data, dict) or not isinstance(data.get("T_base_ee"), dict) or not data["T_base_ee"]:
        raise ConfigError(
            f"--robot-poses {path}: expected a JSON object {{\"T_base_ee\": {{\"<image file name>\": 4x4 pose, ...}}}} "
            "with the end-effector pose in the robot base frame (metres) for each image"
        )
    return {name: _pose(v, f"--robot-poses {path}: T_base_ee[{name!r}]") for name, v in data["T_base_ee"].items()}


@dataclass
class ImageCalibrationResult:
    calibration: CameraCalibration
    used: list[str]
    failed: dict[str, str]
    per_image_rms: dict[str, float]
    T_cam_board: dict[str, np.ndarray] = field(default_factory=dict)
    hand_eye_residual_mm: float | None = None  # spread of the board pose in the EE frame over images


def _rvec_tvec_to_pose(rvec, tvec) -> np.ndarray:
    import cv2

    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    pose[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return pose


def _check_rotation_diversity(poses: list[np.ndarray]) -> None:
    """Hand-eye calibration needs end-effector rotations about at least two different axes."""
    import cv2

    R0 = poses[0][:3, :3]
    rotvecs = np.array([cv2.Rodrigues(R0.T @ T[:3, :3])[0].reshape(3) for T in poses[1:]])
    s = np.linalg.svd(rotvecs, compute_uv=False) if len(rotvecs) >= 2 else np.zeros(2)
    if s[1] / np.sqrt(len(rotvecs)) < np.deg2rad(MIN_HAND_EYE_ROTATION_DEG):
        raise ConfigError(
            "the end-effector orientations in --robot-poses hardly differ or all turn about one axis "
            f"(second spread {np.degrees(s[1] / np.sqrt(len(rotvecs))):.1f} deg < {MIN_HAND_EYE_ROTATION_DEG} deg): "
            "hand-eye calibration cannot find the camera from them; take shots with the gripper turned "
            "about different axes (e.g. +-20 deg of roll, pitch and yaw)"
        )


def calibrate_from_images(
    images: dict[str, np.ndarray],
    board: Board,
    robot: str,
    camera: str,
    board_pose: tuple[str, np.ndarray] | None = None,
    robot_poses: dict[str, np.ndarray] | None = None,
    distortion_model: str = "opencv5",
    unreadable: dict[str, str] | None = None,
) -> ImageCalibrationResult:
    """Calibrate intrinsics, distortion and the pose in the robot base frame from grayscale images."""
    import cv2
    from tqdm import tqdm

    if (board_pose is None) == (robot_poses is None):
        raise ConfigError("give exactly one of --board-pose FILE (board at a known pose) or --robot-poses FILE (hand-eye)")
    if distortion_model not in DISTORTION_MODELS:
        raise ConfigError(f"--distortion {distortion_model!r}: choose one of {', '.join(DISTORTION_MODELS)}")
    failed = dict(unreadable or {})
    if not images:
        raise ConfigError("no readable images: " + "; ".join(f"{k}: {v}" for k, v in failed.items()))
    sizes = {(img.shape[1], img.shape[0]) for img in images.values()}
    if len(sizes) > 1:
        listing = ", ".join(f"{n}: {img.shape[1]}x{img.shape[0]}" for n, img in images.items())
        raise ConfigError(f"the images have different sizes ({listing}); calibrate one camera resolution at a time")
    width, height = sizes.pop()

    corners: dict[str, np.ndarray] = {}
    for name, gray in tqdm(images.items(), desc="detecting board", disable=len(images) < 20):
        c = detect_corners(gray, board)
        if c is None:
            failed[name] = f"no {board.cols}x{board.rows} checkerboard found"
        else:
            corners[name] = c
    if len(corners) < MIN_IMAGES:
        detail = "; ".join(f"{k}: {v}" for k, v in sorted(failed.items()))
        raise ConfigError(
            f"only {len(corners)} of {len(images) + len(unreadable or {})} images have a detected "
            f"{board.cols}x{board.rows} board (need at least {MIN_IMAGES}); failed: {detail}. "
            "Check --board (INNER corners, COLSxROWS) and take more images with the whole board visible"
        )

    names = sorted(corners)
    objp = board.object_points()
    flags = {
        "opencv5": 0,
        "radial2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
        "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    }[distortion_model]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [objp] * len(names), [corners[n] for n in names], (width, height), None, None, flags=flags, criteria=criteria
    )
    dist = np.asarray(dist, dtype=float).reshape(-1)
    per_image = {}
    T_cam_board = {}
    for n, rv, tv in zip(names, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(objp, rv, tv, K, dist)
        per_image[n] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners[n].reshape(-1, 2)) ** 2, axis=1))))
        T_cam_board[n] = _rvec_tvec_to_pose(rv, tv)
    logger.info("calibrated from %d images: RMS %.3f px, fx %.2f fy %.2f cx %.2f cy %.2f", len(names), rms,
                K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    hand_eye_residual = None
    if board_pose is not None:
        image, T_base_board = board_pose
        if image not in images and image not in failed:
            raise ConfigError(
                f"--board-pose: image {image!r} is not among the images in --images ({', '.join(sorted(images))})"
            )
        if image not in corners:
            raise ConfigError(
                f"--board-pose: the board was not detected in {image!r} ({failed.get(image)}); choose another image"
            )
        ok, rv, tv = cv2.solvePnP(objp, corners[image], K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise ConfigError(f"--board-pose: solvePnP failed on {image!r}")
        T_cb = _rvec_tvec_to_pose(rv, tv)
        T_base_cam = T_base_board @ invert_pose(T_cb)
        source = "checkerboard"
        notes = f"board {board.cols}x{board.rows} x {board.square} m; pose from board at known pose in {image}"
    else:
        with_pose = [n for n in names if n in robot_poses]
        missing = [n for n in names if n not in robot_poses]
        unknown = sorted(set(robot_poses) - set(images) - set(failed))
        if unknown:
            raise ConfigError(f"--robot-poses names images that are not in --images: {', '.join(unknown)}")
        if len(with_pose) < 3:
            raise ConfigError(
                f"hand-eye calibration needs at least 3 images with both a detected board and a robot pose, "
                f"got {len(with_pose)} (images without a pose: {', '.join(missing) or 'none'})"
            )
        if missing:
            logger.warning("no robot pose for %s: used for intrinsics only", ", ".join(missing))
        _check_rotation_diversity([robot_poses[n] for n in with_pose])
        # Eye-to-hand (static camera, board on the end effector): pass base->gripper transforms; OpenCV
        # then returns the camera pose in the base frame in place of "cam2gripper".
        T_ee_base = [invert_pose(robot_poses[n]) for n in with_pose]
        R_cam2base, t_cam2base = cv2.calibrateHandEye(
            [T[:3, :3] for T in T_ee_base],
            [T[:3, 3] for T in T_ee_base],
            [T_cam_board[n][:3, :3] for n in with_pose],
            [T_cam_board[n][:3, 3] for n in with_pose],
            method=cv2.CALIB_HAND_EYE_PARK,
        )
        T_base_cam = np.eye(4)
        T_base_cam[:3, :3] = R_cam2base
        T_base_cam[:3, 3] = np.asarray(t_cam2base).reshape(3)
        # Consistency: the board's pose in the EE frame must be the same in every image.
        T_ee_board = [invert_pose(robot_poses[n]) @ T_base_cam @ T_cam_board[n] for n in with_pose]
        origins = np.array([T[:3, 3] for T in T_ee_board])
        hand_eye_residual = float(np.sqrt(np.mean(np.sum((origins - origins.mean(0)) ** 2, axis=1))) * 1000)
        logger.info("hand-eye: board origin in the EE frame varies by %.2f mm RMS over %d images",
                    hand_eye_residual, len(with_pose))
        if hand_eye_residual > HAND_EYE_WARN_MM:
            logger.warning("the board's pose in the EE frame varies by %.1f mm RMS across images: check that the "
                           "robot poses belong to the right images and that the board was rigidly held",
                           hand_eye_residual)
        source = "hand-eye"
        notes = (f"board {board.cols}x{board.rows} x {board.square} m; eye-to-hand from {len(with_pose)} EE poses "
                 f"(board-in-EE spread {hand_eye_residual:.2f} mm RMS)")
    u, _, vt = np.linalg.svd(T_base_cam[:3, :3])
    T_base_cam[:3, :3] = u @ vt
    calib = CameraCalibration(
        width=width,
        height=height,
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        T_base_cam=T_base_cam,
        robot=robot,
        camera=camera,
        source=source,
        distortion=[] if distortion_model == "none" else [float(d) for d in dist[:5]],
        reprojection_rms_px=float(rms),
        notes=notes + f"; {len(names)} images used",
    )
    return ImageCalibrationResult(calib, names, failed, per_image, T_cam_board, hand_eye_residual)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
@dataclass
class CalibrateConfig:
    """Write a camera calibration JSON (intrinsics, distortion, camera pose in the robot base frame)."""

    # Robot short name (panda, ur5e, kinova3, ...); with --images any name (a robot labelled with --urdf).
    robot: str = ""
    # Output calibration JSON.
    out: Path | None = None
    # Camera name.
    camera: str = "workspace"
    # The exact calibration of the simulated scene's camera.
    sim: bool = False
    # --sim: square image size in pixels (default 224).
    camera_size: int | None = None
    # --sim: pose of the workspace camera, framed or wide (default framed).
    camera_view: str | None = None
    # Folder of checkerboard images of a real camera.
    images: Path | None = None
    # --images: INNER corners of the checkerboard, COLSxROWS (e.g. 9x6).
    board: str | None = None
    # --images: checker square size in metres.
    square: float | None = None
    # --images: JSON {"image": NAME, "T_base_board": 4x4} (the board at a known pose in the base frame).
    board_pose: Path | None = None
    # --images: JSON {"T_base_ee": {NAME: 4x4, ...}} (hand-eye, the board held by the end effector).
    robot_poses: Path | None = None
    # --images: distortion model to fit: opencv5 (k1 k2 p1 p2 k3), radial2 (k1 k2) or none.
    distortion: str = "opencv5"

    def validate(self) -> None:
        from modattn_data.sim.robots import ROBOTS, robot_info

        if self.sim == (self.images is not None):
            raise ConfigError(
                "give exactly one source: --sim (the simulated camera) or --images DIR (checkerboard images of a real camera)"
            )
        if not self.robot.strip():
            raise ConfigError(f"--robot is required: the robot whose base frame the pose is in ({', '.join(ROBOTS)}, ...)")
        try:
            self.robot = robot_info(self.robot).name
        except ValueError as e:
            if self.sim:
                raise ConfigError(str(e)) from None
            # A real set-up may use a robot this package has no simulated model of (labelled with --urdf).
            logger.warning("robot %r is not one of the built-in robots (%s); the calibration names it as given",
                           self.robot, ", ".join(ROBOTS))
            self.robot = self.robot.strip()
        if not self.camera.strip():
            raise ConfigError("--camera must not be empty (the simulated scene's camera is `workspace`)")
        if self.out is None:
            raise ConfigError("--out FILE is required: where to write the calibration JSON (e.g. calibration/my_camera.json)")
        self.out = Path(self.out)
        if self.out.is_dir():
            raise ConfigError(f"--out {self.out} is a directory; give a file name such as {self.out / 'calib.json'}")
        if self.out.suffix.lower() != ".json":
            raise ConfigError(f"--out {self.out}: the calibration is a JSON file; use a .json name")
        if self.sim:
            for flag in ("images", "board", "square", "board_pose", "robot_poses"):
                if getattr(self, flag) is not None:
                    raise ConfigError(f"--{flag.replace('_', '-')} is for --images; --sim reads the simulated camera")
            if self.camera_size is None:
                self.camera_size = 224
            if self.camera_view is None:
                self.camera_view = DEFAULT_CAMERA_VIEW
            from modattn_data.sim.options import check_camera_view

            check_camera_view(self.camera_view)
            if not 16 <= self.camera_size <= 2048:
                raise ConfigError(f"--camera-size must be between 16 and 2048 pixels, got {self.camera_size}")
            return
        if self.camera_size is not None:
            raise ConfigError("--camera-size is for --sim; with --images the image size is that of the images")
        if self.camera_view is not None:
            raise ConfigError("--camera-view is for --sim; with --images the pose is the real camera's")
        if self.board is None or self.square is None:
            raise ConfigError("--images needs --board COLSxROWS (inner corners, e.g. 9x6) and --square METERS (e.g. 0.025)")
        if self.board_pose is not None and self.robot_poses is not None:
            raise ConfigError("give one of --board-pose FILE or --robot-poses FILE, not both")
        if self.board_pose is None and self.robot_poses is None:
            raise ConfigError(
                "--images needs the camera's pose source: --board-pose FILE (one image of the board at a known pose "
                "in the robot base frame) or --robot-poses FILE (end-effector pose per image, board held by the gripper)"
            )
        if self.distortion not in DISTORTION_MODELS:
            raise ConfigError(f"--distortion {self.distortion!r}: choose one of {', '.join(DISTORTION_MODELS)}")
        parse_board(self.board, self.square)


def run_sim(cfg: CalibrateConfig) -> CameraCalibration:
    """Write the simulated camera's calibration to `cfg.out`."""
    cfg.validate()
    calib = sim_calibration(cfg.robot, cfg.camera, cfg.camera_size, cfg.camera_view)
    calib.save(cfg.out)
    return calib


def run_images(cfg: CalibrateConfig) -> ImageCalibrationResult:
    """Calibrate from checkerboard images and write the calibration to `cfg.out`."""
    cfg.validate()
    board = parse_board(cfg.board, cfg.square)
    files = list_images(Path(cfg.images))
    board_pose = read_board_pose(Path(cfg.board_pose)) if cfg.board_pose else None
    robot_poses = read_robot_poses(Path(cfg.robot_poses)) if cfg.robot_poses else None
    names = sorted(p.name for p in files)
    if board_pose is not None and board_pose[0] not in names:
        raise ConfigError(f"--board-pose: image {board_pose[0]!r} is not among the images in {cfg.images} "
                          f"({', '.join(names)})")
    if robot_poses is not None and not set(robot_poses) & set(names):
        raise ConfigError(f"--robot-poses: none of its image names ({', '.join(sorted(robot_poses))}) "
                          f"is an image in {cfg.images}")
    images, unreadable = load_gray_images(files)
    result = calibrate_from_images(
        images, board, cfg.robot, cfg.camera, board_pose=board_pose, robot_poses=robot_poses,
        distortion_model=cfg.distortion, unreadable=unreadable,
    )
    result.calibration.save(cfg.out)
    return result


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(CalibrateConfig, argv, prog="modattn-data calibrate")
    if cfg.sim:
        calib = run_sim(cfg)
        echo(f"wrote {cfg.out}: simulated camera {calib.camera!r} of {cfg.robot}, {calib.width}x{calib.height}, "
             f"f = {calib.fx:.3f} px, camera at {np.round(calib.camera_position, 4).tolist()} m in the base frame")
        return 0
    result = run_images(cfg)
    calib = result.calibration
    for name, why in sorted(result.failed.items()):
        echo(f"skipped {name}: {why}")
    worst = max(result.per_image_rms, key=result.per_image_rms.get)
    echo(f"calibrated {calib.width}x{calib.height} from {len(result.used)} images: reprojection RMS "
         f"{calib.reprojection_rms_px:.3f} px (worst image {worst}: {result.per_image_rms[worst]:.3f} px)")
    echo(f"fx {calib.fx:.2f}  fy {calib.fy:.2f}  cx {calib.cx:.2f}  cy {calib.cy:.2f}  distortion "
         f"{[round(d, 5) for d in calib.distortion]}")
    if result.hand_eye_residual_mm is not None:
        echo(f"hand-eye consistency: board origin in the EE frame spreads {result.hand_eye_residual_mm:.2f} mm RMS")
    echo(f"wrote {cfg.out} ({calib.source}): camera at {np.round(calib.camera_position, 4).tolist()} m "
         "in the base frame")
    return 0
