"""`modattn-data label`: add attention-supervision labels (``label.*``) to a LeRobot dataset.

    modattn-data label --root DIR [--calib FILE] [--robot R | --description FILE | --urdf PATH --ee-frame NAME]
                       [--targets FILE] [--out DIR | --inplace] [--preview N] [--hierarchy SPEC.json] [--neighbours]

Works the same on simulated and real datasets: the end-effector comes from Pinocchio FK of
``observation.state`` read through a robot description (``modattn_data.label.robot_description``:
joint names, units, gripper), the image points from the calibration (``--calib``, or the camera calibration
a recording of ``modattn-data record`` carries); ``sim.*`` is read only for the target position rule
(see ``modattn_data.label.compute`` and docs/labeling.md). The labelled dataset is a new LeRobot
dataset written with ``lerobot.datasets.dataset_tools.modify_features`` (videos copied, not
re-encoded); the source is never modified unless ``--inplace``.

What the labels were made with (``labeling``: robot model, EE frame, target rule, calibration) and
the hierarchy spec go into the ``info`` of the ``label.valid`` feature (``contract.with_feature_meta``),
which LeRobot's own dataset tools (delete / split / merge episodes, ``lerobot-edit-dataset``) keep.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modattn_data.cli import echo
from modattn_data.contract import (
    ACTION,
    LABEL_FEATURES,
    LABEL_PREFIX,
    LABEL_VALID,
    SIM_OBJECT_POS,
    SIM_TARGET_INDEX,
    SIM_TARGET_POS,
    STATE,
    feature_meta,
    image_key,
    uv_key,
    with_feature_meta,
)
from modattn_data.errors import ConfigError, DatasetError, ModAttnError

logger = logging.getLogger(__name__)



@dataclass
class LabelConfig:
    """Add attention-supervision labels (label.*) to a LeRobot dataset (written as a new dataset)."""

    # Source LeRobot dataset directory.
    root: Path | None = None
    # Camera calibration JSON (modattn-data calibrate); default: the one the recording carries.
    calib: Path | None = None
    # Built-in robot (panda, ur5e, kinova3, iiwa, sawyer, jaco, so101, so100); default: the recording's robot.
    robot: str | None = None
    # Robot description JSON (docs/labeling.md; `modattn-data describe-robot` writes one).
    description: Path | None = None
    # URDF or MJCF of a robot that is not built in, joints named as in observation.state, radians (needs --ee-frame).
    urdf: Path | None = None
    # End-effector frame of --urdf.
    ee_frame: str | None = None
    # TCP offset X Y Z in the --ee-frame frame, metres (with --urdf).
    tool_offset: tuple[float, float, float] | None = None
    # robosuite gripper class of a simulated robot (default: the recording's, else the robot's default).
    gripper: str | None = None
    # Per-episode target file (JSON: a 3-D point, a pixel + depth, or the TCP at a frame, per episode).
    targets: Path | None = None
    # Labelled dataset directory (default: <root>_labeled).
    out: Path | None = None
    # Replace the source dataset by the labelled one.
    inplace: bool = False
    # Repo id of the labelled dataset (default: local/<out dir name>).
    repo_id: str | None = None
    # Write N preview PNGs to <out>/previews/.
    preview: int = 0
    # Patch grid drawn in the previews, HxW or N (default 28x28, the paper's).
    preview_grid: str = "28x28"
    # Hierarchy spec JSON (default: the paper's hierarchy).
    hierarchy: Path | None = None
    # Mark the labels to use the point's patch plus its 8 neighbours (the paper's real-data labels).
    neighbours: bool = False
    # Camera key suffix (observation.images.<camera>); default: the calibration's.
    camera: str | None = None
    # Label even when the end effector projects outside the image in most frames (a camera that does not see it).
    allow_offscreen: bool = False

    def __post_init__(self) -> None:
        for name in ("root", "calib", "description", "urdf", "targets", "out", "hierarchy"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))

    @property
    def grid(self) -> tuple[int, int]:
        return parse_grid(self.preview_grid)

    def validate(self) -> None:
        validate_config(self)


# -- argument parsing ----------------------------------------------------------------------------
def parse_grid(text) -> tuple[int, int]:
    """``N`` or ``HxW`` (or an (H, W) pair) -> (H, W)."""
    if isinstance(text, (tuple, list)):
        vals = tuple(int(v) for v in text)
    else:
        try:
            vals = tuple(int(p) for p in str(text).lower().split("x"))
        except ValueError:
            raise ConfigError(f"--preview-grid must be N or HxW (e.g. 28 or 7x7), got {text!r}") from None
    if len(vals) == 1:
        vals = (vals[0], vals[0])
    if len(vals) != 2 or min(vals) <= 0:
        raise ConfigError(f"--preview-grid must be N or HxW with positive sizes, got {text!r}")
    return vals  # type: ignore[return-value]


def parse_config(argv: list[str]) -> LabelConfig:
    from modattn_data.config import parse_config as parse

    cfg = parse(LabelConfig, argv, prog="modattn-data label")
    cfg.__post_init__()
    validate_config(cfg)
    return cfg


def validate_config(cfg: LabelConfig) -> None:
    """Options that cannot work together, or inputs that do not exist (ConfigError, before anything is read)."""
    if cfg.root is None:
        raise ConfigError("--root DIR is required: the LeRobot dataset to label")
    if not (cfg.root / "meta" / "info.json").is_file():
        raise ConfigError(
            f"{cfg.root} is not a LeRobot dataset (no meta/info.json); record one with `modattn-data record` "
            "or pass the dataset's root directory"
        )
    if cfg.calib is not None and not cfg.calib.is_file():
        raise ConfigError(f"calibration file {cfg.calib} does not exist; write one with `modattn-data calibrate`")
    given = [f"--{n}" for n in ("robot", "description", "urdf") if getattr(cfg, n) is not None]
    if len(given) > 1:
        raise ConfigError(f"pass one of --robot, --description, --urdf, not {' and '.join(given)}")
    if cfg.urdf is not None and not cfg.ee_frame:
        raise ConfigError("--urdf needs --ee-frame NAME (the end-effector frame of that model)")
    if cfg.urdf is None and cfg.ee_frame:
        raise ConfigError("--ee-frame is only used with --urdf (a description file has ee_frame)")
    if cfg.urdf is None and cfg.tool_offset is not None:
        raise ConfigError("--tool-offset is only used with --urdf (a description file has tool_offset)")
    if cfg.gripper is not None and (cfg.urdf is not None or cfg.description is not None):
        raise ConfigError(f"--gripper (a robosuite gripper class) does not apply with {given[0]}: its EE point is "
                          "the model's EE frame plus the tool offset (the description's tool_offset / --tool-offset)")
    if cfg.description is not None and not cfg.description.is_file():
        raise ConfigError(f"robot description {cfg.description} does not exist (`modattn-data describe-robot` writes one)")
    if cfg.targets is not None and not cfg.targets.is_file():
        raise ConfigError(f"target file {cfg.targets} does not exist")
    if cfg.preview < 0:
        raise ConfigError(f"--preview must be >= 0, got {cfg.preview}")
    parse_grid(cfg.preview_grid)
    if cfg.inplace and cfg.out is not None:
        raise ConfigError("pass either --out DIR or --inplace, not both")
    if cfg.out is not None and cfg.out.resolve() == cfg.root.resolve():
        raise ConfigError("--out is the source dataset; use --inplace to replace it")


# -- reading the source dataset ------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot read {path}: {e}") from None


def _column_array(table, name: str) -> np.ndarray:
    """A fixed-length numeric column of a pyarrow table as an (N, dim) numpy array."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).reshape(len(col), 1)


def read_columns(root: Path, features: dict, names: list[str]) -> dict[str, np.ndarray]:
    """Columns from every data parquet file, in the order `dataset_tools.modify_features` walks them."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ConfigError(f"{root} has no data files (data/*/*.parquet); the dataset is incomplete")
    parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for f in files:
        table = pq.read_table(f, columns=names)
        for n in names:
            parts[n].append(_column_array(table, n))
    return {n: np.concatenate(v, axis=0) for n, v in parts.items()}


def _feature_names(features: dict, key: str) -> list[str]:
    names = features[key].get("names")
    if isinstance(names, dict):  # older LeRobot layout {"motors": [...]}
        names = next(iter(names.values()))
    return [str(n) for n in names] if names else []


def _image_size(feature: dict) -> tuple[int, int]:
    shape = list(feature["shape"])
    names = feature.get("names") or []
    if "height" in names and "width" in names:
        return int(shape[names.index("width")]), int(shape[names.index("height")])
    if len(shape) == 3 and shape[-1] in (1, 3, 4):
        return int(shape[1]), int(shape[0])
    return int(shape[2]), int(shape[1])


# -- set-up: robot model, calibration, hierarchy -------------------------------------------------
def choose_description(cfg: LabelConfig, recording: dict, info: dict):
    """The robot description to label with: --description, --urdf (names as in the state, radians),
    --robot, else the recording's robot (its ``recording`` metadata, else ``info.json``'s robot_type)."""
    from modattn_data.label.compute import DEFAULT_GRIPPER, DEFAULT_TARGET_RULE
    from modattn_data.label.robot_description import (
        RobotDescription,
        builtin_description,
        load_description,
    )

    if cfg.description is not None:
        return load_description(cfg.description)
    if cfg.urdf is not None:
        return RobotDescription(name=str(recording.get("robot") or info.get("robot_type") or cfg.urdf.stem),
                                model=str(cfg.urdf.resolve()), ee_frame=str(cfg.ee_frame),
                                tool_offset=tuple(cfg.tool_offset or (0.0, 0.0, 0.0)), joints=None,
                                gripper=DEFAULT_GRIPPER, target=DEFAULT_TARGET_RULE, source=str(cfg.urdf))
    name = cfg.robot or recording.get("robot") or info.get("robot_type")
    if not name:
        raise ConfigError("the dataset does not name its robot; pass --robot R, --description FILE "
                          "or --urdf PATH --ee-frame NAME")
    desc = builtin_description(str(name))
    data_robot = recording.get("robot")
    if cfg.robot and data_robot:
        try:
            recorded = builtin_description(str(data_robot)).name
        except ConfigError:
            recorded = str(data_robot)
        if recorded != desc.name:
            raise ConfigError(f"--robot {cfg.robot} but the dataset was recorded with {data_robot}")
    if cfg.gripper is not None and desc.robosuite_robot is None:
        raise ConfigError(f"--gripper (a robosuite gripper class) does not apply to {desc.name}, whose EE point is "
                          f"the model's {desc.ee_frame!r} frame plus its tool offset")
    return desc


def build_arm(cfg: LabelConfig, recording: dict, info: dict, desc=None):
    """(ArmKinematics, robot name, description)."""
    from modattn_data.label.kinematics import ArmKinematics, KinematicsError

    if desc is None:
        desc = choose_description(cfg, recording, info)
    try:
        if desc.robosuite_robot is not None:
            gripper = cfg.gripper or desc.robosuite_gripper or recording.get("gripper")
            arm = ArmKinematics.for_robosuite(desc.robosuite_robot, gripper=gripper)
            rec_offset = recording.get("grasp_site_offset")
            if rec_offset is not None and np.abs(np.asarray(rec_offset, float) - arm.tool_offset).max() > 1e-6:
                logger.warning("the recording's grasp-site offset %s differs from the gripper model's %s; using the model's",
                               rec_offset, arm.tool_offset.tolist())
        else:
            arm = ArmKinematics.from_file(desc.model_path(), desc.ee_frame, desc.tool_offset, base_frame=desc.base_frame)
    except KinematicsError as e:
        where = f" ({desc.source})" if desc.source and not desc.source.startswith("builtin:") else ""
        raise ConfigError(f"{e}{where}") from None
    return arm, desc.name, desc


def _description_entry(desc) -> dict:
    """The description as stored in ``labeling``: the model file by name (not where it was on this machine)."""
    d = desc.to_dict()
    if ":" not in d["model"]:
        d["model"] = Path(d["model"]).name
    return d


def read_recording_meta(features: dict) -> dict:
    """How the dataset was recorded (``modattn-data record``: robot, gripper, cameras, ...), {} if unknown.

    From ``observation.state``'s feature info (``contract.feature_meta``)."""
    return dict(feature_meta(features, "recording") or {})


def load_calibration(cfg: LabelConfig, features: dict, recording: dict):
    """The calibration to label with: ``--calib``, else the recording's calibration of ``--camera``
    (default: the recording's first camera, or the only one it has a calibration for)."""
    from modattn_data.label.calibration import CalibrationError, CameraCalibration

    if cfg.calib is not None:
        try:
            return CameraCalibration.load(cfg.calib)
        except CalibrationError as e:
            raise ConfigError(f"bad calibration file: {e}") from None
    carried = feature_meta(features, "camera_calibration") or {}
    cameras = list(recording.get("cameras") or []) or list(carried)
    camera = cfg.camera or (cameras[0] if cameras else None)
    if camera is None or camera not in carried:
        what = f"for camera {camera!r}" if camera else "of its cameras"
        raise ConfigError(f"{cfg.root} carries no camera calibration {what}: "
                          "pass --calib FILE (modattn-data calibrate writes one)")
    try:
        return CameraCalibration.from_dict(carried[camera], where=f"{cfg.root}: calibration of camera {camera!r}")
    except CalibrationError as e:
        raise ConfigError(f"bad calibration in the dataset: {e}") from None


def load_hierarchy(cfg: LabelConfig):
    from modattn_data.hierarchy import (
        HierarchySpec,
        HierarchySpecError,
        default_hierarchy,
    )

    if cfg.hierarchy is None:
        return default_hierarchy()
    if not cfg.hierarchy.is_file():
        raise ConfigError(f"hierarchy spec {cfg.hierarchy} does not exist")
    try:
        return HierarchySpec.load(cfg.hierarchy)
    except (HierarchySpecError, TypeError) as e:
        raise ConfigError(f"bad hierarchy spec {cfg.hierarchy}: {e}") from None


def check_hierarchy(spec, features: set[str]) -> None:
    """Every module target and image point of the spec must exist in the labelled dataset."""
    for m in spec.modules:
        if m.target is not None and m.target != ACTION and m.target not in features:
            raise ConfigError(
                f"hierarchy module {m.name} regresses {m.target!r}, which the labelled dataset does not have; "
                f"label features: {sorted(f for f in features if f.startswith(LABEL_PREFIX))}"
            )
    for point in spec.image_points:
        if uv_key(point) not in features:
            raise ConfigError(f"hierarchy reads image:{point} but the labeler makes no {uv_key(point)} "
                              "(points: ee, target)")


@contextlib.contextmanager
def _quiet_torchcodec_probe():
    """modify_features reopens the new dataset with LeRobot's default video backend, whose probe logs
    a long traceback when torchcodec is installed but cannot load (we decode with pyav anyway)."""
    probe = logging.getLogger("lerobot.utils.import_utils")
    level = probe.level
    probe.setLevel(logging.ERROR)
    try:
        yield
    finally:
        probe.setLevel(level)


# -- the command ---------------------------------------------------------------------------------
def label_dataset(cfg: LabelConfig) -> Path:
    """Label ``cfg.root`` and return the labelled dataset's root."""
    from lerobot.datasets.compute_stats import compute_episode_stats
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.io_utils import load_stats, write_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from modattn_data.label.calibration import CalibrationMismatch
    from modattn_data.label.compute import LabelInputs, compute_labels, read_target_file
    from modattn_data.label.robot_description import builtin_description

    t0 = time.perf_counter()
    validate_config(cfg)
    root = cfg.root
    info = _read_json(root / "meta" / "info.json")
    features = info.get("features", {})
    recording = read_recording_meta(features)

    if STATE not in features:
        raise ConfigError(
            f"{root}: {STATE} is missing (the joint values the labeler needs); record with "
            f"`modattn-data record`, or record the arm's joint positions as {STATE}"
        )
    state_names = _feature_names(features, STATE)
    if not state_names:
        raise ConfigError(f"{root}: {STATE} has no names; the labeler matches joints by name "
                          "(docs/data_contract.md): write the joint names into the feature's 'names'")

    calib = load_calibration(cfg, features, recording)
    camera = cfg.camera or calib.camera
    cam_key = image_key(camera)
    visual = [k for k, f in features.items() if f.get("dtype") in ("video", "image")]
    if cam_key not in features:
        raise ConfigError(f"{root} has no {cam_key} (the calibration's camera {camera!r}); image features: {visual}; "
                          "pass --camera or a calibration for one of them")
    arm, robot_name, desc = build_arm(cfg, recording, info)
    data_robot = recording.get("robot") or info.get("robot_type") or robot_name
    try:
        calib.check_matches(image_size=_image_size(features[cam_key]))
    except CalibrationMismatch as e:
        raise ConfigError(str(e)) from None
    accepted = desc.names() | {str(n).lower() for n in (data_robot, robot_name) if n}
    for n in (data_robot, robot_name):  # a built-in robot's other names (LeRobot's robot_type, ...)
        with contextlib.suppress(ConfigError):
            accepted |= builtin_description(str(n)).names() if n else set()
    if calib.robot and calib.robot.lower() not in accepted:
        raise ConfigError(
            f"the calibration is for robot {calib.robot!r} but the data is from robot {data_robot!r}; use the "
            f"calibration made for it, or set the calibration file's \"robot\" to one of {sorted(accepted)}"
        )
    desc.state_columns(arm.joint_names, state_names)  # names that do not match: stop before reading the data
    spec = load_hierarchy(cfg)
    check_hierarchy(spec, set(features) | set(LABEL_FEATURES))

    # columns
    wanted = [STATE, "episode_index", "frame_index"]
    optional = [ACTION, SIM_TARGET_POS, SIM_OBJECT_POS, SIM_TARGET_INDEX]
    wanted += [k for k in optional if k in features]
    cols = read_columns(root, features, wanted)
    inputs = LabelInputs(
        state=cols[STATE],
        state_names=state_names,
        episode_index=cols["episode_index"].reshape(-1),
        action=cols.get(ACTION),
        action_names=_feature_names(features, ACTION) if ACTION in features else None,
        sim_target_pos=cols.get(SIM_TARGET_POS),
        sim_object_pos=cols.get(SIM_OBJECT_POS),
        sim_target_index=cols[SIM_TARGET_INDEX].reshape(-1) if SIM_TARGET_INDEX in cols else None,
        frame_index=cols["frame_index"].reshape(-1),
    )
    entries = read_target_file(cfg.targets) if cfg.targets is not None else None
    try:
        labels, report = compute_labels(inputs, arm, calib, description=desc, target_entries=entries, check=True,
                                        allow_offscreen=cfg.allow_offscreen)
    except ModAttnError as e:
        raise DatasetError(f"{root}: {e}") from None
    except ValueError as e:
        raise ConfigError(f"{root}: {e}") from None
    t_labels = time.perf_counter() - t0
    if report.n_invalid_joints:
        logger.warning("%d of %d frames have NaN/inf joint values: flagged %s = 0, labels NaN",
                       report.n_invalid_joints, report.n_frames, LABEL_VALID)
    if report.no_target_reason:
        logger.warning("%d of %d frames have no target (%s = 0, EE labels kept): %s",
                       report.n_no_target, report.n_frames, LABEL_VALID, report.no_target_reason)
    if not (labels[LABEL_VALID] > 0).any():
        why = "; ".join(r for r in (
            f"{report.n_invalid_joints} of {report.n_frames} frames have NaN/inf joint values" if report.n_invalid_joints else "",
            report.no_target_reason) if r)
        raise DatasetError(f"{root}: no frame gets valid labels ({why}); nothing was written")
    logger.info("labels for %d frames in %.2f s (target rule: %s; EE visible %.1f%%, target visible %.1f%%)",
                report.n_frames, t_labels, report.target_rule, 100 * report.ee_visible_fraction,
                100 * report.target_visible_fraction)

    # How the labels were made: only what holds for every frame, so that datasets labelled alike
    # stay equal in their features (LeRobot's merge_datasets requires it) and the entry stays true
    # after episodes are deleted or split off. Per-run counts are logged above.
    labeling = {
        "robot": robot_name,
        "robot_model": Path(arm.source).name,
        "ee_frame": arm.ee_frame,
        "gripper": arm.gripper,
        "tool_offset": arm.tool_offset.tolist(),
        "camera": camera,
        "target_rule": report.target_rule,
        "description": _description_entry(desc),
        "neighbours": bool(cfg.neighbours),
        # the calibration's numbers and provenance, not when its file was written
        "calibration": {k: v for k, v in calib.to_dict().items() if k != "created"},
    }

    # write
    out = cfg.root.with_name(cfg.root.name + ".labeling-tmp") if cfg.inplace else (
        cfg.out or cfg.root.with_name(cfg.root.name + "_labeled"))
    if out.exists():
        raise ConfigError(f"output {out} already exists; pass another --out or remove it")
    repo_id = cfg.repo_id or f"local/{(cfg.root if cfg.inplace else out).name}"
    src = LeRobotDataset(repo_id=f"local/{root.name}", root=root, video_backend="pyav")
    old_labels = [k for k in src.meta.features if k.startswith(LABEL_PREFIX)]
    if old_labels:
        logger.info("replacing the existing label features %s", old_labels)
    label_features = with_feature_meta(
        {k: {**v, "shape": list(v["shape"])} for k, v in LABEL_FEATURES.items()},
        labeling=labeling, hierarchy=spec.to_dict(),
    )
    add = {k: (labels[k], label_features[k]) for k in LABEL_FEATURES}
    stripped = out.with_name(out.name + ".unlabelled-tmp")
    with _quiet_torchcodec_probe():
        if old_labels:  # modify_features refuses to add a feature that exists, even one it removes
            shutil.rmtree(stripped, ignore_errors=True)
            src = modify_features(src, remove_features=old_labels, output_dir=stripped, repo_id=repo_id)
        try:
            modify_features(src, add_features=add, output_dir=out, repo_id=repo_id)
        finally:
            shutil.rmtree(stripped, ignore_errors=True)

    # stats of the new features over the valid frames (modify_features only carries the old ones)
    valid = labels[LABEL_VALID][:, 0] > 0
    stats = load_stats(out) or {}
    if valid.any():
        new_stats = compute_episode_stats({k: v[valid] for k, v in labels.items()}, LABEL_FEATURES)
        stats.update(new_stats)
    else:
        logger.warning("no valid frame: no statistics for the label features")
    write_stats(stats, out)

    if cfg.inplace:
        old = cfg.root.with_name(cfg.root.name + ".labeling-old")
        cfg.root.rename(old)
        out.rename(cfg.root)
        shutil.rmtree(old)
        out = cfg.root
    if cfg.preview:
        from modattn_data.label.preview import write_previews

        write_previews(out, cam_key, cfg.preview, cfg.grid, neighbours=1 if cfg.neighbours else 0)
    logger.info("labelled dataset written to %s in %.1f s", out, time.perf_counter() - t0)
    return out


def main(argv: list[str]) -> int:
    cfg = parse_config(argv)
    out = label_dataset(cfg)
    echo(f"labelled dataset: {out}")
    return 0
