"""Camera calibration: the file format, the simulated camera, and checkerboard calibration.

Ground truth comes from MuJoCo itself: the scene's segmentation mask (for `--sim`) and a rendered
checkerboard seen by a camera with a known fovy and pose (for `--images`).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

import modattn_data  # noqa: F401  (sets MUJOCO_GL=egl before MuJoCo picks a GL backend)
from modattn_data.errors import ConfigError
from modattn_data.label.calibrate import Board, calibrate_from_images, invert_pose, parse_board
from modattn_data.label.calibrate import main as calibrate_main
from modattn_data.label.calibration import CalibrationError, CalibrationMismatch, CameraCalibration

REPO = Path(__file__).resolve().parents[1]


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = np.zeros(9)
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, axis, angle)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _calib(**kw):
    base = dict(
        width=64, height=48, fx=50.0, fy=52.0, cx=31.5, cy=23.5,
        T_base_cam=_pose(_rot([0, 0, 1], 0.3), [0.5, 0.1, 0.9]), robot="panda", camera="workspace", source="sim",
    )
    base.update(kw)
    return CameraCalibration(**base)


# ---------------------------------------------------------------------------------------------
# The file format
# ---------------------------------------------------------------------------------------------
def test_save_load_roundtrip(tmp_path):
    c = _calib(distortion=[0.1, -0.05, 0.001, 0.002, 0.01], reprojection_rms_px=0.2, source="checkerboard")
    path = c.save(tmp_path / "sub" / "c.json")
    d = CameraCalibration.load(path)
    assert d.to_dict() == c.to_dict()
    np.testing.assert_array_equal(d.T_base_cam, c.T_base_cam)
    pts = np.array([[1.0, 0.2, 0.3], [0.4, -0.3, 0.1]])
    np.testing.assert_array_equal(d.project(pts)[0], c.project(pts)[0])


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("fx"), "missing field(s) fx"),
        (lambda d: d.update(format_version=7), "unsupported format_version 7"),
        (lambda d: d.update(width=0), "width must be a positive integer"),
        (lambda d: d.update(width=64.5), "width must be a positive integer"),
        (lambda d: d.update(fy=-3.0), "focal lengths must be positive"),
        (lambda d: d.update(cx="a"), "cx must be a finite number"),
        (lambda d: d.update(distortion=[0.1, 0.2, 0.3]), "distortion must have"),
        (lambda d: d.update(T_base_cam=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "4x4 matrix"),
        (lambda d: d["T_base_cam"][0].__setitem__(0, 2.0), "not a rotation"),
        (lambda d: d["T_base_cam"][3].__setitem__(0, 1.0), "last row must be [0, 0, 0, 1]"),
        (lambda d: d.update(source="guess"), "source must be one of sim, checkerboard, hand-eye"),
        (lambda d: d.update(robot=""), "robot must be a non-empty string"),
        (lambda d: d.update(reprojection_rms_px=-1), "reprojection_rms_px must be a non-negative"),
        (lambda d: d.update(colour="red"), "unknown field(s) colour"),
    ],
)
def test_load_rejects_malformed(tmp_path, mutate, message):
    data = _calib().to_dict()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError) as e:
        CameraCalibration.load(path)
    assert message in str(e.value) and str(path) in str(e.value)


def test_load_rejects_missing_and_non_json(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        CameraCalibration.load(tmp_path / "nope.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        CameraCalibration.load(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("[1, 2]")
    with pytest.raises(CalibrationError, match="expected a JSON object"):
        CameraCalibration.load(tmp_path / "y.json")


def test_project_pinhole_and_in_front():
    c = _calib()
    # Points given in the camera frame, mapped to the base frame with T_base_cam.
    pts_cam = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 2.0], [0.1, 0.1, -1.0], [np.nan, 0, 1], [0.0, 0.0, 0.0]])
    pts_base = pts_cam @ c.T_base_cam[:3, :3].T + c.T_base_cam[:3, 3]
    uv, front = c.project(pts_base)
    np.testing.assert_allclose(uv[0], [31.5, 23.5], atol=1e-9)
    np.testing.assert_allclose(uv[1], [31.5 + 50.0 * 0.05, 23.5 - 52.0 * 0.1], atol=1e-9)
    assert front.tolist() == [True, True, False, False, False]
    assert np.isnan(uv[3]).all()
    # normalised coordinates: the image's left/top edge is 0, right/bottom edge is 1
    np.testing.assert_allclose(c.normalize_uv(np.array([[-0.5, -0.5], [63.5, 47.5]])), [[0, 0], [1, 1]])
    assert c.in_image(np.array([[-0.5, 0], [63.49, 47.49], [63.5, 0], [0, -0.6]])).tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        c.project(np.zeros((3, 2)))
    assert c.project(np.zeros((0, 3)))[0].shape == (0, 2)


def test_project_with_distortion_matches_opencv():
    dist = [-0.21, 0.07, 0.001, -0.0015, -0.01]
    c = _calib(distortion=dist)
    rng = np.random.default_rng(0)
    pts_cam = np.c_[rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.5, 2.0, 50)]
    pts_base = pts_cam @ c.T_base_cam[:3, :3].T + c.T_base_cam[:3, 3]
    uv, front = c.project(pts_base)
    expected, _ = cv2.projectPoints(pts_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c.K, np.array(dist))
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), atol=1e-9)
    assert front.all()
    # ... and distortion actually moves off-centre points
    assert np.abs(uv - _calib().project(pts_base)[0]).max() > 0.5


def test_check_matches_names_both_sides():
    c = _calib()
    c.check_matches((64, 48), "panda")
    c.check_matches((64, 48), "Panda")
    _calib(robot="ur5e").check_matches(None, "UR5e")  # robosuite's name for the same robot
    with pytest.raises(CalibrationMismatch) as e:
        c.check_matches((224, 224), "panda")
    assert "64x48" in str(e.value) and "224x224" in str(e.value)
    with pytest.raises(CalibrationMismatch) as e:
        c.check_matches((48, 64), None)  # (height, width) by mistake is caught
    assert "48x64" in str(e.value)
    with pytest.raises(CalibrationMismatch) as e:
        c.check_matches(None, "ur5e")
    assert "'panda'" in str(e.value) and "'ur5e'" in str(e.value)


# ---------------------------------------------------------------------------------------------
# The simulated camera against the scene's segmentation mask
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def panda_scene():
    from modattn_data.sim.scene import make_env

    size = 128
    env = make_env("panda", camera_size=size, cameras=("workspace",), camera_segmentations="element")
    obs = env.reset()
    env.sim.forward()
    yield env, obs, size
    env.close()


def test_sim_calibration_lands_on_segmentation(panda_scene):
    from modattn_data.label.calibrate import calibration_from_sim
    from modattn_data.sim.objects import OBJECT_NAMES

    env, obs, size = panda_scene
    seg = obs["workspace_segmentation_element"][..., 0]  # geom id per pixel, upright image
    m = env.sim.model
    calib = calibration_from_sim(env.sim, "workspace", size, size, "panda")
    assert (calib.width, calib.height, calib.source) == (size, size, "sim")

    pts_base = env.world_to_base(env.object_pos_world())  # positions in the robot base frame
    uv, front = calib.project(pts_base)
    assert front.all() and calib.in_image(uv).all()
    hits = mirrored = checked_mirror = 0
    for name, (u, v) in zip(OBJECT_NAMES, uv, strict=True):
        body = m.body_name2id(env.objects[name].root_body)
        col, row = int(round(u)), int(round(v))
        hits += int(m.geom_bodyid[seg[row, col]] == body)
        if abs(row - (size - 1) / 2) > 8:  # far enough from the middle row for a flip to matter
            checked_mirror += 1
            mirrored += int(m.geom_bodyid[seg[size - 1 - row, col]] == body)
    assert hits == len(OBJECT_NAMES), f"only {hits} of {len(OBJECT_NAMES)} objects project onto their own pixels"
    assert checked_mirror >= 2 and mirrored == 0  # the test can tell an upside-down convention apart

    # Sub-pixel check: the cube's silhouette is the hull of its 8 projected corners. A pixel is drawn when
    # its centre is covered, so the mask's extreme columns/rows lie within 1 px inside the projected extent.
    cube_geom = m.geom_name2id("cube_g0_vis")
    half = m.geom_size[cube_geom]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners_w = env.sim.data.geom_xpos[cube_geom] + (signs * half) @ env.sim.data.geom_xmat[cube_geom].reshape(3, 3).T
    uv_c, _ = calib.project(env.world_to_base(corners_w))
    rows, cols = np.nonzero(seg == cube_geom)
    lo, hi = uv_c.min(0), uv_c.max(0)
    eps = 0.1  # px: where exactly the rasteriser puts a silhouette edge that passes near a pixel centre
    assert lo[0] - eps <= cols.min() <= lo[0] + 1 + eps and hi[0] - 1 - eps <= cols.max() <= hi[0] + eps, (lo, hi, cols.min(), cols.max())
    assert lo[1] - eps <= rows.min() <= lo[1] + 1 + eps and hi[1] - 1 - eps <= rows.max() <= hi[1] + eps, (lo, hi, rows.min(), rows.max())


def test_sim_cli_writes_file(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert calibrate_main(["--sim", "--robot", "panda", "--camera", "workspace", "--camera-size", "64", "--out", str(out)]) == 0
    c = CameraCalibration.load(out)
    assert (c.width, c.height, c.robot, c.camera, c.source) == (64, 64, "panda", "workspace", "sim")
    assert (c.cx, c.cy) == (31.5, 31.5) and c.fx == c.fy
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="no camera 'nope'; its cameras: .*workspace"):
        calibrate_main(["--sim", "--robot", "panda", "--camera", "nope", "--out", str(out)])
    with pytest.raises(ConfigError, match="mounted on body 'robot0_right_hand', which moves"):
        calibrate_main(["--sim", "--robot", "panda", "--camera", "robot0_eye_in_hand", "--out", str(out)])
    with pytest.raises(ConfigError, match="unknown robot 'r2d2'"):
        calibrate_main(["--sim", "--robot", "r2d2", "--out", str(out)])
    with pytest.raises(ConfigError, match="--board is for --images"):
        calibrate_main(["--sim", "--robot", "panda", "--board", "9x6", "--out", str(out)])


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["panda", "ur5e", "kinova3"])
def test_shipped_files_match_scene(robot):
    from modattn_data.label.calibrate import sim_calibration

    path = REPO / "calibration" / f"{robot}_workspace_224.json"
    shipped = CameraCalibration.load(path)
    now = sim_calibration(robot, "workspace", 224)
    assert (shipped.robot, shipped.camera, shipped.image_size, shipped.source) == (robot, "workspace", (224, 224), "sim")
    np.testing.assert_allclose(shipped.K, now.K, atol=1e-9)
    np.testing.assert_allclose(shipped.T_base_cam, now.T_base_cam, atol=1e-9,
                               err_msg=f"{path} is stale: regenerate it with `modattn-data calibrate --sim --robot {robot} --camera workspace --camera-size 224 --out {path}`")


# ---------------------------------------------------------------------------------------------
# Checkerboard calibration against a rendered MuJoCo camera
# ---------------------------------------------------------------------------------------------
BOARD = Board(cols=7, rows=6, square=0.03)
W, H, FOVY = 640, 480, 52.0
T_WORLD_BASE = _pose(_rot([0, 0, 1], np.deg2rad(25)), [-0.35, 0.12, 0.8])  # the "robot base" in the world
T_EE_BOARD = _pose(_rot([1, 0.3, 0], np.deg2rad(160)), [0.02, -0.015, 0.09])  # board held by the EE


def _board_xml(board: Board) -> str:
    """Board frame = the calibrate module's board frame: printed face at z = 0 facing -z, origin at the
    top-left inner corner, x along the COLS corners; black squares where (a + b) is even, so the outer
    corner square at the origin side is black."""
    s = board.square
    geoms = []
    for a in range(board.cols + 1):
        for b in range(board.rows + 1):
            if (a + b) % 2 == 0:
                geoms.append(
                    f'<geom type="box" size="{s / 2} {s / 2} 0.0001" pos="{(a - 0.5) * s} {(b - 0.5) * s} 0.0001" '
                    'rgba="0.02 0.02 0.02 1" contype="0" conaffinity="0"/>'
                )
    cx, cy = (board.cols - 1) * s / 2, (board.rows - 1) * s / 2
    hx, hy = (board.cols + 1) * s / 2 + 0.75 * s, (board.rows + 1) * s / 2 + 0.75 * s
    geoms.append(f'<geom type="box" size="{hx} {hy} 0.0002" pos="{cx} {cy} 0.0004" rgba="0.95 0.95 0.95 1" '
                 'contype="0" conaffinity="0"/>')
    return "\n".join(geoms)


CAM_POS = np.array([0.6, -0.5, 1.4])


def _scene_xml() -> str:
    return f"""
<mujoco>
  <visual>
    <headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/>
    <quality offsamples="8"/>
    <global offwidth="{W}" offheight="{H}"/>
  </visual>
  <worldbody>
    <geom type="plane" size="3 3 0.1" pos="0 0 -0.5" rgba="0.35 0.35 0.4 1"/>
    <camera name="cam" pos="{CAM_POS[0]} {CAM_POS[1]} {CAM_POS[2]}" xyaxes="0.8 0.6 0 -0.42 0.56 0.714" fovy="{FOVY}"/>
    <body name="board" mocap="true">{_board_xml(BOARD)}</body>
  </worldbody>
</mujoco>"""


def _true_camera(model, data):
    """(K, T_world_cam) of the MuJoCo camera in OpenCV conventions (pixel centres at integers, z forward)."""
    cam = model.camera("cam").id
    f = 0.5 * H / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    T = _pose(data.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]), data.cam_xpos[cam])
    return K, T


def render_board_views(folder: Path, n: int = 12, seed: int = 3):
    """Render `n` views of the board into `folder` (PNG); returns ({name: T_world_board}, K, T_base_cam)."""
    model = mujoco.MjModel.from_xml_string(_scene_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    K, T_world_cam = _true_camera(model, data)
    rng = np.random.default_rng(seed)
    poses = {}
    objp = BOARD.object_points().astype(float)
    centre = objp.mean(0)
    with mujoco.Renderer(model, H, W) as renderer:
        while len(poses) < n:
            # Board pose in the camera frame: 0.45-0.8 m away, tilted up to ~40 deg, anywhere in the view.
            depth = rng.uniform(0.45, 0.8)
            offset = np.r_[rng.uniform(-0.25, 0.25, 2) * depth, depth]
            tilt = _rot(np.r_[rng.normal(size=2), 0], rng.uniform(0.2, 0.7))
            R_cb = tilt @ _rot([0, 0, 1], rng.uniform(-0.6, 0.6))
            T_cam_board = _pose(R_cb, offset - R_cb @ centre)
            pts_cam = objp @ R_cb.T + T_cam_board[:3, 3]
            uv = pts_cam[:, :2] / pts_cam[:, 2:] * K[0, 0] + K[:2, 2]
            if uv.min() < 30 or uv[:, 0].max() > W - 30 or uv[:, 1].max() > H - 30:
                continue  # keep the whole board (and its white border) in view
            T_world_board = T_world_cam @ T_cam_board
            data.mocap_pos[0] = T_world_board[:3, 3]
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, T_world_board[:3, :3].flatten())
            data.mocap_quat[0] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="cam")
            name = f"view_{len(poses):02d}.png"
            cv2.imwrite(str(folder / name), cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2BGR))
            poses[name] = T_world_board
    return poses, K, invert_pose(T_WORLD_BASE) @ T_world_cam


@pytest.fixture(scope="module")
def board_views(tmp_path_factory):
    """12 rendered views of the board + its true poses; images written to a folder as PNG."""
    folder = tmp_path_factory.mktemp("board_images")
    poses, K, T_base_cam = render_board_views(folder)
    return folder, poses, K, T_base_cam


def _write_board_pose(tmp_path, poses, image):
    path = tmp_path / "board_pose.json"
    T_base_board = invert_pose(T_WORLD_BASE) @ poses[image]
    path.write_text(json.dumps({"image": image, "T_base_board": T_base_board.tolist()}))
    return path


def _assert_close_to_truth(c: CameraCalibration, K, T_base_cam):
    R = c.T_base_cam[:3, :3].T @ T_base_cam[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    err_mm = np.linalg.norm(c.camera_position - T_base_cam[:3, 3]) * 1000
    print(f"vs MuJoCo ({c.source}): fx {100 * (c.fx / K[0, 0] - 1):+.3f}%  fy {100 * (c.fy / K[1, 1] - 1):+.3f}%  "
          f"cx {c.cx - K[0, 2]:+.3f} px  cy {c.cy - K[1, 2]:+.3f} px  position {err_mm:.3f} mm  "
          f"orientation {angle:.4f} deg  RMS {c.reprojection_rms_px:.4f} px")
    assert abs(c.fx / K[0, 0] - 1) < 0.01 and abs(c.fy / K[1, 1] - 1) < 0.01, (c.fx, c.fy, K[0, 0])
    assert abs(c.cx - K[0, 2]) < 2 and abs(c.cy - K[1, 2]) < 2, (c.cx, c.cy, K[:2, 2])
    assert c.reprojection_rms_px < 0.5
    assert err_mm < 5, f"camera position off by {err_mm:.2f} mm"
    assert angle < 0.5, f"camera orientation off by {angle:.3f} deg"


def test_checkerboard_board_pose_matches_mujoco_camera(board_views, tmp_path, capsys):
    folder, poses, K, T_base_cam = board_views
    out = tmp_path / "cam.json"
    board_pose = _write_board_pose(tmp_path, poses, "view_05.png")
    rc = calibrate_main([
        "--images", str(folder), "--board", "7x6", "--square", "0.03", "--board-pose", str(board_pose),
        "--robot", "panda", "--camera", "workspace", "--out", str(out),
    ])
    assert rc == 0
    c = CameraCalibration.load(out)
    assert c.source == "checkerboard" and (c.width, c.height) == (W, H) and len(c.distortion) == 5
    _assert_close_to_truth(c, K, T_base_cam)
    out_text = capsys.readouterr().out
    assert "reprojection RMS" in out_text
    print(out_text)  # shown with `pytest -rP`
    # A projection through the calibration lands where the true camera puts the same base-frame point.
    pts_base = (invert_pose(T_WORLD_BASE) @ poses["view_02.png"] @ np.c_[BOARD.object_points(), np.ones(42)].T).T[:, :3]
    pts_cam = (invert_pose(T_base_cam) @ np.c_[pts_base, np.ones(42)].T).T[:, :3]
    true_uv = pts_cam[:, :2] / pts_cam[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.abs(c.project(pts_base)[0] - true_uv).max() < 1.5


def test_checkerboard_hand_eye_matches_mujoco_camera(board_views, tmp_path):
    folder, poses, K, T_base_cam = board_views
    # The board is held by the end effector: T_base_ee = T_base_board @ inv(T_ee_board).
    # Rounded to 4 decimals (0.1 mm), as a robot's pose log might be: accepted and re-orthonormalised.
    ee = {n: np.round(invert_pose(T_WORLD_BASE) @ T @ invert_pose(T_EE_BOARD), 4).tolist() for n, T in poses.items()}
    robot_poses = tmp_path / "ee.json"
    robot_poses.write_text(json.dumps({"T_base_ee": ee}))
    out = tmp_path / "he.json"
    assert calibrate_main([
        "--images", str(folder), "--board", "7x6", "--square", "0.03", "--robot-poses", str(robot_poses),
        "--robot", "ur5e", "--out", str(out), "--distortion", "radial2",
    ]) == 0
    c = CameraCalibration.load(out)
    assert c.source == "hand-eye" and c.robot == "ur5e" and len(c.distortion) == 5
    _assert_close_to_truth(c, K, T_base_cam)


def test_canonical_corner_order_is_the_board_frame(board_views):
    """Corners come back in the board frame whatever order OpenCV found them in (checked against the
    true projection of each corner), including for a board image turned upside down."""
    from modattn_data.label.calibrate import detect_corners

    folder, poses, K, T_base_cam = board_views
    T_world_cam = T_WORLD_BASE @ T_base_cam
    for name in ["view_00.png", "view_07.png"]:
        gray = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        pts_cam = (invert_pose(T_world_cam) @ poses[name] @ np.c_[BOARD.object_points(), np.ones(42)].T).T[:, :3]
        true_uv = pts_cam[:, :2] / pts_cam[:, 2:] * K[0, 0] + K[:2, 2]
        found = detect_corners(gray, BOARD).reshape(-1, 2)
        assert np.abs(found - true_uv).max() < 0.5
        flipped = detect_corners(gray[::-1, ::-1].copy(), BOARD).reshape(-1, 2)
        assert np.abs(flipped - ([W - 1, H - 1] - true_uv)).max() < 0.5


def test_too_few_images_names_the_failures(board_views, tmp_path):
    folder, poses, _, _ = board_views
    few = tmp_path / "few"
    few.mkdir()
    for name in sorted(poses)[:5]:
        (few / name).write_bytes((folder / name).read_bytes())
    cv2.imwrite(str(few / "blank.png"), np.full((H, W), 128, np.uint8))
    (few / "broken.jpg").write_bytes(b"not an image")
    board_pose = _write_board_pose(tmp_path, poses, "view_00.png")
    with pytest.raises(ConfigError) as e:
        calibrate_main(["--images", str(few), "--board", "7x6", "--square", "0.03", "--board-pose", str(board_pose),
                        "--robot", "panda", "--out", str(tmp_path / "c.json")])
    msg = str(e.value)
    assert "only 5 of 7 images" in msg and "need at least 6" in msg
    assert "blank.png: no 7x6 checkerboard found" in msg and "broken.jpg: unreadable image file" in msg
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--images", "{missing}"], "no such directory"),
        (["--images", "{empty}"], "no images"),
        (["--images", "{views}", "--board", "7by6"], "cannot parse --board '7by6'"),
        (["--images", "{views}", "--board", "8x6"], "COLS + ROWS must be odd"),
        (["--images", "{views}", "--square", "30"], "in METRES"),
        (["--images", "{views}", "--board-pose", "{missing}"], "no such file"),
        (["--images", "{views}", "--board-pose", "{badjson}"], "not valid JSON"),
        (["--images", "{views}", "--board-pose", "{badpose}"], "not a rotation"),
        (["--images", "{views}", "--board-pose", "{otherimage}"], "is not among the images"),
        (["--images", "{views}", "--robot-poses", "{badjson}"], "not valid JSON"),
        (["--images", "{views}", "--no-pose"], "--board-pose FILE"),
        (["--images", "{views}", "--out", "{empty}"], "is a directory"),
        (["--images", "{views}", "--camera-size", "64"], "--camera-size is for --sim"),
    ],
)
def test_image_cli_bad_inputs(board_views, tmp_path, args, message):
    folder, poses, _, _ = board_views
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    (tmp_path / "bad.json").write_text("{")
    T = (invert_pose(T_WORLD_BASE) @ poses["view_00.png"]).tolist()
    T[0][0] = 3.0
    (tmp_path / "badpose.json").write_text(json.dumps({"image": "view_00.png", "T_base_board": T}))
    (tmp_path / "other.json").write_text(json.dumps({"image": "x.png", "T_base_board": np.eye(4).tolist()}))
    good_pose = _write_board_pose(tmp_path, poses, "view_00.png")
    subs = {"{missing}": str(tmp_path / "missing"), "{empty}": str(tmp_path / "empty"), "{views}": str(folder),
            "{badjson}": str(tmp_path / "bad.json"), "{badpose}": str(tmp_path / "badpose.json"),
            "{otherimage}": str(tmp_path / "other.json")}
    args = [subs.get(a, a) for a in args]
    full = {"--board": "7x6", "--square": "0.03", "--board-pose": str(good_pose), "--robot": "panda",
            "--out": str(tmp_path / "c.json")}
    if "--robot-poses" in args or "--no-pose" in args:
        del full["--board-pose"]
    args = [a for a in args if a != "--no-pose"]
    for k, v in full.items():
        if k not in args:
            args += [k, v]
    with pytest.raises(ConfigError) as e:
        calibrate_main(args)
    assert message in str(e.value)


def test_parse_board():
    assert parse_board("9x6", 0.025) == Board(9, 6, 0.025)
    assert parse_board(" 7 X 6 ", 0.03) == Board(7, 6, 0.03)
    with pytest.raises(ConfigError, match="> 0"):
        parse_board("9x6", 0.0)
    with pytest.raises(ConfigError, match="at least 3x2"):
        parse_board("2x1", 0.02)


def test_hand_eye_needs_three_posed_images(board_views, tmp_path):
    folder, poses, _, _ = board_views
    images = {n: cv2.imread(str(folder / n), cv2.IMREAD_GRAYSCALE) for n in sorted(poses)[:7]}
    two = {n: np.eye(4) for n in sorted(poses)[:2]}
    with pytest.raises(ConfigError, match="at least 3 images with both a detected board and a robot pose, got 2"):
        calibrate_from_images(images, BOARD, "panda", "workspace", robot_poses=two)


def test_detects_on_large_images_through_downscaling(board_views, monkeypatch):
    """Images larger than DETECT_MAX_SIDE are searched downscaled and refined at full size."""
    import modattn_data.label.calibrate as cal
    from modattn_data.label.calibrate import detect_corners

    folder, *_ = board_views
    gray = cv2.imread(str(folder / "view_03.png"), cv2.IMREAD_GRAYSCALE)
    full = detect_corners(gray, BOARD)
    monkeypatch.setattr(cal, "DETECT_MAX_SIDE", 400)
    small = detect_corners(gray, BOARD)
    assert np.abs(full - small).max() < 0.05


def test_hand_eye_refuses_rotation_free_poses(board_views):
    folder, poses, _, _ = board_views
    images = {n: cv2.imread(str(folder / n), cv2.IMREAD_GRAYSCALE) for n in sorted(poses)}
    # Translations only: the camera pose is unobservable.
    same_rotation = {n: _pose(np.eye(3), (invert_pose(T_WORLD_BASE) @ T)[:3, 3]) for n, T in poses.items()}
    with pytest.raises(ConfigError, match="hardly differ or all turn about one axis"):
        calibrate_from_images(images, BOARD, "panda", "workspace", robot_poses=same_rotation)
    # Rotations about one axis only: still degenerate.
    one_axis = {n: _pose(_rot([0, 0, 1], 0.1 * i), [0.1 * i, 0, 0]) for i, n in enumerate(sorted(poses))}
    with pytest.raises(ConfigError, match="hardly differ or all turn about one axis"):
        calibrate_from_images(images, BOARD, "panda", "workspace", robot_poses=one_axis)
