"""The data contract between record, label, train and eval: one place for every name they share.

This module imports neither robosuite nor Pinocchio (nor LeRobot): the policy plugin, which runs on
real robots, reads it as well as the simulation side. docs/data_contract.md explains each key.

Keys that start with ``observation.`` or ``action`` are policy inputs / outputs in LeRobot; the
others (``sim.*``, ``label.*``) ride along in every frame without being treated as inputs.
"""

from __future__ import annotations

# ---------------------------------------------------------------------------------------------
# Scene vocabulary
# ---------------------------------------------------------------------------------------------
TASK_NAMES: tuple[str, ...] = ("pick", "push", "putdown")
# The paper's six objects, in the order of `sim.object_pos` and `sim.target_index`.
OBJECT_NAMES: tuple[str, ...] = ("cube", "coke", "pepsi", "milk", "bottle", "bread")
# Instruction phrasings: train (recordings), eval (held out), all.
INSTRUCTION_SPLITS: tuple[str, ...] = ("train", "eval", "all")
DEFAULT_CAMERA = "workspace"
CONTROL_FREQ = 20  # Hz: the scene's control rate and the recordings' fps
RENDER_SAMPLES: tuple[int, ...] = (0, 2, 4, 8)  # anti-aliasing samples per pixel the scene renders with
# Poses of the workspace camera (modattn_data.sim.scene.CAMERA_VIEWS): "framed" frames the work (the
# default), "wide" is the earlier, farther view; a recording keeps its view in the recording metadata.
CAMERA_VIEWS: tuple[str, ...] = ("framed", "wide")
DEFAULT_CAMERA_VIEW = "framed"
CAMERA_SIZE_BOUNDS = (16, 1024)  # square camera images, pixels (even: video encoding needs it)

# ---------------------------------------------------------------------------------------------
# Recorded features (modattn-data record)
# ---------------------------------------------------------------------------------------------
IMAGE_PREFIX_KEY = "observation.images."
STATE = "observation.state"
ACTION = "action"
# The action: an absolute grip-site goal in the robot base frame; roll/pitch/yaw are extrinsic xyz
# Euler angles in radians, the yaw continuous: in [low, low + 2pi), the recording metadata's
# ACTION_YAW_RANGE (within pi of the arm's home yaw); gripper -1 open, +1 closed.
ACTION_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
ACTION_YAW_RANGE = "action_yaw_range"  # key of the recording metadata: [low, high) of the action's yaw, rad
GRIPPER_STATE_NAME = "gripper"  # last entry of observation.state: opening, normalised 0 closed .. 1 open
SIM_EE_POS = "sim.ee_pos"
SIM_OBJECT_POS = "sim.object_pos"
SIM_TARGET_POS = "sim.target_pos"
SIM_TARGET_INDEX = "sim.target_index"
SIM_TASK_INDEX = "sim.task_index"
SIM_LAYOUT_SEED = "sim.layout_seed"  # the seed the episode's layout was drawn from (int64, same every frame)
SIM_DRIVER = "sim.driver"  # int64: whose action the arm executed this step (DRIVER_EXPERT / DRIVER_POLICY)
SIM_EPISODE_SUCCESS = "sim.episode_success"  # int64: 1 on every frame of an episode whose task was done, else 0
DRIVER_EXPERT, DRIVER_POLICY = 0, 1  # values of sim.driver


def image_key(camera: str) -> str:
    """``observation.images.<camera>``: the feature of a camera's video stream."""
    return f"{IMAGE_PREFIX_KEY}{camera}"


# ---------------------------------------------------------------------------------------------
# Label features (modattn-data label)
# ---------------------------------------------------------------------------------------------
LABEL_PREFIX = "label."
LABEL_EE_POS = "label.ee_pos"
LABEL_TARGET_POS = "label.target_pos"
LABEL_DISPLACEMENT = "label.displacement"
LABEL_TARGET_INDEX = "label.target_index"
LABEL_VALID = "label.valid"
LABEL_FEATURES: dict[str, dict] = {
    LABEL_EE_POS: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    LABEL_TARGET_POS: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    LABEL_DISPLACEMENT: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    "label.ee_uv": {"dtype": "float32", "shape": (2,), "names": ["u", "v"]},
    "label.target_uv": {"dtype": "float32", "shape": (2,), "names": ["u", "v"]},
    "label.ee_visible": {"dtype": "float32", "shape": (1,), "names": None},
    "label.target_visible": {"dtype": "float32", "shape": (1,), "names": None},
    LABEL_TARGET_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
    LABEL_VALID: {"dtype": "float32", "shape": (1,), "names": None},
}


def uv_key(point: str) -> str:
    """``label.<point>_uv``: a labelled point's image coordinates (normalised, resolution free)."""
    return f"{LABEL_PREFIX}{point}_uv"


def visible_key(point: str) -> str:
    """``label.<point>_visible``: 1 where the point projects inside the image, in front of the camera."""
    return f"{LABEL_PREFIX}{point}_visible"


# ---------------------------------------------------------------------------------------------
# Where the project's metadata lives inside a dataset
# ---------------------------------------------------------------------------------------------
# LeRobot's own tools (lerobot-edit-dataset, merge / split / delete_episodes, aggregate_datasets)
# keep a feature's `info` dict in meta/info.json, but drop unknown meta/ files and unknown top-level
# keys. So the project keeps its metadata in the `info` dict of a feature it owns, under the key
# "modattn": what the recording was (robot, cameras, their calibration, render settings, codec) on
# `observation.state`; how the labels were made and the hierarchy spec on `label.valid`.
# merge_datasets also refuses datasets whose feature info differs, so the feature info holds only
# settings every dataset that can be combined shares; the parameters of each recording run (seed,
# tasks, instruction split, noise, policy) are in RUNS_FILE, which only `record --resume` reads
# (LeRobot's tools drop it).
META_KEY = "modattn"
RUNS_FILE = "meta/modattn_runs.json"  # {"format_version": 1, "runs": [...]}, see docs/data_contract.md
META_FEATURE = {
    "recording": STATE,  # dict: robot, robosuite_robot, gripper, cameras, camera_size, render, video_codec, fps, ...
    "camera_calibration": STATE,  # dict: camera -> calibration (the calibration file's JSON)
    "labeling": LABEL_VALID,  # dict: robot model, EE frame, target rule, neighbours, calibration used
    "hierarchy": LABEL_VALID,  # dict: the hierarchy spec (modattn_data.hierarchy.HierarchySpec.to_dict)
}


def feature_meta(features: dict, kind: str) -> dict | None:
    """The project's metadata `kind` (a key of META_FEATURE) from a dataset's features (the
    `features` of meta/info.json, or LeRobotDatasetMetadata.features); None when absent."""
    feature = features.get(META_FEATURE[kind])
    if not isinstance(feature, dict):
        return None
    return ((feature.get("info") or {}).get(META_KEY) or {}).get(kind)


def with_feature_meta(features: dict, **meta: dict) -> dict:
    """A copy of `features` whose owning features carry `meta` (kind=value, kinds of META_FEATURE)."""
    out = {k: dict(v) for k, v in features.items()}
    for kind, value in meta.items():
        key = META_FEATURE[kind]
        if key not in out:
            raise KeyError(f"{kind} metadata belongs on the feature {key!r}, which these features lack")
        info = dict(out[key].get("info") or {})
        info[META_KEY] = {**(info.get(META_KEY) or {}), kind: value}
        out[key]["info"] = info
    return out
