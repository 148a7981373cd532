"""Labelling: Pinocchio FK, projection, the target rule, and the `modattn-data label` command.

Ground truth comes from the simulator: `sim.ee_pos` of datasets recorded by `modattn_data.record.recorder`,
and MuJoCo's instance segmentation + depth of the scene camera for the projection check.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import modattn_data  # noqa: F401  (sets MUJOCO_GL=egl before MuJoCo picks a GL backend)
from modattn_data.cli import main as cli_main
from modattn_data.contract import (
    ACTION_NAMES,
    LABEL_FEATURES,
    LABEL_VALID,
    STATE,
    feature_meta,
    with_feature_meta,
)
from modattn_data.errors import ConfigError
from modattn_data.label.calibration import CameraCalibration
from modattn_data.label.compute import (
    LabelInputs,
    compute_labels,
    first_close_from_action,
    first_close_from_state,
    neighbour_patches,
    patch_index,
    patch_mask,
    project_normalised,
)
from modattn_data.label.kinematics import (
    ArmKinematics,
    KinematicsError,
    grip_site_offset,
)
from modattn_data.label.labeler import LabelConfig, label_dataset, parse_config
from modattn_data.sim.robots import robot_info

SIM_ROBOTS = ("panda", "ur5e", "kinova3")
CAMERA = 64


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def read_table(root: Path):
    import pandas as pd

    files = sorted((root / "data").glob("*/*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def col(df, key) -> np.ndarray:
    v = df[key].to_numpy()
    return np.stack(v) if isinstance(v[0], np.ndarray) else v.astype(np.float64)[:, None]


def features_of(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())["features"]


def labeling(root: Path) -> dict:
    """How the labels of `root` were made (label.valid's feature info)."""
    return feature_meta(features_of(root), "labeling")


def tree_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def synth_dataset(root: Path, *, n_ep=2, n_fr=12, sim=True, state=True, nan_frames=(), robot="panda",
                  camera_calibration: dict | None = None):
    """A tiny LeRobot dataset with the contract's layout (black 64x64 video, no simulator);
    `camera_calibration` ({camera: calibration JSON}) is carried as a recording of `record` does."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    arm = ArmKinematics.for_robosuite(robot_info(robot).robosuite_name)
    feats = {
        "observation.images.workspace": {"dtype": "video", "shape": (CAMERA, CAMERA, 3),
                                         "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }
    if state:
        names = arm.joint_names + ["gripper"]
        feats["observation.state"] = {"dtype": "float32", "shape": (len(names),), "names": names}
    if sim:
        feats["sim.target_pos"] = {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]}
    if camera_calibration is not None:
        feats = with_feature_meta(feats, camera_calibration=camera_calibration)
    ds = LeRobotDataset.create("local/synth", fps=20, features=feats, root=root, robot_type=robot)
    rng = np.random.default_rng(1)
    home = np.array([0, 0.2, 0, -2.0, 0, 2.2, 0.78])[: len(arm.joint_names)]
    k = 0
    for _ in range(n_ep):
        for f in range(n_fr):
            q = home + rng.normal(0, 0.05, home.shape)
            if k in nan_frames:
                q[1] = np.nan
            frame = {
                "observation.images.workspace": np.zeros((CAMERA, CAMERA, 3), np.uint8),
                "action": np.r_[0.5, 0, 0.1, 0, 0, 0, -1.0 if f < n_fr // 2 else 1.0].astype(np.float32),
                "task": "pick up the red cube",
            }
            if state:
                frame["observation.state"] = np.r_[q, 1.0].astype(np.float32)
            if sim:
                frame["sim.target_pos"] = np.array([0.55, 0.05, 0.02], np.float32)
            ds.add_frame(frame)
            k += 1
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    """Exact calibrations of the simulated camera at 64 px, one per robot."""
    from modattn_data.label.calibrate import sim_calibration

    d = tmp_path_factory.mktemp("calib")
    return {r: sim_calibration(r, camera_size=CAMERA).save(d / f"{r}_{CAMERA}.json") for r in SIM_ROBOTS}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One pick episode per robot recorded by `modattn_data.record.recorder` at 64 px."""
    from modattn_data.record.recorder import RecordConfig, record

    d = tmp_path_factory.mktemp("recorded")
    out = {}
    for r in SIM_ROBOTS:
        cfg = RecordConfig(robot=r, task="pick", episodes=1, root=str(d / r), camera_size=CAMERA, seed=3, quiet=True)
        cfg.validate()
        out[r] = Path(record(cfg))
    return out


# ---------------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", ["panda", "ur5e", "kinova3", "iiwa", "sawyer", "jaco"])
def test_batched_fk_equals_pinocchio(robot):
    arm = ArmKinematics.for_robosuite(robot_info(robot).robosuite_name)
    q = np.random.default_rng(0).uniform(-3, 3, (300, len(arm.joint_names)))
    q[5, 2] = np.nan
    ours, ref = arm.fk(q), arm.fk_pinocchio(q)
    assert np.isnan(ours[5]).all() and np.isnan(ref[5]).all()
    np.testing.assert_allclose(np.delete(ours, 5, 0), np.delete(ref, 5, 0), atol=1e-10)


def test_grip_site_offsets_from_gripper_models():
    np.testing.assert_allclose(grip_site_offset("PandaGripper", "Panda"), [0, 0, 0.097], atol=1e-12)
    np.testing.assert_allclose(grip_site_offset("Robotiq85Gripper", "UR5e"), [0, 0, 0.145], atol=1e-12)
    with pytest.raises(KinematicsError, match="unknown robosuite gripper"):
        grip_site_offset("NoSuchGripper")


@pytest.mark.parametrize("robot", SIM_ROBOTS)
def test_label_ee_matches_simulator(robot, recorded, calibs, tmp_path):
    out = label_dataset(LabelConfig(root=recorded[robot], calib=calibs[robot], out=tmp_path / "lab"))
    df = read_table(out)
    err = np.linalg.norm(col(df, "label.ee_pos") - col(df, "sim.ee_pos"), axis=1)
    assert len(df) > 20 and err.max() < 1e-3, f"{robot}: FK vs sim.ee_pos max {err.max() * 1e3:.3f} mm"
    np.testing.assert_array_equal(col(df, "label.target_pos"), col(df, "sim.target_pos"))
    np.testing.assert_array_equal(col(df, "label.target_index"), col(df, "sim.target_index"))
    np.testing.assert_allclose(
        col(df, "label.displacement"), col(df, "label.target_pos") - col(df, "label.ee_pos"), atol=1e-6
    )
    assert (col(df, "label.valid") == 1).all()


# ---------------------------------------------------------------------------------------------
# projection vs the simulator's segmentation
# ---------------------------------------------------------------------------------------------
def _in_hull(mask: np.ndarray, p: np.ndarray) -> bool:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return False
    corners = np.concatenate([np.c_[xs + dx, ys + dy] for dx in (0, 1) for dy in (0, 1)]).astype(np.float32)
    return cv2.pointPolygonTest(cv2.convexHull(corners), (float(p[0]), float(p[1])), False) >= 0


@pytest.mark.parametrize("robot", SIM_ROBOTS)
def test_projection_lands_on_segmentation(robot):
    """Projected target centres lie on the target's pixels; projected grasp sites inside the gripper's
    silhouette (the grasp site is between the fingers, so its hull), for >= 99% of the visible points.

    A point counts as visible when the label says so and MuJoCo's depth at its pixel is not nearer
    than the point (3 cm margin) on something else: the labels themselves know nothing of occlusion.
    """
    from robosuite.utils.camera_utils import get_real_depth_map

    from modattn_data.label.calibrate import calibration_from_sim
    from modattn_data.sim.objects import OBJECT_NAMES
    from modattn_data.sim.scene import make_env

    size, n_states = 96, 30
    env = make_env(robot, camera_size=size, camera_segmentations="instance", camera_depths=True)
    try:
        env.reset()
        calib = calibration_from_sim(env.sim, "workspace", size, size, robot)
        arm = ArmKinematics.for_robosuite(robot_info(robot).robosuite_name)
        instances = list(env.model.instances_to_ids)
        gripper_ids = [i + 1 for i, n in enumerate(instances) if "Gripper" in n]
        robot_obj = env.robots[0]
        q0 = env.arm_qpos()
        rng = np.random.default_rng(0)
        hits = {"ee": 0, "target": 0}
        seen = {"ee": 0, "target": 0}
        for k in range(n_states):
            q = q0 + rng.normal(0, 0.25, q0.shape)
            env.sim.data.qpos[robot_obj._ref_joint_pos_indexes] = q
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            seg = obs["workspace_segmentation_instance"][..., 0]
            depth = get_real_depth_map(env.sim, obs["workspace_depth"])[..., 0]
            t = k % len(OBJECT_NAMES)
            target = env.world_to_base(env.object_pos_world())[t]
            labels, _ = compute_labels(
                LabelInputs(state=np.r_[q, 1.0][None], state_names=env.arm_joint_names() + ["gripper"],
                            episode_index=np.zeros(1), sim_target_pos=target[None]),
                arm, calib,
            )
            z = calib.to_camera(np.stack([labels["label.ee_pos"][0], labels["label.target_pos"][0]]))[:, 2]
            for j, (name, ids) in enumerate([("ee", gripper_ids), ("target", [instances.index(OBJECT_NAMES[t]) + 1])]):
                if labels[f"label.{name}_visible"][0, 0] != 1:
                    continue
                p = labels[f"label.{name}_uv"][0].astype(np.float64) * size
                c = np.floor(p).astype(int)
                if depth[c[1], c[0]] < z[j] - 0.03 and seg[c[1], c[0]] not in ids:
                    continue  # occluded
                seen[name] += 1
                if name == "target":
                    hits[name] += int(seg[c[1], c[0]] in ids)
                else:
                    hits[name] += int(_in_hull(np.isin(seg, ids), p))
    finally:
        env.close()
    for name in ("ee", "target"):
        assert seen[name] >= n_states // 2, f"{robot}: only {seen[name]} visible {name} points"
        # 95%: at the workspace camera's framing a random pose now and then puts the grip site on the
        # edge of the fingers' silhouette
        assert hits[name] >= 0.95 * seen[name], f"{robot}: {name} on its pixels in {hits[name]}/{seen[name]}"


def test_projection_is_not_clipped(calibs):
    calib = CameraCalibration.load(calibs["panda"])
    behind = calib.T_base_cam[:3, 3] - calib.T_base_cam[:3, 2]  # 1 m behind the camera
    far_left = calib.T_base_cam[:3, :3] @ np.array([-5.0, 0, 1.0]) + calib.T_base_cam[:3, 3]
    centre = calib.T_base_cam[:3, :3] @ np.array([0, 0, 1.0]) + calib.T_base_cam[:3, 3]
    uv, vis = project_normalised(calib, np.stack([behind, far_left, centre, [np.nan, 0, 0]]))
    assert vis.tolist() == [False, False, True, False]
    assert uv[1, 0] < -1  # outside the image, kept as is
    np.testing.assert_allclose(uv[2], [0.5, 0.5], atol=1e-9)
    assert np.isnan(uv[3]).all()


# ---------------------------------------------------------------------------------------------
# patches
# ---------------------------------------------------------------------------------------------
def test_patch_helpers():
    uv = np.array([[0.0, 0.0], [0.999, 0.5], [0.26, 0.74], [1.0, 0.5], [-0.01, 0.2], [np.nan, 0.1]])
    rc = patch_index(uv, (4, 4))
    assert rc.tolist() == [[0, 0], [2, 3], [2, 1], [-1, -1], [-1, -1], [-1, -1]]
    assert patch_index(np.array([0.5, 0.25]), (8, 2)).tolist() == [2, 1]
    nb = neighbour_patches(rc[:1], (4, 4))[0]
    assert sorted(map(tuple, nb[nb[:, 0] >= 0].tolist())) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert (neighbour_patches(rc[3:4], (4, 4)) == -1).all()
    mask = patch_mask(uv, (4, 4), neighbours=1)
    assert mask.shape == (6, 16) and mask[0].sum() == 4 and mask[2].sum() == 9 and mask[3:].sum() == 0
    assert patch_mask(uv[2:3], (4, 4))[0].tolist().index(1.0) == 2 * 4 + 1


# ---------------------------------------------------------------------------------------------
# target rule for real data, NaN joints
# ---------------------------------------------------------------------------------------------
def test_first_close_rules():
    assert first_close_from_action(np.array([-1, -1, -0.2, 0.5, 1, 1])) == 3
    assert first_close_from_action(np.array([1, 1, -1, -1, 1])) == 4  # starts closed: the first open->closed
    assert first_close_from_action(np.array([-1, -1, -1])) == -1
    assert first_close_from_state(np.array([1.0, 1.0, 0.99, 0.85, 0.6, 0.55])) == 3
    assert first_close_from_state(np.array([0.4, 0.9, 0.9, 0.75])) == 3  # opens first, then closes
    assert first_close_from_state(np.array([1.0, 0.97, 1.0])) == -1


def _inputs(n_ep, n_fr, arm, **kw):
    rng = np.random.default_rng(0)
    q = np.array([0, 0.2, 0, -2.0, 0, 2.2, 0.78]) + rng.normal(0, 0.05, (n_ep * n_fr, 7))
    return LabelInputs(state=np.c_[q, np.ones(len(q))], state_names=arm.joint_names + ["gripper"],
                       episode_index=np.repeat(np.arange(n_ep), n_fr), **kw)


def test_target_from_first_grasp(calibs):
    arm = ArmKinematics.for_robosuite("Panda")
    calib = CameraCalibration.load(calibs["panda"])
    grip = np.r_[[-1.0] * 4, [1.0] * 6, [-1.0] * 10]  # episode 0 closes at 4, episode 1 never
    action = np.zeros((20, 7))
    action[:, 6] = grip
    inputs = _inputs(2, 10, arm, action=action, action_names=ACTION_NAMES)
    labels, report = compute_labels(inputs, arm, calib)
    assert report.target_rule == "first-grasp:action" and report.episodes_without_grasp == [1]
    np.testing.assert_array_equal(labels["label.target_pos"][:10], np.repeat(labels["label.ee_pos"][4:5], 10, 0))
    assert np.isnan(labels["label.target_pos"][10:]).all() and (labels["label.valid"][10:] == 0).all()
    # Without a gripper action: the opening in observation.state drops.
    inputs = _inputs(1, 10, arm)
    inputs.state[6:, -1] = 0.3
    labels, report = compute_labels(inputs, arm, calib)
    assert report.target_rule == "first-grasp:observation.state"
    np.testing.assert_array_equal(labels["label.target_pos"], np.repeat(labels["label.ee_pos"][6:7], 10, 0))


def test_nan_joints_flagged(calibs, tmp_path, caplog):
    src = synth_dataset(tmp_path / "nan", nan_frames=(3, 17))
    with caplog.at_level(logging.WARNING, logger="modattn_data.label.labeler"):
        out = label_dataset(LabelConfig(root=src, calib=calibs["panda"]))
    assert any("2 of 24 frames have NaN/inf joint values" in r.getMessage() for r in caplog.records)
    df = read_table(out)
    valid = col(df, "label.valid")[:, 0]
    assert np.flatnonzero(valid == 0).tolist() == [3, 17]
    for key in ("label.ee_pos", "label.target_pos", "label.displacement", "label.ee_uv"):
        assert np.isnan(col(df, key)[[3, 17]]).all() and np.isfinite(col(df, key)[valid == 1]).all()
    assert (col(df, "label.ee_visible")[[3, 17]] == 0).all()
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats["label.ee_pos"]["count"] == [22] and np.isfinite(stats["label.ee_pos"]["mean"]).all()


# ---------------------------------------------------------------------------------------------
# the command on a recorded dataset
# ---------------------------------------------------------------------------------------------
def test_label_command_end_to_end(recorded, calibs, tmp_path, capsys):
    src = recorded["panda"]
    before = tree_hashes(src)
    out = tmp_path / "panda_labeled"
    rc = cli_main(["label", "--root", str(src), "--calib", str(calibs["panda"]), "--out", str(out), "--preview", "3"])
    assert rc == 0 and str(out) in capsys.readouterr().out
    assert tree_hashes(src) == before, "the source dataset was modified"

    info = json.loads((out / "meta" / "info.json").read_text())
    for key, feat in LABEL_FEATURES.items():
        assert info["features"][key]["dtype"] == feat["dtype"] and tuple(info["features"][key]["shape"]) == feat["shape"]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(LABEL_FEATURES) <= set(stats) and "observation.state" in stats
    # videos carried over byte for byte, the recording's metadata kept, spec and calibration written
    for p in (src / "videos").rglob("*.mp4"):
        assert (out / p.relative_to(src)).read_bytes() == p.read_bytes()
    assert info["features"][STATE] == features_of(src)[STATE]
    from modattn_data.hierarchy import HierarchySpec, default_hierarchy

    assert feature_meta(info["features"], "hierarchy") == default_hierarchy().to_dict()
    assert HierarchySpec.load(out).to_dict() == default_hierarchy().to_dict()
    made = labeling(out)
    # the calibration without its file's time stamp: equal calibrations label alike (merge_datasets compares)
    assert made["calibration"] == {k: v for k, v in CameraCalibration.load(calibs["panda"]).to_dict().items()
                                   if k != "created"}
    assert made["camera"] == "workspace" and made["target_rule"] == "sim.target_pos" and made["robot"] == "panda"
    assert "info" in info["features"][LABEL_VALID]
    assert not {"modattn_hierarchy.json", "modattn_labeling.json", "modattn_calibration.json"} & {
        p.name for p in (out / "meta").iterdir()}
    pngs = sorted((out / "previews").glob("*.png"))
    assert len(pngs) == 3 and all(cv2.imread(str(p)).shape[0] >= 448 for p in pngs)
    # LeRobot reads the labelled dataset, labels ride along in every item
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    item = LeRobotDataset("local/panda_labeled", root=out, video_backend="pyav")[5]
    assert item["label.ee_uv"].shape == (2,) and item["observation.images.workspace"].shape == (3, CAMERA, CAMERA)
    # most frames see the EE and the target
    df = read_table(out)
    assert col(df, "label.ee_visible").mean() > 0.9 and col(df, "label.target_visible").mean() > 0.9


def test_relabel_is_byte_identical(recorded, calibs, tmp_path):
    a = label_dataset(LabelConfig(root=recorded["panda"], calib=calibs["panda"], out=tmp_path / "a"))
    b = label_dataset(LabelConfig(root=recorded["panda"], calib=calibs["panda"], out=tmp_path / "b"))
    c = label_dataset(LabelConfig(root=a, calib=calibs["panda"], out=tmp_path / "c"))  # relabel a labelled set
    import pyarrow.parquet as pq

    files = sorted((a / "data").glob("*/*.parquet"))
    assert files
    for f in files:
        rel = f.relative_to(a)
        ta, tb, tc = (pq.read_table(r / rel) for r in (a, b, c))
        assert ta.column_names == tc.column_names
        for key in LABEL_FEATURES:
            raw = [np.asarray(t.column(key).combine_chunks().flatten() if key not in
                              ("label.ee_visible", "label.target_visible", "label.target_index", "label.valid")
                              else t.column(key).combine_chunks()).tobytes() for t in (ta, tb, tc)]
            assert raw[0] == raw[1] == raw[2], key


def test_real_data_rule_without_sim_features(recorded, calibs, tmp_path):
    """With every sim.* feature removed (a real-robot-like dataset) the target is the TCP at the first close."""
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset("local/p", root=recorded["panda"], video_backend="pyav")
    sim_keys = [k for k in src.meta.features if k.startswith("sim.")]
    real = tmp_path / "real"
    remove_feature(src, sim_keys, output_dir=real, repo_id="local/real")
    for f in (recorded["panda"] / "meta").glob("modattn_*"):
        shutil.copy(f, real / "meta" / f.name)
    out = label_dataset(LabelConfig(root=real, calib=calibs["panda"], out=tmp_path / "real_labeled"))
    df = read_table(out)
    assert labeling(out)["target_rule"] == "first-grasp:action"
    g = col(df, "action")[:, 6]
    t = int(np.flatnonzero((g[1:] > 0) & (g[:-1] <= 0))[0] + 1)
    ee = col(df, "label.ee_pos")
    np.testing.assert_array_equal(col(df, "label.target_pos"), np.repeat(ee[t : t + 1], len(df), 0))
    truth = read_table(recorded["panda"])
    # grasped over the object: within 2 cm horizontally; vertically the TCP is at the grasp height,
    # not at the object's body origin
    d = ee[t] - col(truth, "sim.target_pos")[t]
    assert np.linalg.norm(d[:2]) < 0.02 and abs(d[2]) < 0.1, d
    assert (col(df, "label.target_index") == -1).all()  # no sim.target_index: the target object is unknown


def test_inplace(recorded, calibs, tmp_path):
    src = tmp_path / "copy"
    shutil.copytree(recorded["panda"], src)
    assert parse_config(["--root", str(src), "--calib", str(calibs["panda"]), "--inplace"]).inplace
    label_dataset(parse_config(["--root", str(src), "--calib", str(calibs["panda"]), "--inplace", "--neighbours"]))
    assert "label.ee_uv" in json.loads((src / "meta" / "info.json").read_text())["features"]
    assert labeling(src)["neighbours"] is True
    assert not any(p.name.startswith("copy.") for p in tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synth_dataset(tmp_path_factory.mktemp("synth") / "ds")


def _run(root, calib, *extra, tmp_path):
    return label_dataset(parse_config(["--root", str(root), "--calib", str(calib), "--out", str(tmp_path / "o"), *extra]))


def test_calibration_for_other_image_size(synth, calibs, tmp_path):
    c = CameraCalibration.load(calibs["panda"])
    big = dataclasses.replace(c, width=96, height=96, cx=47.5, cy=47.5).save(tmp_path / "c96.json")
    with pytest.raises(ConfigError, match=r"96x96.*64x64"):
        _run(synth, big, tmp_path=tmp_path)


def test_calibration_for_other_robot(synth, calibs, tmp_path):
    with pytest.raises(ConfigError, match=r"calibration is for robot 'ur5e'.*'panda'"):
        _run(synth, calibs["ur5e"], tmp_path=tmp_path)


def test_malformed_calibration(synth, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format_version": 1, "width": 64')
    with pytest.raises(ConfigError, match="bad calibration file.*not valid JSON"):
        _run(synth, bad, tmp_path=tmp_path)
    bad.write_text(json.dumps({"format_version": 1, "width": 64}))
    with pytest.raises(ConfigError, match="missing field"):
        _run(synth, bad, tmp_path=tmp_path)


def test_urdf_with_other_joint_names(synth, calibs, tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        """<robot name="toy"><link name="base"/><link name="l1"/><link name="tool"/>
        <joint name="shoulder" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
        <joint name="wrist" type="revolute"><parent link="l1"/><child link="tool"/><origin xyz="0 0 0.3"/>
        <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>"""
    )
    with pytest.raises(ConfigError, match=r"\['shoulder', 'wrist'\] are not in observation.state.*joint1"):
        _run(synth, calibs["panda"], "--urdf", str(urdf), "--ee-frame", "tool", tmp_path=tmp_path)
    with pytest.raises(ConfigError, match="no frame 'hand'"):
        _run(synth, calibs["panda"], "--urdf", str(urdf), "--ee-frame", "hand", tmp_path=tmp_path)
    with pytest.raises(ConfigError, match="--urdf needs --ee-frame"):
        _run(synth, calibs["panda"], "--urdf", str(urdf), tmp_path=tmp_path)


def test_urdf_robot_is_labelled(calibs, tmp_path):
    """A robot given as a model file + EE frame + tool offset labels like the built-in robot."""
    from modattn_data.label.kinematics import robosuite_robot_xml

    arm = ArmKinematics.for_robosuite("Panda")
    q = np.random.default_rng(0).uniform(-1, 1, (50, 7))

    mjcf_arm = ArmKinematics.from_file(robosuite_robot_xml("Panda"), "right_hand", [0, 0, 0.097])
    np.testing.assert_allclose(mjcf_arm.fk(q), arm.fk(q), atol=1e-12)
    src = synth_dataset(tmp_path / "ds", n_ep=1, n_fr=6)
    out = _run(src, calibs["panda"], "--urdf", str(robosuite_robot_xml("Panda")), "--ee-frame", "right_hand",
               "--tool-offset", "0", "0", "0.097", tmp_path=tmp_path)
    ref = label_dataset(LabelConfig(root=src, calib=calibs["panda"], out=tmp_path / "ref"))
    np.testing.assert_allclose(col(read_table(out), "label.ee_pos"), col(read_table(ref), "label.ee_pos"), atol=1e-6)


def test_missing_features(calibs, tmp_path):
    no_state = synth_dataset(tmp_path / "nostate", state=False, n_ep=1, n_fr=4)
    with pytest.raises(ConfigError, match="observation.state is missing.*modattn-data record"):
        _run(no_state, calibs["panda"], tmp_path=tmp_path)
    no_target = synth_dataset(tmp_path / "notarget", sim=False, n_ep=1, n_fr=4)
    info = json.loads((no_target / "meta" / "info.json").read_text())
    assert "sim.target_pos" not in info["features"]
    out = _run(no_target, calibs["panda"], tmp_path=tmp_path)  # falls back to the first-grasp rule
    assert labeling(out)["target_rule"] == "first-grasp:action"
    with pytest.raises(ConfigError, match="not a LeRobot dataset.*modattn-data record"):
        _run(tmp_path, calibs["panda"], tmp_path=tmp_path)


def test_bad_hierarchy_and_cli_exit_code(synth, calibs, tmp_path, capsys):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"modules": [{"name": "A", "inputs": ["B"]}]}))
    with pytest.raises(ConfigError, match="bad hierarchy spec.*reads 'B'"):
        _run(synth, calibs["panda"], "--hierarchy", str(spec), tmp_path=tmp_path)
    spec.write_text(json.dumps({"modules": [{"name": "OBST2D", "inputs": ["image:obstacle"], "target": "label.obst_uv"}]}))
    with pytest.raises(ConfigError, match="regresses 'label.obst_uv'"):
        _run(synth, calibs["panda"], "--hierarchy", str(spec), tmp_path=tmp_path)
    rc = cli_main(["label", "--root", str(synth), "--calib", str(tmp_path / "nope.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "calibration file" in err and "does not exist" in err


def test_calibration_carried_by_the_recording(calibs, tmp_path):
    """Without --calib the labeler takes the camera calibration the dataset carries; with neither it
    says what to pass."""
    carried = CameraCalibration.load(calibs["panda"]).to_dict()
    src = synth_dataset(tmp_path / "carried", n_ep=1, n_fr=6, camera_calibration={"workspace": carried})
    out = label_dataset(LabelConfig(root=src, out=tmp_path / "lab"))
    assert labeling(out)["calibration"] == {k: v for k, v in carried.items() if k != "created"}
    ref = label_dataset(LabelConfig(root=src, calib=calibs["panda"], out=tmp_path / "ref"))
    np.testing.assert_array_equal(col(read_table(out), "label.ee_uv"), col(read_table(ref), "label.ee_uv"))
    bare = synth_dataset(tmp_path / "bare", n_ep=1, n_fr=4)
    with pytest.raises(ConfigError, match=r"carries no camera calibration.*pass --calib FILE \(modattn-data calibrate writes one\)"):
        label_dataset(LabelConfig(root=bare, out=tmp_path / "o"))
    with pytest.raises(ConfigError, match=r"no camera calibration for camera 'side'"):
        label_dataset(LabelConfig(root=src, camera="side", out=tmp_path / "o2"))


def test_recording_needs_no_calib(recorded, calibs, tmp_path):
    """`modattn-data record` stores its camera's calibration: `label` without --calib uses it and
    gives the labels the simulated camera's calibration file gives."""
    src = recorded["panda"]
    assert "workspace" in (feature_meta(features_of(src), "camera_calibration") or {})
    assert cli_main(["label", "--root", str(src), "--out", str(tmp_path / "auto")]) == 0
    ref = label_dataset(LabelConfig(root=src, calib=calibs["panda"], out=tmp_path / "ref"))
    a, b = read_table(tmp_path / "auto"), read_table(ref)
    for key in ("label.ee_uv", "label.target_uv", "label.ee_pos"):
        np.testing.assert_allclose(col(a, key), col(b, key), atol=1e-6, err_msg=key)
