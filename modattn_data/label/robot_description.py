"""Robot descriptions: how a dataset's ``observation.state`` drives a kinematic model.

A description (a JSON file, format in docs/labeling.md, "Robot description files"; or a built-in
one by name) says

* ``model``: the kinematic model file (URDF or MJCF; a path relative to the description file),
  or ``robosuite:<Robot>`` for robosuite's own arms, or ``builtin:<file>`` for a model shipped in
  ``modattn_data/assets``;
* ``base_frame``: the body / link whose frame the calibration's ``T_base_cam`` and every 3-D label
  are in (default: the model's root; for an MJCF, the top-level body holding the EE frame);
* ``ee_frame`` + ``tool_offset``: the tool-centre point, a frame of the model plus an offset in it (m);
* ``joints``: for every model joint on the chain to the EE, the ``observation.state`` entry that
  drives it, its ``unit`` (``rad``, ``deg``, or ``normalized``: LeRobot's −100..100 range, with
  ``range`` = the joint angles in degrees at −100 and +100), ``sign`` and ``offset`` (radians,
  added after the sign): ``q_model = sign · value_in_rad + offset``. ``null`` = the state names are
  the model's joint names (a robosuite ``robot0_`` prefix or LeRobot's ``.pos`` suffix allowed), in
  radians;
* ``gripper``: the state entry (and the action entry) with the gripper's value, and the values
  for open and closed (``open``, ``closed``; ``action_open``, ``action_closed``); ``null`` = none;
* ``target``: the real-data target rule, ``{"rule": "first-close", "close_at": c, "open_at": o}``
  (closedness ``(value − open) / (closed − open)``: the gripper counts as closed once it rises
  above ``close_at`` and as open again once it falls to ``open_at`` or below), or ``null`` (no
  rule: target labels are left invalid unless a target file gives them).

``load_description(path)`` reads and checks a file; ``builtin_description(name)`` gives the
built-in ones (``BUILTIN_ROBOTS``); ``resolve_description(name_or_path)`` either.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from modattn_data.errors import ConfigError

FORMAT_VERSION = 1
UNITS = ("rad", "deg", "normalized")
TARGET_RULES = ("first-close",)
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
LEROBOT_POS_SUFFIX = ".pos"  # LeRobot robots name their joint features <motor>.pos


class DescriptionError(ConfigError):
    """A robot description file that cannot work; the message names the file and the field."""


@dataclass
class JointMap:
    """One model joint and the ``observation.state`` entry that drives it."""

    joint: str  # model joint name
    state: str  # observation.state entry name
    unit: str = "rad"  # rad | deg | normalized
    sign: float = 1.0
    offset: float = 0.0  # radians, added after the sign
    range: tuple[float, float] | None = None  # unit "normalized": joint angle (deg) at -100 and +100


@dataclass
class GripperMap:
    state: str | None = None  # observation.state entry with the gripper's value
    open: float = 1.0
    closed: float = 0.0
    action: str | None = None  # action entry with the gripper command (used first when present)
    action_open: float | None = None  # default: open
    action_closed: float | None = None  # default: closed


@dataclass
class TargetRule:
    rule: str = "first-close"
    close_at: float = 0.5  # closedness above which the gripper counts as closed
    open_at: float = 0.5  # closedness at or below which it counts as open again


@dataclass
class RobotDescription:
    name: str
    model: str  # path (relative to the description file), robosuite:<Robot> or builtin:<file>
    ee_frame: str
    base_frame: str | None = None
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joints: list[JointMap] | None = None
    gripper: GripperMap | None = None
    target: TargetRule | None = field(default_factory=TargetRule)
    aliases: tuple[str, ...] = ()  # other names of the robot (LeRobot's robot_type, calibration files)
    robosuite_gripper: str | None = None  # robosuite models: gripper class (default: the robot's)
    source: str = ""  # where the description came from (file path or "builtin:<name>")

    # -- the model ---------------------------------------------------------------------------------
    @property
    def robosuite_robot(self) -> str | None:
        return self.model.split(":", 1)[1] if self.model.startswith("robosuite:") else None

    def model_path(self) -> Path:
        """The model file (not for robosuite models)."""
        if self.model.startswith("builtin:"):
            return ASSETS_DIR / self.model.split(":", 1)[1]
        p = Path(self.model).expanduser()
        if not p.is_absolute() and self.source and not self.source.startswith("builtin:"):
            p = Path(self.source).resolve().parent / p
        return p

    def names(self) -> set[str]:
        """Lower-case names this robot goes by (its name, aliases)."""
        return {n.lower() for n in (self.name, *self.aliases)}

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        d.pop("robosuite_gripper") if self.robosuite_gripper is None else None
        return {"format_version": FORMAT_VERSION, **d}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    # -- state -> joint values -----------------------------------------------------------------------
    def state_columns(self, model_joints: list[str], state_names: list[str]) -> list[int]:
        """Column of ``observation.state`` for each model joint (in ``model_joints`` order)."""
        where = self.source or self.name
        if self.joints is None:
            lookup = {}
            for i, n in enumerate(state_names):
                for key in (n, re.sub(r"^robot\d+_", "", n), n.removesuffix(LEROBOT_POS_SUFFIX)):
                    lookup.setdefault(key, i)
            missing = [j for j in model_joints if j not in lookup]
            if missing:
                raise DescriptionError(
                    f"the robot model's joints {missing} are not in observation.state; model joints: "
                    f"{model_joints}; observation.state names: {list(state_names)}. Map them in a robot "
                    "description (joints[].state, `modattn-data describe-robot` writes one)"
                )
            return [lookup[j] for j in model_joints]
        by_joint = {m.joint: m for m in self.joints}
        missing = [j for j in model_joints if j not in by_joint]
        if missing:
            raise DescriptionError(f"{where}: joints lacks the model joint(s) {missing} on the chain to "
                                   f"{self.ee_frame!r}; model joints: {model_joints}")
        cols = []
        for j in model_joints:
            m = by_joint[j]
            if m.state not in state_names:
                raise DescriptionError(
                    f"{where}: joints[{j}].state {m.state!r} is not in observation.state; names there: "
                    f"{list(state_names)}"
                )
            cols.append(state_names.index(m.state))
        return cols

    def joint_maps(self, model_joints: list[str]) -> list[JointMap]:
        if self.joints is None:
            return [JointMap(joint=j, state=j) for j in model_joints]
        by_joint = {m.joint: m for m in self.joints}
        return [by_joint[j] for j in model_joints]

    def to_radians(self, values: np.ndarray, model_joints: list[str]) -> np.ndarray:
        """Model joint values (N, n) in radians from the state columns ``values`` (N, n) in model order."""
        values = np.asarray(values, dtype=np.float64)
        out = np.empty_like(values)
        for k, m in enumerate(self.joint_maps(model_joints)):
            out[:, k] = m.sign * convert_unit(values[:, k], m) + m.offset
        return out


def convert_unit(v: np.ndarray, m: JointMap) -> np.ndarray:
    if m.unit == "rad":
        return v
    if m.unit == "deg":
        return np.deg2rad(v)
    lo, hi = m.range  # type: ignore[misc]
    return np.deg2rad(lo + (v + 100.0) / 200.0 * (hi - lo))


# -- built-in descriptions --------------------------------------------------------------------------
_SO_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")


def _so_follower(name: str, aliases: tuple[str, ...]) -> RobotDescription:
    return RobotDescription(
        name=name,
        model="builtin:so101_new_calib.xml",
        base_frame="base",
        ee_frame="gripperframe",
        joints=[JointMap(joint=j, state=f"{j}{LEROBOT_POS_SUFFIX}", unit="deg") for j in _SO_JOINTS],
        gripper=GripperMap(state=f"gripper{LEROBOT_POS_SUFFIX}", open=100.0, closed=0.0,
                           action=f"gripper{LEROBOT_POS_SUFFIX}"),
        target=TargetRule(close_at=0.75, open_at=0.5),
        aliases=aliases,
        source=f"builtin:{name}",
    )


def _sim_robot(name: str) -> RobotDescription:
    from modattn_data.sim.robots import ROBOTS

    info = ROBOTS[name]
    return RobotDescription(
        name=name,
        model=f"robosuite:{info.robosuite_name}",
        ee_frame="right_hand",
        joints=None,
        # observation.state's gripper: opening 1 open .. 0 closed; action's: -1 open .. +1 closed
        gripper=GripperMap(state="gripper", open=1.0, closed=0.0, action="gripper", action_open=-1.0, action_closed=1.0),
        target=TargetRule(close_at=0.5, open_at=0.5),
        aliases=(info.robosuite_name,),
        source=f"builtin:{name}",
    )


def _builtins() -> dict[str, RobotDescription]:
    from modattn_data.sim.robots import ROBOTS

    out = {n: _sim_robot(n) for n in ROBOTS}
    # LeRobot names the SO-100 and SO-101 followers' robot_type "so_follower" (0.6), "so101_follower" /
    # "so100_follower" (earlier); both arms share the SO-101 model's kinematics and LeRobot's calibration
    # puts each joint's zero at the middle of its range, as the SO-101 "new calibration" model does.
    out["so101"] = _so_follower("so101", ("so101_follower", "so_follower", "so_arm101"))
    out["so100"] = _so_follower("so100", ("so100_follower", "so_arm100"))
    return out


BUILTIN_ROBOTS: tuple[str, ...] = ("panda", "ur5e", "kinova3", "iiwa", "sawyer", "jaco", "so101", "so100")


def builtin_description(name: str) -> RobotDescription:
    """A built-in description by name or alias (case-insensitive)."""
    key = name.strip().lower()
    table = _builtins()
    for d in table.values():
        if key in d.names():
            return d
    raise ConfigError(f"unknown robot {name!r}; built-in robots: {', '.join(table)}; for another robot give a "
                      "robot description file (--description FILE, `modattn-data describe-robot` writes one)")


def resolve_description(name_or_path: str | Path) -> RobotDescription:
    text = str(name_or_path)
    if text.lower().endswith(".json") or Path(text).is_file():
        return load_description(text)
    return builtin_description(text)


# -- reading files -----------------------------------------------------------------------------------
def _num(where: str, field_: str, v, *, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DescriptionError(f"{where}: {field_} must be a number, got {v!r}")
    if positive and v <= 0:
        raise DescriptionError(f"{where}: {field_} must be > 0, got {v!r}")
    return float(v)


def _only(where: str, field_: str, d: dict, allowed: set[str]) -> None:
    if not isinstance(d, dict):
        raise DescriptionError(f"{where}: {field_} must be a JSON object, got {type(d).__name__}")
    extra = sorted(set(d) - allowed)
    if extra:
        raise DescriptionError(f"{where}: unknown field(s) {extra} in {field_}; allowed: {sorted(allowed)}")


def description_from_dict(data: dict, where: str) -> RobotDescription:
    top = {"format_version", "name", "model", "base_frame", "ee_frame", "tool_offset", "joints", "gripper",
           "target", "aliases", "robosuite_gripper"}
    _only(where, "the description", data, top)
    if data.get("format_version") != FORMAT_VERSION:
        raise DescriptionError(f"{where}: format_version must be {FORMAT_VERSION}, got {data.get('format_version')!r}")
    for req in ("name", "model", "ee_frame"):
        if not isinstance(data.get(req), str) or not data[req].strip():
            raise DescriptionError(f"{where}: missing field {req!r} (a non-empty string)")
    offset = data.get("tool_offset", [0.0, 0.0, 0.0])
    if not isinstance(offset, list) or len(offset) != 3:
        raise DescriptionError(f"{where}: tool_offset must be [x, y, z] in metres, got {offset!r}")
    offset = tuple(_num(where, "tool_offset", v) for v in offset)
    joints = None
    if data.get("joints") is not None:
        if not isinstance(data["joints"], list) or not data["joints"]:
            raise DescriptionError(f"{where}: joints must be a non-empty list (or null)")
        joints = []
        for i, j in enumerate(data["joints"]):
            f = f"joints[{i}]"
            _only(where, f, j, {"joint", "state", "unit", "sign", "offset", "range"})
            for req in ("joint", "state"):
                if not isinstance(j.get(req), str):
                    raise DescriptionError(f"{where}: {f}.{req} is missing (a string)")
            unit = j.get("unit", "rad")
            if unit not in UNITS:
                raise DescriptionError(f"{where}: {f}.unit {unit!r}: choose one of {', '.join(UNITS)}")
            rng = j.get("range")
            if unit == "normalized":
                if not isinstance(rng, list) or len(rng) != 2:
                    raise DescriptionError(f"{where}: {f}.unit 'normalized' needs range [deg at -100, deg at +100] "
                                           "(the joint's calibrated bounds)")
                rng = (_num(where, f"{f}.range", rng[0]), _num(where, f"{f}.range", rng[1]))
                if rng[0] == rng[1]:
                    raise DescriptionError(f"{where}: {f}.range must span a non-zero interval")
            elif rng is not None:
                raise DescriptionError(f"{where}: {f}.range is only for unit 'normalized'")
            sign = _num(where, f"{f}.sign", j.get("sign", 1.0))
            if sign not in (1.0, -1.0):
                raise DescriptionError(f"{where}: {f}.sign must be 1 or -1, got {sign}")
            joints.append(JointMap(joint=j["joint"], state=j["state"], unit=unit, sign=sign,
                                   offset=_num(where, f"{f}.offset", j.get("offset", 0.0)), range=rng))
        dup = {m.joint for m in joints if sum(n.joint == m.joint for n in joints) > 1}
        if dup:
            raise DescriptionError(f"{where}: joints maps {sorted(dup)} more than once")
    gripper = None
    if data.get("gripper") is not None:
        g = data["gripper"]
        _only(where, "gripper", g, {"state", "open", "closed", "action", "action_open", "action_closed"})
        gripper = GripperMap(
            state=g.get("state"), action=g.get("action"),
            open=_num(where, "gripper.open", g.get("open", 1.0)), closed=_num(where, "gripper.closed", g.get("closed", 0.0)),
            action_open=None if g.get("action_open") is None else _num(where, "gripper.action_open", g["action_open"]),
            action_closed=None if g.get("action_closed") is None else _num(where, "gripper.action_closed", g["action_closed"]),
        )
        if gripper.open == gripper.closed:
            raise DescriptionError(f"{where}: gripper.open and gripper.closed must differ")
        if gripper.state is None and gripper.action is None:
            raise DescriptionError(f"{where}: gripper needs a state or an action entry name (or gripper: null)")
    target = TargetRule()
    if "target" in data:
        t = data["target"]
        if t is None:
            target = None
        else:
            _only(where, "target", t, {"rule", "close_at", "open_at"})
            target = TargetRule(rule=t.get("rule", "first-close"), close_at=_num(where, "target.close_at", t.get("close_at", 0.5)),
                                open_at=_num(where, "target.open_at", t.get("open_at", 0.5)))
            if target.rule not in TARGET_RULES:
                raise DescriptionError(f"{where}: target.rule {target.rule!r}: choose one of {', '.join(TARGET_RULES)} or null")
            if not 0 <= target.open_at <= target.close_at <= 1:
                raise DescriptionError(f"{where}: target needs 0 <= open_at <= close_at <= 1 (closedness), got "
                                       f"open_at {target.open_at}, close_at {target.close_at}")
    aliases = data.get("aliases", [])
    if not isinstance(aliases, list) or not all(isinstance(a, str) for a in aliases):
        raise DescriptionError(f"{where}: aliases must be a list of strings")
    return RobotDescription(
        name=data["name"], model=data["model"], ee_frame=data["ee_frame"], base_frame=data.get("base_frame"),
        tool_offset=offset, joints=joints, gripper=gripper, target=target, aliases=tuple(aliases),
        robosuite_gripper=data.get("robosuite_gripper"), source=where,
    )


def load_description(path: str | Path) -> RobotDescription:
    """Read and check a robot description JSON file (errors name the file and the field)."""
    path = Path(path)
    if not path.is_file():
        raise DescriptionError(f"robot description {path} does not exist (`modattn-data describe-robot` writes one)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DescriptionError(f"{path}: not valid JSON: {e}") from None
    return description_from_dict(data, str(path))
