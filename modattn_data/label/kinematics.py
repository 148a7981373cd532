"""Forward kinematics of the end-effector (grasp site) with Pinocchio, batched in numpy.

The arm model is read by Pinocchio from the robot's own description (robosuite's ``robot.xml`` for
the simulated robots, any URDF or MJCF for others). The end-effector point is a frame of that model
(``right_hand`` for robosuite arms) plus a constant tool offset in that frame: for robosuite robots
the gripper's ``grip_site`` relative to the mount body, read from the gripper's MJCF.

``ArmKinematics.fk`` evaluates a whole batch of joint vectors at once: it walks the kinematic chain
from the base to the end-effector frame with the model's joint placements and joint axes, as
``(N, 3, 3)`` numpy products. ``ArmKinematics.fk_pinocchio`` is the per-frame reference that calls
``pinocchio.forwardKinematics``; the tests check that both agree.
"""

from __future__ import annotations

import logging
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from modattn_data.errors import ModAttnError

logger = logging.getLogger(__name__)

DEFAULT_EE_FRAME = "right_hand"
GRIP_SITE = "grip_site"

# Pinocchio joint short names -> (kind, fixed axis or None for "unaligned" joints).
_REVOLUTE = {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0), "JointModelRZ": (0, 0, 1)}
_REVOLUTE_UNBOUNDED = {"JointModelRUBX": (1, 0, 0), "JointModelRUBY": (0, 1, 0), "JointModelRUBZ": (0, 0, 1)}
_PRISMATIC = {"JointModelPX": (1, 0, 0), "JointModelPY": (0, 1, 0), "JointModelPZ": (0, 0, 1)}


class KinematicsError(ModAttnError, ValueError):
    """The robot model cannot be built or does not match the dataset."""


def robosuite_assets_dir() -> Path:
    import robosuite

    return Path(robosuite.__file__).parent / "models" / "assets"


def robosuite_robot_xml(robosuite_name: str) -> Path:
    """Path of robosuite's ``robot.xml`` for a robot class name such as ``Panda`` or ``UR5e``."""
    from robosuite.models import robots as rs_robots

    cls = getattr(rs_robots, robosuite_name, None)
    if cls is None:
        raise KinematicsError(f"robosuite has no robot model {robosuite_name!r}")
    path = Path(cls().file)
    if not path.exists():
        raise KinematicsError(f"robosuite robot model file {path} does not exist")
    return path


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _element_transform(el: ET.Element) -> tuple[np.ndarray, np.ndarray]:
    for attr in ("euler", "axisangle", "xyaxes", "zaxis"):
        if attr in el.attrib:
            raise KinematicsError(
                f"gripper element {el.get('name')!r} uses '{attr}'; only pos/quat are supported"
            )
    pos = np.array([float(v) for v in el.get("pos", "0 0 0").split()], dtype=np.float64)
    quat = np.array([float(v) for v in el.get("quat", "1 0 0 0").split()], dtype=np.float64)
    return _quat_wxyz_to_matrix(quat), pos


def grip_site_offset(gripper_class: str, robosuite_robot: str | None = None) -> np.ndarray:
    """Position of the gripper's ``grip_site`` in the frame of the body it is mounted on (metres).

    Composes the body transforms of the gripper MJCF (robosuite ``models/grippers``) from its root
    body to the site. A robot's custom mount offset (robosuite ``gripper_mount_pos_offset`` /
    ``gripper_mount_quat_offset``, which replace the root body's pos/quat) is applied when
    ``robosuite_robot`` is given.
    """
    from robosuite.models import grippers as rs_grippers

    cls = getattr(rs_grippers, gripper_class, None)
    if cls is None:
        names = sorted(n for n in dir(rs_grippers) if n.endswith("Gripper") and n != "GripperModel")
        raise KinematicsError(f"unknown robosuite gripper {gripper_class!r}; known: {', '.join(names)}")
    gripper = cls()
    site_name = gripper.important_sites.get(GRIP_SITE) if hasattr(gripper, "important_sites") else None
    if site_name is None:
        raise KinematicsError(f"gripper {gripper_class} has no '{GRIP_SITE}' site")
    root_bodies = gripper.worldbody.findall("body")
    if not root_bodies:
        raise KinematicsError(f"gripper {gripper_class} has no body")
    mount_pos = mount_quat = None
    if robosuite_robot is not None:
        from robosuite.models import robots as rs_robots

        robot_model = getattr(rs_robots, robosuite_robot)()
        mount_pos = robot_model.gripper_mount_pos_offset.get("right")
        mount_quat = robot_model.gripper_mount_quat_offset.get("right")

    def search(el: ET.Element, path: list[ET.Element]) -> tuple[list[ET.Element], ET.Element] | None:
        for child in el:
            if child.tag == "site" and child.get("name") == site_name:
                return path, child
            if child.tag == "body":
                found = search(child, path + [child])
                if found is not None:
                    return found
        return None

    found = search(gripper.worldbody, [])
    if found is None:
        raise KinematicsError(f"site {site_name} not found in gripper {gripper_class}")
    path, site = found
    R, p = np.eye(3), np.zeros(3)
    for i, body in enumerate(path):
        Rb, pb = _element_transform(body)
        if i == 0 and body is root_bodies[0]:
            if mount_pos is not None:
                pb = np.asarray(mount_pos, dtype=np.float64)
            if mount_quat is not None:
                Rb = _quat_wxyz_to_matrix(np.asarray(mount_quat, dtype=np.float64))
        p = p + R @ pb
        R = R @ Rb
    ps = np.array([float(v) for v in site.get("pos", "0 0 0").split()], dtype=np.float64)
    return p + R @ ps


# -- reading robot models -----------------------------------------------------------------------
# MJCF sections that FK does not need and that reference files or names Pinocchio may not resolve.
_MJCF_DROP = ("asset", "actuator", "sensor", "tendon", "equality", "contact", "keyframe", "extension",
              "custom", "visual", "statistic")
_POSE_ATTRS = ("pos", "quat", "euler", "axisangle", "xyaxes", "zaxis")


def _inline_includes(root: ET.Element, here: Path, seen: tuple[Path, ...] = ()) -> None:
    """Replace every ``<include file=...>`` by the children of the included file's root (MuJoCo's rule)."""
    for parent in list(root.iter()):
        for i, child in enumerate(list(parent)):
            if child.tag != "include":
                continue
            target = (here / child.get("file", "")).resolve()
            if not target.is_file():
                raise KinematicsError(f"{here}: <include file={child.get('file')!r}> not found ({target}); "
                                      "give the robot's own model file instead of the scene")
            if target in seen:
                raise KinematicsError(f"{target} includes itself")
            sub = ET.parse(target).getroot()
            _inline_includes(sub, target.parent, seen + (target,))
            idx = list(parent).index(child)
            parent.remove(child)
            for k, el in enumerate(list(sub)):
                parent.insert(idx + k, el)


def _find_body(root: ET.Element, name: str) -> tuple[ET.Element, list[ET.Element]] | None:
    """The body (or the body holding the site) named ``name`` and its ancestors from worldbody down."""
    def walk(el: ET.Element, path: list[ET.Element]):
        for child in el:
            if child.tag == "body":
                if child.get("name") == name:
                    return child, path
                found = walk(child, path + [child])
                if found is not None:
                    return found
            elif child.tag == "site" and child.get("name") == name and el.tag == "body":
                return el, path[:-1] if path else []
        return None

    wb = root.find("worldbody")
    return walk(wb, []) if wb is not None else None


def prepare_mjcf(path: Path, base_frame: str | None = None, ee_frame: str | None = None) -> str:
    """MJCF text that Pinocchio's parser reads, for FK only, from a robot or scene file.

    * ``<include>`` files are inlined (a scene that includes the robot);
    * several top-level ``<default>`` blocks (which MuJoCo accepts, Pinocchio does not) are merged;
    * geoms, assets (meshes, textures), actuators, sensors, ... are removed: FK needs bodies, joints
      and sites only, so missing, ``package://`` or relative mesh files do not matter;
    * only the arm's subtree is kept: the body ``base_frame``, else the top-level body that holds
      ``ee_frame``; it becomes the root, at the identity (so FK is in that body's frame), and a free
      joint of that body (a movable base) is dropped. Other bodies (table, objects with free joints)
      are removed.
    """
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise KinematicsError(f"{path} is not valid XML: {e}") from None
    if root.tag != "mujoco":
        raise KinematicsError(f"{path}: the root element is <{root.tag}>, not <mujoco>; a .xml model must be MJCF")
    _inline_includes(root, path.parent)
    for tag in _MJCF_DROP:
        for el in root.findall(tag):
            root.remove(el)
    defaults = root.findall("default")
    for extra in defaults[1:]:
        for child in list(extra):
            defaults[0].append(child)
        root.remove(extra)
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in ("geom", "light", "camera") and parent.tag != "default":
                parent.remove(child)
    for comp in root.findall("compiler"):
        for attr in ("meshdir", "texturedir", "assetdir"):
            comp.attrib.pop(attr, None)
    wb = root.find("worldbody")
    if wb is None:
        raise KinematicsError(f"{path} has no <worldbody>")
    pick = base_frame or ee_frame
    if pick is not None:
        found = _find_body(root, pick)
        if found is None:
            bodies = [b.get("name") for b in wb.iter("body") if b.get("name")]
            field = "base_frame" if base_frame else "ee_frame"
            raise KinematicsError(f"{path} has no body or site {pick!r} ({field}); bodies: {', '.join(bodies)}")
        body, ancestors = found
        if base_frame is None:  # the top-level body holding the EE
            body = ancestors[0] if ancestors else body
            ancestors = []
        childclass = next((a.get("childclass") for a in reversed(ancestors) if a.get("childclass")), None)
        if childclass and not body.get("childclass"):
            body.set("childclass", childclass)
        for attr in _POSE_ATTRS:
            body.attrib.pop(attr, None)
        for j in list(body):
            if j.tag == "freejoint" or (j.tag == "joint" and j.get("type") == "free"):
                body.remove(j)
        for child in list(wb):
            wb.remove(child)
        wb.append(body)
    return ET.tostring(root, encoding="unicode")


def load_model(path: str | Path, base_frame: str | None = None, ee_frame: str | None = None) -> pin.Model:
    """A Pinocchio model of the arm from a URDF (``.urdf``) or MJCF (``.xml``) file.

    URDF: read as is (Pinocchio does not open meshes for the kinematic model). MJCF: through
    :func:`prepare_mjcf`. Errors say what to change."""
    import tempfile

    path = Path(path)
    if not path.is_file():
        raise KinematicsError(f"robot model file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix not in (".urdf", ".xml"):
        raise KinematicsError(f"{path}: expected a .urdf or an MJCF .xml robot description")
    try:
        if suffix == ".urdf":
            return pin.buildModelFromUrdf(str(path))
        text = prepare_mjcf(path, base_frame=base_frame, ee_frame=ee_frame)
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d) / path.name
            tmp.write_text(text)
            return pin.buildModelFromMJCF(str(tmp))
    except KinematicsError:
        raise
    except Exception as e:  # pinocchio raises RuntimeError / ValueError with its own message
        raise KinematicsError(f"Pinocchio cannot read {path}: {e}; if it is a scene, give the arm's base body "
                              "(base_frame) or the robot's own model file") from e


@dataclass
class _JointStep:
    parent: int  # index into the chain (-1 = base)
    R: np.ndarray  # placement rotation in the parent joint frame
    p: np.ndarray  # placement translation
    kind: str  # "revolute" | "prismatic"
    axis: np.ndarray  # unit axis in the joint frame
    q_col: int  # column of the joint value in the model's joint list


@dataclass
class ArmKinematics:
    """An arm's Pinocchio model, its end-effector frame and a tool offset in that frame."""

    model: pin.Model
    ee_frame: str
    tool_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = ""
    gripper: str | None = None
    base_frame: str | None = None  # frame the EE is expressed in (None: the model's root frame)

    def __post_init__(self) -> None:
        self.tool_offset = np.asarray(self.tool_offset, dtype=np.float64).reshape(3)
        self._frame_id = self._find_frame(self.ee_frame)
        # only the joints between the root and the EE frame drive the EE (a gripper's finger joints do not)
        self._joint_ids = list(self.model.supports[self.model.frames[self._frame_id].parentJoint])[1:]
        self._base_inv = self._base_transform()
        for jid in self._joint_ids:
            j = self.model.joints[jid]
            if j.shortname() not in {**_REVOLUTE, **_REVOLUTE_UNBOUNDED, **_PRISMATIC} and j.shortname() not in (
                "JointModelRevoluteUnaligned",
                "JointModelPrismaticUnaligned",
                "JointModelRevoluteUnboundedUnaligned",
            ):
                raise KinematicsError(
                    f"joint {self.model.names[jid]} has type {j.shortname()}; only 1-dof revolute and "
                    "prismatic joints are supported (a floating or planar base is not an arm)"
                )
        self._chain = self._build_chain()

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def from_file(
        cls, path: str | Path, ee_frame: str = DEFAULT_EE_FRAME, tool_offset=(0.0, 0.0, 0.0), gripper=None,
        base_frame: str | None = None,
    ) -> ArmKinematics:
        """Build from a URDF or MJCF file (see :func:`load_model` for the variants it accepts).

        ``base_frame``: the body / link whose frame the labels are in (default: the model's root, for
        an MJCF the top-level body that holds ``ee_frame``)."""
        model = load_model(path, base_frame=base_frame, ee_frame=ee_frame)
        return cls(model=model, ee_frame=ee_frame, tool_offset=np.asarray(tool_offset), source=str(path), gripper=gripper,
                   base_frame=base_frame)

    @classmethod
    def for_robosuite(cls, robosuite_name: str, gripper: str | None = None) -> ArmKinematics:
        """robosuite robot (e.g. ``Panda``) with its grasp site as the end-effector point.

        ``gripper`` is a robosuite gripper class name; default: the robot's default gripper.
        """
        from robosuite.models import robots as rs_robots

        robot_cls = getattr(rs_robots, robosuite_name, None)
        if robot_cls is None:
            raise KinematicsError(f"robosuite has no robot model {robosuite_name!r}")
        if gripper is None:
            gripper = robot_cls().default_gripper["right"]
        offset = grip_site_offset(gripper, robosuite_name)
        arm = cls.from_file(robosuite_robot_xml(robosuite_name), DEFAULT_EE_FRAME, offset, gripper=gripper)
        logger.info("%s: EE = frame %s + %s grip_site offset %s", robosuite_name, DEFAULT_EE_FRAME, gripper, offset)
        return arm

    def _base_transform(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(R, p) of the root frame in the base frame, for a base frame fixed to the model's root."""
        if not self.base_frame:
            return None
        root_names = {self.model.frames[0].name}
        ids = [i for i, f in enumerate(self.model.frames) if f.name == self.base_frame]
        if not ids:
            if self.base_frame in root_names:
                return None
            names = [f.name for f in self.model.frames if f.type in (pin.BODY, pin.FIXED_JOINT)]
            raise KinematicsError(f"the robot model has no base frame {self.base_frame!r} (description field "
                                  f"base_frame); frames: {', '.join(names)}")
        f = self.model.frames[ids[0]]
        if f.parentJoint != 0:
            raise KinematicsError(f"base_frame {self.base_frame!r} moves with joint {self.model.names[f.parentJoint]}; "
                                  "the base frame must be fixed to the model's root")
        R, p = np.array(f.placement.rotation), np.array(f.placement.translation)
        return R.T, -R.T @ p

    def _find_frame(self, name: str) -> int:
        ids = [i for i, f in enumerate(self.model.frames) if f.name == name]
        if not ids:
            names = [f.name for f in self.model.frames if f.type in (pin.BODY, pin.OP_FRAME, pin.FIXED_JOINT)]
            raise KinematicsError(
                f"the robot model has no frame {name!r}; pass --ee-frame with one of: {', '.join(names)}"
            )
        body = [i for i in ids if self.model.frames[i].type == pin.BODY]
        return body[0] if body else ids[0]

    def _build_chain(self) -> list[_JointStep]:
        frame = self.model.frames[self._frame_id]
        support = list(self.model.supports[frame.parentJoint])[1:]  # joints from the base, 0 = universe
        index = {jid: k for k, jid in enumerate(support)}
        chain = []
        for jid in support:
            j = self.model.joints[jid]
            short = j.shortname()
            placement = self.model.jointPlacements[jid]
            if short in _REVOLUTE or short in _REVOLUTE_UNBOUNDED:
                kind, axis = "revolute", np.array({**_REVOLUTE, **_REVOLUTE_UNBOUNDED}[short], dtype=np.float64)
            elif short in _PRISMATIC:
                kind, axis = "prismatic", np.array(_PRISMATIC[short], dtype=np.float64)
            else:
                kind = "revolute" if "Revolute" in short else "prismatic"
                axis = np.asarray(j.extract().axis, dtype=np.float64)
                axis = axis / np.linalg.norm(axis)
            chain.append(
                _JointStep(
                    parent=index.get(self.model.parents[jid], -1),
                    R=np.array(placement.rotation),
                    p=np.array(placement.translation),
                    kind=kind,
                    axis=axis,
                    q_col=self._joint_ids.index(jid),
                )
            )
        return chain

    # -- names -----------------------------------------------------------------------------------
    @property
    def joint_names(self) -> list[str]:
        return [self.model.names[j] for j in self._joint_ids]

    @property
    def joint_limits(self) -> np.ndarray:
        """(n_joints, 2) lower / upper position limits of the EE chain's joints (radians or metres);
        ±inf where the model sets none (unbounded joints, or a URDF ``continuous`` joint)."""
        out = np.full((len(self._joint_ids), 2), [-np.inf, np.inf])
        for k, jid in enumerate(self._joint_ids):
            j = self.model.joints[jid]
            if j.nq != 1:
                continue
            lo, hi = float(self.model.lowerPositionLimit[j.idx_q]), float(self.model.upperPositionLimit[j.idx_q])
            if np.isfinite(lo) and np.isfinite(hi) and abs(lo) < 1e6 and abs(hi) < 1e6 and hi > lo:
                out[k] = (lo, hi)
        return out

    def state_columns(self, state_names: list[str]) -> np.ndarray:
        """Column of each model joint in ``observation.state``, matched by name.

        Names match exactly, or after dropping a robosuite instance prefix (``robot0_joint1``).
        """
        stripped = [re.sub(r"^robot\d+_", "", n) for n in state_names]
        cols = []
        missing = []
        for name in self.joint_names:
            if name in state_names:
                cols.append(state_names.index(name))
            elif name in stripped:
                cols.append(stripped.index(name))
            else:
                missing.append(name)
        if missing:
            raise KinematicsError(
                f"the robot model's joints {missing} are not in observation.state; model joints: "
                f"{self.joint_names}; observation.state names: {list(state_names)}. Pass the robot's own "
                "model (--robot or --urdf) whose joint names match the dataset"
            )
        return np.asarray(cols, dtype=np.int64)

    # -- kinematics ------------------------------------------------------------------------------
    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector points (N, 3) in the model's base frame for joint values q (N, n_joints).

        Rows with a non-finite joint value give NaN.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(self._joint_ids):
            raise KinematicsError(f"expected joint values of shape (N, {len(self._joint_ids)}), got {q.shape}")
        n = q.shape[0]
        Rs: list[np.ndarray] = []
        ps: list[np.ndarray] = []
        for step in self._chain:
            if step.parent < 0:
                R_par = np.broadcast_to(np.eye(3), (n, 3, 3))
                p_par = np.zeros((n, 3))
            else:
                R_par, p_par = Rs[step.parent], ps[step.parent]
            R_pl = R_par @ step.R  # (n,3,3)
            p_j = p_par + R_par @ step.p
            theta = q[:, step.q_col]
            if step.kind == "revolute":
                a = step.axis
                K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
                c, s = np.cos(theta), np.sin(theta)
                Rm = (
                    c[:, None, None] * np.eye(3)
                    + s[:, None, None] * K
                    + (1 - c)[:, None, None] * np.outer(a, a)
                )
                R_j = R_pl @ Rm
            else:
                R_j = R_pl
                p_j = p_j + (R_pl @ step.axis) * theta[:, None]
            Rs.append(R_j)
            ps.append(p_j)
        frame = self.model.frames[self._frame_id]
        local = np.array(frame.placement.rotation) @ self.tool_offset + np.array(frame.placement.translation)
        if not self._chain:
            out = np.broadcast_to(local, (n, 3)).copy()
        else:
            out = ps[-1] + Rs[-1] @ local
        if self._base_inv is not None:
            out = out @ self._base_inv[0].T + self._base_inv[1]
        out[~np.isfinite(q).all(axis=1)] = np.nan
        return out

    def fk_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """Per-frame reference with ``pinocchio.forwardKinematics`` (slow; for tests)."""
        q = np.asarray(q, dtype=np.float64)
        data = self.model.createData()
        out = np.full((q.shape[0], 3), np.nan)
        for i, qi in enumerate(q):
            if not np.isfinite(qi).all():
                continue
            cfg = pin.neutral(self.model)
            for jid, val in zip(self._joint_ids, qi):
                j = self.model.joints[jid]
                if j.nq == 1:
                    cfg[j.idx_q] = val
                else:  # unbounded revolute: (cos, sin)
                    cfg[j.idx_q : j.idx_q + 2] = (np.cos(val), np.sin(val))
            pin.forwardKinematics(self.model, data, cfg)
            pin.updateFramePlacement(self.model, data, self._frame_id)
            M = data.oMf[self._frame_id]
            out[i] = M.translation + M.rotation @ self.tool_offset
            if self._base_inv is not None:
                out[i] = self._base_inv[0] @ out[i] + self._base_inv[1]
        return out
