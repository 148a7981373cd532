"""Robot descriptions and labelling a real robot's dataset (LeRobot's SO-101 follower convention).

The dataset is built here from the shipped SO-101 model the way `lerobot-record` lays out an SO
follower: `observation.state` / `action` named `<joint>.pos`, arm joints in degrees, gripper 0..100
(100 open), `action` = joint targets, 30 fps, robot_type `so_follower`. Truth comes from MuJoCo on
the model file (not from the labeler's Pinocchio path) and from a pinhole projection written here.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

import modattn_data  # noqa: F401  (sets MUJOCO_GL=egl)
from modattn_data.cli import main as cli_main
from modattn_data.contract import feature_meta
from modattn_data.errors import ConfigError, DatasetError
from modattn_data.label.calibration import CameraCalibration
from modattn_data.label.kinematics import ArmKinematics, KinematicsError, load_model
from modattn_data.label.labeler import LabelConfig, label_dataset, parse_config
from modattn_data.label.robot_description import (
    ASSETS_DIR,
    DescriptionError,
    builtin_description,
    load_description,
)

SO_MODEL = ASSETS_DIR / "so101_new_calib.xml"
JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
NAMES = [f"{j}.pos" for j in JOINTS] + ["gripper.pos"]
W, H = 96, 72
N_EP, N_FR = 3, 24
CLOSE_FRAME = 12  # episode 0: the gripper closes here; episodes 1 and 2 never close (push)


# ---------------------------------------------------------------------------------------------
# truth, independent of the labeler: MuJoCo on the model file, a pinhole projection
# ---------------------------------------------------------------------------------------------
def mujoco_tcp(q_deg: np.ndarray, gripper_deg: np.ndarray | None = None) -> np.ndarray:
    """The `gripperframe` site in the `base` body's frame, MuJoCo forward kinematics."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(SO_MODEL))
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripperframe")
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    adr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in JOINTS]
    out = np.empty((len(q_deg), 3))
    for i, q in enumerate(q_deg):
        d.qpos[:] = 0
        d.qpos[adr] = np.deg2rad(q)
        mujoco.mj_kinematics(m, d)
        R = d.xmat[base].reshape(3, 3)
        out[i] = R.T @ (d.site_xpos[site] - d.xpos[base])
    return out


def look_at(pos, target) -> np.ndarray:
    z = np.asarray(target, float) - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, np.cross(z, x), z]
    T[:3, 3] = pos
    return T


def pinhole_px(T_base_cam: np.ndarray, f: float, c: tuple[float, float], p: np.ndarray) -> np.ndarray:
    pc = (np.linalg.inv(T_base_cam) @ np.c_[p, np.ones(len(p))].T).T[:, :3]
    return np.c_[f * pc[:, 0] / pc[:, 2] + c[0], f * pc[:, 1] / pc[:, 2] + c[1]]


F, C = 60.0, ((W - 1) / 2, (H - 1) / 2)
T_CAM = look_at(np.array([0.25, -0.5, 0.4]), [0.25, 0.0, 0.1])


def so_calibration(robot="so101", T=T_CAM) -> CameraCalibration:
    return CameraCalibration(width=W, height=H, fx=F, fy=F, cx=C[0], cy=C[1], T_base_cam=np.array(T),
                             robot=robot, camera="front", source="checkerboard", reprojection_rms_px=0.1)


def trajectories(seed=0) -> np.ndarray:
    """(N_EP, N_FR, 6): arm joints in degrees inside the model's limits, gripper 0..100."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, N_FR)[:, None]
    out = []
    for ep in range(N_EP):
        a, b = rng.uniform([-40, -50, -40, -40, -80], [40, 20, 50, 50, 80], (2, 5))
        arm = a + (b - a) * t
        grip = np.full(N_FR, 80.0)
        if ep == 0:
            grip[CLOSE_FRAME:] = 5.0
        out.append(np.c_[arm, grip])
    return np.asarray(out)


def so_dataset(root: Path, values: np.ndarray | None = None, names=NAMES, robot_type="so_follower") -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    values = trajectories() if values is None else values
    feats = {
        "observation.images.front": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": list(names)},
        "action": {"dtype": "float32", "shape": (len(names),), "names": list(names)},
    }
    ds = LeRobotDataset.create("local/so", fps=30, features=feats, root=root, robot_type=robot_type)
    for ep in values:
        for f in range(len(ep)):
            ds.add_frame({
                "observation.images.front": np.zeros((H, W, 3), np.uint8),
                "observation.state": ep[f].astype(np.float32),
                "action": ep[min(f + 1, len(ep) - 1)].astype(np.float32),  # joint targets: the next state
                "task": "pick up the cube",
            })
        ds.save_episode()
    ds.finalize()
    return root


def read_table(root: Path):
    import pandas as pd

    return pd.concat([pd.read_parquet(f) for f in sorted((root / "data").glob("*/*.parquet"))], ignore_index=True)


def col(df, key) -> np.ndarray:
    v = df[key].to_numpy()
    return np.stack(v).astype(np.float64) if isinstance(v[0], np.ndarray) else v.astype(np.float64)[:, None]


@pytest.fixture(scope="module")
def so(tmp_path_factory):
    d = tmp_path_factory.mktemp("so")
    root = so_dataset(d / "so101_ds")
    calib = so_calibration().save(d / "front.json")
    return root, calib


def _label(root, calib, *extra, out):
    return label_dataset(parse_config(["--root", str(root), "--calib", str(calib), "--out", str(out), *extra]))


# ---------------------------------------------------------------------------------------------
# the model file
# ---------------------------------------------------------------------------------------------
def test_shipped_model_has_two_default_blocks_and_loads():
    """The SO-101 MJCF has two top-level <default> blocks: MuJoCo reads it, Pinocchio's parser alone
    does not; the loader merges them."""
    import pinocchio as pin

    text = SO_MODEL.read_text()
    assert text.count("\n  <default>") == 2
    with pytest.raises(IndexError, match="unordered_map::at"):
        pin.buildModelFromMJCF(str(SO_MODEL))
    arm = ArmKinematics.from_file(SO_MODEL, "gripperframe", base_frame="base")
    assert arm.joint_names == JOINTS  # the jaw joint is not on the chain to the TCP
    q = trajectories().reshape(-1, 6)[:, :5]
    np.testing.assert_allclose(arm.fk(np.deg2rad(q)), mujoco_tcp(q), atol=1e-9)
    np.testing.assert_allclose(arm.fk(np.deg2rad(q)), arm.fk_pinocchio(np.deg2rad(q)), atol=1e-10)
    assert (ASSETS_DIR / "SO-ARM100-LICENSE").read_text().startswith(" " * 33 + "Apache License")


def test_model_variants_load(tmp_path):
    """A scene that includes the robot (plus a table and a free object), missing and package:// meshes."""
    ref = ArmKinematics.from_file(SO_MODEL, "gripperframe")
    q = np.deg2rad(trajectories().reshape(-1, 6)[:10, :5])
    robot = tmp_path / "robot" / "so101.xml"
    robot.parent.mkdir()
    text = SO_MODEL.read_text().replace(
        "<asset>", '<asset>\n    <mesh name="m" file="assets/does_not_exist.stl"/>').replace(
        '<site group="3" name="baseframe"', '<geom type="mesh" mesh="m"/>\n      <site group="3" name="baseframe"')
    robot.write_text(text)
    scene = tmp_path / "scene.xml"
    scene.write_text("""<mujoco model="scene"><include file="robot/so101.xml"/>
      <worldbody><body name="table" pos="0 0 -0.4"><geom type="box" size="1 1 0.02"/></body>
      <body name="cube" pos="0.3 0 0"><freejoint/><geom type="box" size="0.02 0.02 0.02"/></body></worldbody>
    </mujoco>""")
    for path in (robot, scene):
        arm = ArmKinematics.from_file(path, "gripperframe")
        assert arm.joint_names == JOINTS
        np.testing.assert_allclose(arm.fk(q), ref.fk(q), atol=1e-12)
    # the arm mounted on a table body: base_frame = the arm's body gives FK in that body's frame
    mounted = tmp_path / "robot" / "mounted.xml"
    mounted.write_text(text.replace("<worldbody>", '<worldbody>\n<body name="table" pos="0.1 0.2 -0.4" quat="0.7071 0 0 0.7071">')
                       .replace("</worldbody>", '</body>\n<body name="cube" pos="0.3 0 0"><freejoint/>'
                                '<geom type="box" size="0.02 0.02 0.02"/></body></worldbody>'))
    arm = ArmKinematics.from_file(mounted, "gripperframe", base_frame="base")
    np.testing.assert_allclose(arm.fk(q), ref.fk(q), atol=1e-12)
    # URDF with package:// meshes: Pinocchio's kinematic model does not open them
    urdf = tmp_path / "arm.urdf"
    urdf.write_text("""<robot name="toy"><link name="base"><visual><geometry><mesh filename="package://toy/base.stl"/>
      </geometry></visual></link><link name="tool"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="tool"/><origin xyz="0 0 0.3"/>
      <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>""")
    assert ArmKinematics.from_file(urdf, "tool").joint_names == ["j1"]
    with pytest.raises(KinematicsError, match="no body or site 'hand' \\(ee_frame\\)"):
        load_model(scene, ee_frame="hand")
    bad = tmp_path / "bad.xml"
    bad.write_text('<mujoco><include file="nowhere.xml"/></mujoco>')
    with pytest.raises(KinematicsError, match="nowhere.xml.*not found"):
        load_model(bad)


# ---------------------------------------------------------------------------------------------
# labelling a dataset in LeRobot's SO follower convention with --robot so101
# ---------------------------------------------------------------------------------------------
def test_so101_dataset_is_labelled(so, tmp_path, capsys):
    root, calib = so
    targets = tmp_path / "targets.json"
    point = np.array([0.3, 0.05, 0.02])
    hidden = np.array([0.22, -0.04, 0.05])
    px = pinhole_px(T_CAM, F, C, hidden[None])[0]
    depth = float((np.linalg.inv(T_CAM) @ np.r_[hidden, 1])[2])
    targets.write_text(json.dumps({"episodes": {"1": {"point": point.tolist()},
                                                "2": {"pixel": px.tolist(), "depth": depth}}}))
    out = tmp_path / "lab"
    rc = cli_main(["label", "--root", str(root), "--calib", str(calib), "--robot", "so101", "--out", str(out),
                   "--targets", str(targets), "--preview", "2"])
    assert rc == 0, capsys.readouterr().err
    df = read_table(out)
    values = trajectories().reshape(-1, 6)
    truth = mujoco_tcp(values[:, :5])
    ee = col(df, "label.ee_pos")
    err = np.linalg.norm(ee - truth, axis=1)
    assert err.max() < 1e-3, f"FK vs MuJoCo: max {err.max() * 1e3:.4f} mm"
    px_truth = pinhole_px(T_CAM, F, C, truth)
    px_label = col(df, "label.ee_uv") * [W, H] - 0.5
    vis = col(df, "label.ee_visible")[:, 0] > 0
    assert vis.mean() > 0.5
    perr = np.linalg.norm(px_label - px_truth, axis=1)
    assert perr.max() < 2.0, f"projection vs pinhole: max {perr.max():.4f} px"
    print(f"SO-101, {len(df)} frames: FK vs MuJoCo max {err.max() * 1e3:.2e} mm; projection vs pinhole max "
          f"{perr.max():.2e} px; EE visible in {100 * vis.mean():.0f}% of frames")
    # targets: episode 0 the TCP at the first close (hysteresis on gripper.pos of the action: the command
    # closes one frame before the state), 1 and 2 from the target file
    tgt = col(df, "label.target_pos")
    np.testing.assert_allclose(tgt[:N_FR], np.repeat(truth[CLOSE_FRAME - 1 : CLOSE_FRAME], N_FR, 0), atol=1e-6)
    np.testing.assert_allclose(tgt[N_FR : 2 * N_FR], np.repeat(point[None], N_FR, 0), atol=1e-6)
    np.testing.assert_allclose(tgt[2 * N_FR :], np.repeat(hidden[None], N_FR, 0), atol=1e-5)
    assert (col(df, "label.valid") == 1).all()
    made = feature_meta(json.loads((out / "meta" / "info.json").read_text())["features"], "labeling")
    assert made["robot"] == "so101" and made["target_rule"] == "first-grasp:action+targets-file"
    assert made["description"]["joints"][0]["unit"] == "deg"
    pngs = sorted((out / "previews").glob("*.png"))
    frames = json.loads((out / "previews" / "previews.json").read_text())["frames"]
    assert len(pngs) == 2 and all(vis[f] and col(df, "label.target_visible")[f, 0] > 0 for f in frames)


def test_description_file_equals_builtin_and_normalised_units(so, tmp_path):
    """A description file (the built-in one saved), and the same motions recorded in LeRobot's
    normalised -100..100 range, give the built-in's labels."""
    root, calib = so
    ref = label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "ref"))
    desc = builtin_description("so101")
    desc.model = str(SO_MODEL)  # a path, as a user's file has
    path = desc.save(tmp_path / "so101.json")
    assert load_description(path).joints == desc.joints
    via_file = label_dataset(LabelConfig(root=root, calib=calib, description=path, out=tmp_path / "file"))
    np.testing.assert_array_equal(col(read_table(via_file), "label.ee_pos"), col(read_table(ref), "label.ee_pos"))
    # normalised: value = -100 + 200 (deg - lo) / (hi - lo) with the calibration bounds [lo, hi] in degrees
    bounds = [(-110.0, 110.0), (-100.0, 100.0), (-97.0, 97.0), (-95.0, 95.0), (-160.0, 160.0)]
    values = trajectories()
    norm = values.copy()
    for k, (lo, hi) in enumerate(bounds):
        norm[..., k] = -100 + 200 * (values[..., k] - lo) / (hi - lo)
    nroot = so_dataset(tmp_path / "norm", norm)
    data = json.loads(path.read_text())
    for j, (lo, hi) in zip(data["joints"], bounds):
        j.update(unit="normalized", range=[lo, hi])
    npath = tmp_path / "so101_norm.json"
    npath.write_text(json.dumps(data))
    lab = label_dataset(LabelConfig(root=nroot, calib=calib, description=npath, out=tmp_path / "nlab"))
    np.testing.assert_allclose(col(read_table(lab), "label.ee_pos"), col(read_table(ref), "label.ee_pos"), atol=2e-6)


def test_calibration_robot_aliases(so, tmp_path):
    """A calibration named after LeRobot's robot_type (so101_follower, so_follower) fits --robot so101."""
    root, _ = so
    for name in ("so101_follower", "so_follower", "SO101"):
        calib = so_calibration(robot=name).save(tmp_path / f"{name}.json")
        label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / f"o_{name}"))
    calib = so_calibration(robot="panda").save(tmp_path / "panda.json")
    with pytest.raises(ConfigError, match=r"calibration is for robot 'panda'.*'so_follower'.*so101_follower"):
        label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "o"))


# ---------------------------------------------------------------------------------------------
# refusals, each with its message
# ---------------------------------------------------------------------------------------------
def test_degrees_read_as_radians(so, tmp_path, capsys):
    root, calib = so
    data = builtin_description("so101").to_dict()
    data["model"] = str(SO_MODEL)
    for j in data["joints"]:
        j["unit"] = "rad"
    path = tmp_path / "rad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"outside the robot model's limits in \d+% of frames.*look like degrees.*"
                                           r"joints\[\]\.unit.*rad\.json"):
        label_dataset(LabelConfig(root=root, calib=calib, description=path, out=tmp_path / "o"))
    # the model alone (--urdf / MJCF path, names matched with LeRobot's .pos dropped, radians assumed)
    rc = cli_main(["label", "--root", str(root), "--calib", str(calib), "--urdf", str(SO_MODEL),
                   "--ee-frame", "gripperframe", "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "look like degrees" in err and "describe-robot" in err and not (tmp_path / "o2").exists()


def test_normalised_read_as_radians(so, tmp_path):
    _, calib = so
    values = trajectories()
    values[..., :5] = np.clip(values[..., :5] * 1.5, -99, 99)  # a -100..100 recording
    nroot = so_dataset(tmp_path / "norm", values)
    data = builtin_description("so101").to_dict()
    data["model"] = str(SO_MODEL)
    for j in data["joints"]:
        j["unit"] = "rad"
    path = tmp_path / "rad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"normali[sz]ed -100\.\.100.*joints\[\]\.range"):
        label_dataset(LabelConfig(root=nroot, calib=calib, description=path, out=tmp_path / "o"))


def test_names_that_do_not_match(tmp_path):
    names = [f"motor{i}.pos" for i in range(6)]
    root = so_dataset(tmp_path / "ds", names=names)
    calib = so_calibration().save(tmp_path / "c.json")
    with pytest.raises(ConfigError, match=r"joints\[shoulder_pan\]\.state 'shoulder_pan\.pos' is not in "
                                          r"observation.state.*motor0\.pos"):
        label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "o"))
    with pytest.raises(ConfigError, match=r"\['shoulder_pan', .*\] are not in observation.state.*describe-robot"):
        label_dataset(LabelConfig(root=root, calib=calib, urdf=SO_MODEL, ee_frame="gripperframe", out=tmp_path / "o"))


def test_projection_refusals(so, tmp_path):
    root, _ = so
    inverted = so_calibration(T=np.linalg.inv(T_CAM)).save(tmp_path / "inv.json")
    with pytest.raises(DatasetError, match=r"projects outside the image or behind the camera.*looks inverted"):
        label_dataset(LabelConfig(root=root, calib=inverted, robot="so101", out=tmp_path / "o"))
    away = so_calibration(T=look_at(np.array([0.25, -0.5, 0.4]), [0.25, -1.5, 0.4])).save(tmp_path / "away.json")
    with pytest.raises(DatasetError, match=r"projects outside.*base frame.*T_base_cam.*--allow-offscreen"):
        label_dataset(LabelConfig(root=root, calib=away, robot="so101", out=tmp_path / "o"))
    out = label_dataset(LabelConfig(root=root, calib=away, robot="so101", out=tmp_path / "o3", allow_offscreen=True,
                                    targets=None))
    assert (col(read_table(out), "label.ee_visible") == 0).all()


def test_missing_target_keeps_ee_labels_and_all_invalid_refused(so, tmp_path, caplog, capsys):
    root, calib = so
    with caplog.at_level(logging.WARNING, logger="modattn_data.label.labeler"):
        out = label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "o"))
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "48 of 72 frames have no target" in msg and "never closes in episode(s) [1, 2]" in msg and "--targets" in msg
    df = read_table(out)
    valid = col(df, "label.valid")[:, 0]
    assert (valid[:N_FR] == 1).all() and (valid[N_FR:] == 0).all()
    assert np.isfinite(col(df, "label.ee_pos")).all() and np.isfinite(col(df, "label.ee_uv")).all()
    assert np.isnan(col(df, "label.target_pos")[N_FR:]).all() and (col(df, "label.target_visible")[N_FR:] == 0).all()
    # no target rule and no target file: no frame is valid -> refused, exit code 2, nothing written
    data = builtin_description("so101").to_dict()
    data["model"] = str(SO_MODEL)
    data["target"] = None
    path = tmp_path / "norule.json"
    path.write_text(json.dumps(data))
    rc = cli_main(["label", "--root", str(root), "--calib", str(calib), "--description", str(path),
                   "--out", str(tmp_path / "none")])
    err = capsys.readouterr().err
    assert rc == 2 and "no frame gets valid labels" in err and "no target rule (target: null)" in err
    assert not (tmp_path / "none").exists()


@pytest.mark.parametrize("extra, message", [
    (["--robot", "so101", "--gripper", "PandaGripper"], "--gripper .* does not apply to so101"),
    (["--robot", "so101", "--description", "X.json"], "pass one of --robot, --description, --urdf"),
    (["--description", "X.json", "--gripper", "PandaGripper"], "--gripper .* does not apply with --description"),
    (["--tool-offset", "0", "0", "0.1"], "--tool-offset is only used with --urdf"),
    (["--inplace", "--out", "somewhere"], "either --out DIR or --inplace"),
    (["--preview-grid", "7y7"], "--preview-grid must be N or HxW"),
])
def test_contradictory_flags(so, tmp_path, extra, message):
    root, calib = so
    (tmp_path / "X.json").write_text("{}")
    extra = [str(tmp_path / e) if e.endswith(".json") else e for e in extra]
    with pytest.raises(ConfigError, match=message):
        label_dataset(parse_config(["--root", str(root), "--calib", str(calib), *extra]))


def test_bad_description_files(tmp_path):
    good = builtin_description("so101").to_dict()
    cases = [
        ({"joints": [{"joint": "a", "state": "a.pos", "unit": "degree"}]}, r"joints\[0\]\.unit 'degree'"),
        ({"joints": [{"joint": "a", "state": "a.pos", "unit": "normalized"}]}, r"joints\[0\]\.unit 'normalized' needs range"),
        ({"target": {"close_at": 0.3, "open_at": 0.6}}, "open_at <= close_at"),
        ({"gripper": {"state": "g", "open": 1, "closed": 1}}, "gripper.open and gripper.closed must differ"),
        ({"colour": "red"}, r"unknown field\(s\) \['colour'\]"),
        ({"format_version": 2}, "format_version must be 1"),
    ]
    for change, message in cases:
        p = tmp_path / "d.json"
        p.write_text(json.dumps({**good, **change}))
        with pytest.raises(DescriptionError, match=message):
            load_description(p)
    with pytest.raises(ConfigError, match="unknown robot 'so102'.*so101"):
        builtin_description("so102")
    assert builtin_description("so_follower").name == "so101" and builtin_description("UR5e").name == "ur5e"


# ---------------------------------------------------------------------------------------------
# modattn-data describe-robot
# ---------------------------------------------------------------------------------------------
def test_describe_robot_writes_a_description_that_labels(so, tmp_path, capsys):
    root, calib = so
    out = tmp_path / "desc" / "so101.json"
    rc = cli_main(["describe-robot", "--model", str(SO_MODEL), "--dataset", str(root), "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "could not decide: ee_frame: guessed 'gripperframe'" in printed
    desc = load_description(out)
    assert [(j.joint, j.state, j.unit) for j in desc.joints] == [(j, f"{j}.pos", "deg") for j in JOINTS]
    assert desc.gripper.state == "gripper.pos" and (desc.gripper.open, desc.gripper.closed) == (100.0, 0.0)
    assert desc.model_path().resolve() == SO_MODEL.resolve()  # stored relative to the description file
    lab = label_dataset(LabelConfig(root=root, calib=calib, description=out, out=tmp_path / "lab"))
    ref = label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "ref"))
    ok = col(read_table(ref), "label.valid")[:, 0] > 0
    np.testing.assert_allclose(col(read_table(lab), "label.ee_pos"), col(read_table(ref), "label.ee_pos"), atol=1e-9)
    assert (col(read_table(lab), "label.valid")[:, 0] > 0).tolist() == ok.tolist()


def test_describe_robot_units(tmp_path, capsys):
    from modattn_data.label.describe import propose_units

    lo, hi = -1.9, 1.9
    assert propose_units(np.linspace(-1.5, 1.5, 50), lo, hi)[0] == "rad"
    assert propose_units(np.linspace(-100, 100, 50), lo, hi)[:2] == ("normalized", (np.rad2deg(lo), np.rad2deg(hi)))
    assert propose_units(np.linspace(-60, 100, 50), lo, hi)[0] == "deg"
    _, _, note = propose_units(np.linspace(-500, 900, 50), lo, hi)
    assert "fit neither" in note
    values = trajectories()
    values[..., :5] = np.linspace(-100, 100, N_FR)[None, :, None]  # a -100..100 recording over the whole range
    root = so_dataset(tmp_path / "norm", values)
    rc = cli_main(["describe-robot", "--model", str(SO_MODEL), "--dataset", str(root), "--out", str(tmp_path / "d.json"),
                   "--ee-frame", "gripperframe"])
    printed = capsys.readouterr().out
    assert rc == 0 and "normalised -100..100" in printed
    assert {j.unit for j in load_description(tmp_path / "d.json").joints} == {"normalized"}


# ---------------------------------------------------------------------------------------------
# modattn-data view
# ---------------------------------------------------------------------------------------------
def test_view_writes_the_episode_with_its_points(so, tmp_path, capsys):
    import av

    root, calib = so
    lab = label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "lab"))
    out = tmp_path / "ep0.mp4"
    assert cli_main(["view", "--root", str(lab), "--episode", "0", "--out", str(out)]) == 0
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == N_FR
    df = read_table(lab)
    scale = frames[0].shape[1] // W
    for f in (0, N_FR - 1):
        if col(df, "label.ee_visible")[f, 0] > 0:
            u, v = col(df, "label.ee_uv")[f] * [W * scale, H * scale]
            r, g, b = frames[f][int(v), int(u)].astype(int)
            assert r > 150 and g < 100 and b < 100, (f, r, g, b)  # the EE's red dot on the black video
    assert cli_main(["view", "--root", str(root), "--out", str(tmp_path / "x.mp4")]) == 2
    assert "has no labels" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# the policy on a real robot's labelled dataset: joint-target actions
# ---------------------------------------------------------------------------------------------
def test_policy_trains_on_joint_target_actions(so, tmp_path):
    """ModAttn builds from the labelled SO-101 dataset (6-d joint-target action), takes a training step
    and predicts chunks of 6-d joint targets."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from modattn_train.configuration_modattn import ModAttnConfig

    root, calib = so
    targets = tmp_path / "t.json"
    targets.write_text(json.dumps({"episodes": {"1": {"point": [0.3, 0.0, 0.02]}, "2": {"tcp_at_frame": 20}}}))
    lab = label_dataset(LabelConfig(root=root, calib=calib, robot="so101", out=tmp_path / "lab", targets=targets))
    ds = LeRobotDataset("local/lab", root=lab, video_backend="pyav",
                        delta_timestamps={"action": [i / 30 for i in range(10)]})
    cfg = ModAttnConfig(device="cpu")
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=4))))
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    assert post(policy.predict_action_chunk(batch)).shape == (4, 10, 6)
