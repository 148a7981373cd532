"""`modattn-data describe-robot`: write a robot description for a dataset and a kinematic model.

    modattn-data describe-robot --model MODEL.urdf|.xml --dataset DIR --out FILE.json
                                [--ee-frame NAME] [--base-frame NAME] [--name NAME]

It matches the model's joints (those on the chain from the base to the EE frame) to
``observation.state``'s names (exactly, or without LeRobot's ``.pos`` suffix / robosuite's
``robot0_`` prefix, case-insensitively), proposes each joint's unit from the recorded values
against the model's joint limits (rad, deg, or LeRobot's normalised −100..100 range), finds the
gripper entry, and lists what it could not decide. The description format: docs/labeling.md
("Robot description files"); `modattn-data label --description FILE` uses it.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import ACTION, STATE
from modattn_data.errors import ConfigError, DatasetError

logger = logging.getLogger(__name__)

FIT = 0.98  # a unit fits a joint when this fraction of its values lie inside the model's limits
EE_FRAME_HINTS = ("gripperframe", "gripper_frame", "tcp", "tool0", "ee", "ee_link", "end_effector", "right_hand",
                  "grip_site", "gripper_frame_link", "hand")


@dataclass
class DescribeRobotConfig:
    """Write a robot description (JSON) for a LeRobot dataset and a URDF / MJCF model."""

    # URDF or MJCF model file of the robot.
    model: Path | None = None
    # LeRobot dataset recorded with that robot.
    dataset: Path | None = None
    # Output description JSON.
    out: Path | None = None
    # End-effector (TCP) frame of the model; default: guessed from its frame names.
    ee_frame: str | None = None
    # Body / link the labels and the calibration are in; default: the model's root.
    base_frame: str | None = None
    # Robot name (default: the dataset's robot_type).
    name: str | None = None

    def validate(self) -> None:
        for opt in ("model", "dataset", "out"):
            if getattr(self, opt) is None:
                raise ConfigError(f"--{opt} is required (modattn-data describe-robot --model M --dataset D --out FILE)")
            setattr(self, opt, Path(getattr(self, opt)))
        if not self.model.is_file():
            raise ConfigError(f"--model {self.model} does not exist (a .urdf or an MJCF .xml)")
        if not (self.dataset / "meta" / "info.json").is_file():
            raise ConfigError(f"--dataset {self.dataset} is not a LeRobot dataset (no meta/info.json)")
        if self.out.suffix.lower() != ".json":
            raise ConfigError(f"--out {self.out}: the description is a JSON file; use a .json name")


@dataclass
class Proposal:
    description: object  # RobotDescription
    undecided: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _key(name: str) -> str:
    return re.sub(r"^robot\d+_", "", name).removesuffix(".pos").lower()


def _guess_ee_frame(model) -> str:
    import pinocchio as pin

    names = [f.name for f in model.frames if f.type in (pin.BODY, pin.OP_FRAME, pin.FIXED_JOINT)]
    for hint in EE_FRAME_HINTS:
        for n in names:
            if n.lower() == hint:
                return n
    deepest = max((f for f in model.frames if f.type == pin.BODY), key=lambda f: len(model.supports[f.parentJoint]))
    return deepest.name


def _fits(q: np.ndarray, lo: float, hi: float, margin: float) -> bool:
    return bool(((q >= lo - margin) & (q <= hi + margin)).mean() >= FIT)


def propose_units(values: np.ndarray, lo: float, hi: float) -> tuple[str, tuple[float, float] | None, str]:
    """(unit, normalised range or None, note or "" when decided) for one joint's recorded values."""
    from modattn_data.label.compute import LIMIT_MARGIN_RAD as m

    v = values[np.isfinite(values)]
    if v.size == 0:
        return "rad", None, "no finite values: unit not decided"
    vmax = float(np.abs(v).max())
    span = f"values {v.min():.3g}..{v.max():.3g}"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        unit = "deg" if vmax > 2 * np.pi else "rad"
        return unit, None, f"the model gives no limits; {span}, guessed {unit}"
    rad, deg, norm = _fits(v, lo, hi, m), _fits(np.deg2rad(v), lo, hi, m), vmax <= 100.0 + 1e-6
    limits = f"limits {np.rad2deg(lo):.0f}..{np.rad2deg(hi):.0f} deg"
    if rad and not deg:
        return "rad", None, ""
    if rad and deg:
        return "rad", None, f"{span} fit both rad and deg ({limits}); chose rad"
    at_bounds = norm and v.min() <= -95.0 and v.max() >= 95.0  # a -100..100 recording reaches both ends
    if deg and not at_bounds:
        return "deg", None, (f"{span} fit deg, and LeRobot's normalised -100..100 range as well ({limits}); chose deg"
                             if norm and vmax > 0.5 * np.rad2deg(min(abs(lo), abs(hi))) else "")
    if norm:
        also = " (they fit deg too)" if deg else ""
        return "normalized", (float(np.rad2deg(lo)), float(np.rad2deg(hi))), (
            f"{span} look like LeRobot's normalised -100..100 range{also}; range set to the model's {limits}: set it to "
            "the joint's calibrated bounds")
    return "rad", None, f"{span} fit neither rad, deg nor -100..100 ({limits}): check the joint and its state entry"


def describe(cfg: DescribeRobotConfig) -> Proposal:
    """The proposed description (not written) and what could not be decided."""
    from modattn_data.label.kinematics import ArmKinematics, KinematicsError, load_model
    from modattn_data.label.labeler import _feature_names, _read_json, read_columns
    from modattn_data.label.robot_description import (
        GripperMap,
        JointMap,
        RobotDescription,
        TargetRule,
    )

    cfg.validate()
    info = _read_json(cfg.dataset / "meta" / "info.json")
    features = info.get("features", {})
    if STATE not in features:
        raise DatasetError(f"{cfg.dataset} has no {STATE}: nothing to describe")
    state_names = _feature_names(features, STATE)
    action_names = _feature_names(features, ACTION) if ACTION in features else []
    notes, undecided = [], []
    try:
        model = load_model(cfg.model, base_frame=cfg.base_frame, ee_frame=cfg.ee_frame)
        ee_frame = cfg.ee_frame or _guess_ee_frame(model)
        if cfg.ee_frame is None:
            undecided.append(f"ee_frame: guessed {ee_frame!r} from the model's frame names; set ee_frame (and "
                             "tool_offset) to the tool-centre point")
            model = load_model(cfg.model, base_frame=cfg.base_frame, ee_frame=ee_frame)
        arm = ArmKinematics(model=model, ee_frame=ee_frame, source=str(cfg.model), base_frame=cfg.base_frame)
    except KinematicsError as e:
        raise ConfigError(str(e)) from None
    values = read_columns(cfg.dataset, features, [STATE])[STATE].astype(np.float64)
    by_key: dict[str, int] = {}
    for i, n in enumerate(state_names):
        by_key.setdefault(_key(n), i)
    joints, used = [], set()
    for k, name in enumerate(arm.joint_names):
        col = state_names.index(name) if name in state_names else by_key.get(_key(name))
        if col is None:
            undecided.append(f"joints[{name}].state: no observation.state entry matches model joint {name!r} "
                             f"(names: {state_names})")
            joints.append(JointMap(joint=name, state=""))
            continue
        used.add(col)
        lo, hi = arm.joint_limits[k]
        unit, rng, note = propose_units(values[:, col], lo, hi)
        if note:
            (undecided if "neither" in note or "no finite" in note else notes).append(f"joints[{name}]: {note}")
        joints.append(JointMap(joint=name, state=state_names[col], unit=unit, range=rng))
    gripper = None
    rest = [i for i in range(len(state_names)) if i not in used and "grip" in state_names[i].lower()]
    if rest:
        g = state_names[rest[0]]
        v = values[:, rest[0]]
        v = v[np.isfinite(v)]
        if g.endswith(".pos") and v.size and v.min() >= -1e-6 and v.max() <= 100 + 1e-6:
            gripper = GripperMap(state=g, open=100.0, closed=0.0, action=g if g in action_names else None)
            notes.append(f"gripper {g!r}: LeRobot's 0..100 range, assumed 100 = open, 0 = closed")
        else:
            lo_v, hi_v = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
            gripper = GripperMap(state=g, open=hi_v, closed=lo_v, action=g if g in action_names else None)
            undecided.append(f"gripper.open / gripper.closed: set to the recorded maximum {hi_v:.3g} and minimum "
                             f"{lo_v:.3g}; swap them if the larger value is closed")
    else:
        undecided.append("gripper: no unused observation.state entry named like a gripper; without one the target "
                         "rule cannot see grasps (give targets in a target file)")
    name = cfg.name or str(info.get("robot_type") or cfg.model.stem)
    try:
        model_ref = os.path.relpath(cfg.model.resolve(), cfg.out.resolve().parent)
    except ValueError:
        model_ref = str(cfg.model.resolve())
    desc = RobotDescription(
        name=name, model=model_ref, ee_frame=ee_frame, base_frame=cfg.base_frame, joints=joints, gripper=gripper,
        target=TargetRule(close_at=0.75, open_at=0.5) if gripper is not None else None,
        source=str(cfg.out),
    )
    if cfg.base_frame is None:
        notes.append(f"base_frame: the model's root ({model.frames[1].name if len(model.frames) > 1 else 'universe'}); "
                     "the calibration's T_base_cam must be in that frame")
    return Proposal(desc, undecided, notes)


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(DescribeRobotConfig, argv, prog="modattn-data describe-robot")
    proposal = describe(cfg)
    proposal.description.save(cfg.out)
    d = proposal.description
    echo(f"wrote {cfg.out}: {d.name}, model {d.model}, EE frame {d.ee_frame!r}, "
         + ", ".join(f"{j.joint} <- {j.state or '?'} [{j.unit}]" for j in d.joints))
    for n in proposal.notes:
        echo(f"note: {n}")
    for u in proposal.undecided:
        echo(f"could not decide: {u}")
    if not proposal.undecided:
        echo("everything was decided; check the notes, then: modattn-data label --description "
             f"{cfg.out} --root {cfg.dataset} --calib FILE")
    return 0
