"""The simulated scene: a table with the paper's six objects in front of one robot arm.

`ModAttnTableEnv` is a robosuite `ManipulationEnv`: robosuite builds the robot, gripper and
controller; this class adds the arena, the objects, a fixed workspace camera and a seeded layout.
The arm is driven by robosuite's operational-space controller with *absolute* end-effector pose
goals in the robot base frame (`OSC_POSE`, `input_type="absolute"`, `input_ref_frame="base"`).

Use `make_env(robot, ...)` rather than the class directly: it sets the image convention, the
controller and sane defaults.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import robosuite
import robosuite.macros as macros
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.robots.manipulators import Sawyer
from robosuite.models.tasks import ManipulationTask
from robosuite.robots import register_robot_class
from robosuite.utils import transform_utils as T

from modattn_data.contract import CAMERA_VIEWS as CAMERA_VIEW_NAMES
from modattn_data.contract import CONTROL_FREQ, DEFAULT_CAMERA_VIEW, RENDER_SAMPLES
from modattn_data.contract import DEFAULT_CAMERA as WORKSPACE_CAMERA
from modattn_data.sim.objects import OBJECT_NAMES, make_objects
from modattn_data.sim.robots import supported_robot

logger = logging.getLogger(__name__)

# Images upright, and robosuite's camera utilities project onto them correctly (see design.md).
macros.IMAGE_CONVENTION = "opencv"

TABLE_SIZE = (0.8, 1.2, 0.05)
TABLE_TOP_Z = 0.8
# Where objects may be placed, in table coordinates (x towards the camera, y to the left).
PLACEMENT_X = (-0.17, 0.10)
PLACEMENT_Y = (-0.24, 0.24)
MIN_GAP = 0.035  # free space between two objects' footprints, metres


@dataclass(frozen=True)
class CameraView:
    """A pose of the workspace camera: where it is, the point it looks at (world frame, metres) and
    its vertical field of view (degrees)."""

    pos: tuple[float, float, float]
    lookat: tuple[float, float, float]
    fovy: float


# The workspace camera's views (`--camera-view`). "framed" (the default): in front of the table,
# looking back at the robot and steeply down on the workspace. It frames the work: at 128 px the
# placement region spans about 77% of the image width (rows 45-95), every expert's grip-site path
# stays inside the image, and the red cube is 9-14 px wide (`benchmarks/camera_framing.py`).
# "wide": the view the scene had before, farther back and lower with a wider field of view: at 128 px
# the placement region spans 53% of the image width (rows 62-86) and the red cube is 3-9 px wide
# (`benchmarks/camera_framing.py --camera-view wide`); kept to measure what the framing is worth.
CAMERA_VIEWS: dict[str, CameraView] = {
    "framed": CameraView(pos=(0.30, 0.0, 1.75), lookat=(-0.04, 0.0, 0.86), fovy=36.0),
    "wide": CameraView(pos=(0.75, 0.0, 1.55), lookat=(-0.12, 0.0, 0.82), fovy=50.0),
}
assert tuple(CAMERA_VIEWS) == CAMERA_VIEW_NAMES
# Multisample anti-aliasing of camera images. MuJoCo's default is 4; without a GPU, Mesa's llvmpipe
# then spends most of a frame on the 4 samples per pixel and spreads it over every core, so one
# recording process fills the machine. 0 renders a 224 px frame ~1.8x faster on one core
# (`benchmarks/render_threads.py`) at a mean image change of about 1/255.
DEFAULT_RENDER_SAMPLES = 0
FLOOR_REFLECTANCE = 0.0  # robosuite's arena floor has 0.01; see _drop_floor_reflection


@dataclass
class ObjectPlacement:
    name: str
    x: float  # world frame
    y: float
    yaw: float


def look_at_quat(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from `pos` at `target` (camera looks along -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    z_axis = -forward
    x_axis = np.cross(np.asarray(up, float), z_axis)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    rot = np.stack([x_axis, y_axis, z_axis], axis=1)
    return T.convert_quat(T.mat2quat(rot), to="wxyz")


def _set_render_samples(task: ManipulationTask, samples: int) -> None:
    """Multisample anti-aliasing of the offscreen camera images (MuJoCo's `visual/quality offsamples`)."""
    visual = task.root.find("visual")
    if visual is None:
        visual = ET.SubElement(task.root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", str(samples))


def _drop_floor_reflection(arena: TableArena) -> None:
    """Turn off the floor's 1% reflectance.

    MuJoCo draws a reflective plane by rendering the whole scene a second time, mirrored. For the
    floor's 0.01 reflectance that costs a second pass of software rendering on every frame (with
    4 samples on one llvmpipe thread, `benchmarks/render_threads.py` gave 57.8 ms per 224 px frame
    with the reflection and 35.6 ms without) for a barely visible effect.
    """
    for material in arena.asset.iter("material"):
        if material.get("name") == "floorplane":
            material.set("reflectance", str(FLOOR_REFLECTANCE))


def _shell_inertia_for_visual_meshes(model) -> int:
    """Give the meshes that only visual geoms use (no contacts) MuJoCo's shell inertia.

    MuJoCo 3.8 refuses to compile a mesh whose enclosed volume is too small to carry inertia
    ("mesh volume is too small: robot0_head_1. Try setting inertia to shell"); robosuite 1.5.1's
    Sawyer has such meshes among its visual geoms. Their bodies have explicit inertials, so the
    setting changes no dynamics. Returns the number of meshes changed."""
    visual, colliding = set(), set()
    for geom in model.worldbody.iter("geom"):
        mesh = geom.get("mesh")
        if mesh is None:
            continue
        if geom.get("contype") == "0" and geom.get("conaffinity") == "0":
            visual.add(mesh)
        else:
            colliding.add(mesh)
    n = 0
    for mesh in model.asset.iter("mesh"):
        if mesh.get("name") in visual - colliding:
            mesh.set("inertia", "shell")
            n += 1
    return n


@register_robot_class("FixedBaseRobot")
class SawyerShellInertia(Sawyer):
    """robosuite's Sawyer model, with the visual meshes' inertia set to shells so that MuJoCo 3.8
    compiles it (see `_shell_inertia_for_visual_meshes`). Registered with robosuite's own
    robot-registration API under this class name; `make_env("sawyer")` builds it."""

    def __init__(self, idn=0):
        super().__init__(idn=idn)
        _shell_inertia_for_visual_meshes(self)


def _exclude_static_link_contacts(robot_model, task: ManipulationTask) -> int:
    """Exclude contacts between the robot's jointless (static) links and their moving children.

    MuJoCo filters parent-child contacts, except where the parent is fused into the world body:
    the robot's fixed base links are, so robosuite 1.5.1's Sawyer collides its first link
    (`link0_collision`) with its own base cylinder (`base_col`) and joint 1 cannot turn. On the
    other arms the excluded pair never touches. Returns the number of pairs excluded."""
    n = 0
    for body in robot_model.worldbody.iter("body"):
        if body.find("joint") is not None or body.find("freejoint") is not None:
            continue
        if not any(g.get("contype") != "0" or g.get("conaffinity") != "0" for g in body.findall("geom")):
            continue
        for child in body.findall("body"):
            if child.find("joint") is not None:
                exclude = ET.SubElement(task.contact, "exclude")
                exclude.set("body1", body.get("name"))
                exclude.set("body2", child.get("name"))
                n += 1
    return n


def _controller_frame_on_base(robot_model) -> None:
    """Put the arm controller's reference site (`<prefix>right_center`) on the robot's base body.

    robosuite's OSC reads "base frame" goals in the frame of that site. In robosuite 1.5.1's IIWA
    model it sits on `link_1`, 15 cm above the base and turning with joint 1, so base-frame goals
    (the recorded actions, the labels' FK frame) land 15 cm off and rotated by the first joint.
    On every other arm here the site already coincides with the base body; this is a no-op there.
    """
    name = f"{robot_model.naming_prefix}right_center"
    root = robot_model.root_body
    for body in robot_model.worldbody.iter("body"):
        for site in body.findall("site"):
            if site.get("name") == name and body.get("name") != root:
                body.remove(site)
                site.set("pos", "0 0 0")
                site.attrib.pop("quat", None)
                base = next(b for b in robot_model.worldbody.iter("body") if b.get("name") == root)
                base.append(site)
                logger.debug("moved %s from %s to the base body %s", name, body.get("name"), root)
                return


class ModAttnTableEnv(ManipulationEnv):
    """Table-top scene with six objects; the layout is drawn from `self.layout_rng`."""

    def __init__(self, robots, camera_names=(WORKSPACE_CAMERA,), camera_size: int = 224,
                 render_samples: int = DEFAULT_RENDER_SAMPLES, camera_view: str = DEFAULT_CAMERA_VIEW, **kwargs):
        if render_samples not in RENDER_SAMPLES:
            raise ValueError(f"render_samples must be one of {RENDER_SAMPLES}, got {render_samples}")
        if camera_view not in CAMERA_VIEWS:
            raise ValueError(f"camera_view must be one of {', '.join(CAMERA_VIEWS)}, got {camera_view!r}")
        self.render_samples = render_samples
        self.camera_view = camera_view
        self.objects = make_objects()
        self.layout_rng = np.random.default_rng(0)
        self.layout: list[ObjectPlacement] = []
        self._object_geom_cache: dict[str, tuple[np.ndarray, float, float]] = {}
        kwargs.setdefault("control_freq", CONTROL_FREQ)
        kwargs.setdefault("horizon", 10_000)
        kwargs.setdefault("ignore_done", True)
        kwargs.setdefault("hard_reset", False)
        kwargs.setdefault("has_renderer", False)
        kwargs.setdefault("use_camera_obs", bool(camera_names))
        kwargs.setdefault("has_offscreen_renderer", bool(camera_names) or bool(kwargs.get("camera_segmentations")))
        super().__init__(
            robots=robots,
            camera_names=list(camera_names) if camera_names else [WORKSPACE_CAMERA],
            camera_heights=camera_size,
            camera_widths=camera_size,
            **kwargs,
        )

    # -- model ------------------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        robot_model = self.robots[0].robot_model
        _controller_frame_on_base(robot_model)
        robot_model.set_base_xpos(robot_model.base_xpos_offset["table"](TABLE_SIZE[0]))
        arena = TableArena(
            table_full_size=TABLE_SIZE, table_friction=(0.5, 5e-3, 1e-4), table_offset=(0, 0, TABLE_TOP_Z)
        )
        arena.set_origin([0, 0, 0])
        _drop_floor_reflection(arena)
        view = CAMERA_VIEWS[self.camera_view]
        arena.set_camera(
            camera_name=WORKSPACE_CAMERA,
            pos=np.array(view.pos),
            quat=look_at_quat(np.array(view.pos), np.array(view.lookat)),
            camera_attribs={"fovy": str(view.fovy)},
        )
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot_model],
            mujoco_objects=list(self.objects.values()),
        )
        _set_render_samples(self.model, self.render_samples)
        _exclude_static_link_contacts(robot_model, self.model)

    def _setup_references(self):
        super()._setup_references()
        self.object_body_ids = np.array(
            [self.sim.model.body_name2id(self.objects[n].root_body) for n in OBJECT_NAMES]
        )
        self.base_body_id = self.sim.model.body_name2id(self.robots[0].robot_model.root_body)

    def _reset_internal(self):
        super()._reset_internal()
        self.layout = self._sample_layout()
        for p in self.layout:
            obj = self.objects[p.name]
            z = TABLE_TOP_Z + self.object_bottom_offset(p.name) + 0.001
            quat = T.convert_quat(T.axisangle2quat(np.array([0.0, 0.0, p.yaw])), to="wxyz")
            self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([[p.x, p.y, z], quat]))

    def _sample_layout(self) -> list[ObjectPlacement]:
        rng = self.layout_rng
        # Objects that would reach up into the open gripper at the arm's start pose keep clear of it.
        self.sim.forward()
        ee = self.grip_site_pos_world()
        ee_clear = 0.1  # open-finger reach around the grip site, metres

        def blocks_gripper(name: str, x: float, y: float) -> bool:
            tall = TABLE_TOP_Z + self.object_height(name) > ee[2] - 0.05
            return tall and np.hypot(x - ee[0], y - ee[1]) < ee_clear + self.footprint_radius(name)

        for _attempt in range(1000):
            placed: list[ObjectPlacement] = []
            for name in OBJECT_NAMES:
                r = self.footprint_radius(name)
                for _ in range(200):
                    x = rng.uniform(PLACEMENT_X[0] + r, PLACEMENT_X[1] - r)
                    y = rng.uniform(PLACEMENT_Y[0] + r, PLACEMENT_Y[1] - r)
                    if not blocks_gripper(name, x, y) and all(
                        np.hypot(x - q.x, y - q.y) > r + self.footprint_radius(q.name) + MIN_GAP for q in placed
                    ):
                        placed.append(ObjectPlacement(name, float(x), float(y), float(rng.uniform(-np.pi, np.pi))))
                        break
                else:
                    break
            if len(placed) == len(OBJECT_NAMES):
                return placed
        raise RuntimeError("could not place the six objects without overlap; widen PLACEMENT_X/Y")

    def footprint_radius(self, name: str) -> float:
        """Radius of the object's footprint on the table, from its compiled collision geometry."""
        return float(np.hypot(*self.object_half_extents(name)[:2]))

    def object_half_extents(self, name: str) -> np.ndarray:
        """Half extents (x, y, z) of the object's bounding box in its own body frame."""
        return self._object_geometry()[name][0]

    def object_bottom_offset(self, name: str) -> float:
        """Height of the body origin above the object's lowest point when upright."""
        return float(self._object_geometry()[name][1])

    def object_height(self, name: str) -> float:
        """Height of the upright object, bottom to top."""
        return float(self._object_geometry()[name][2])

    def _object_geometry(self) -> dict[str, tuple[np.ndarray, float, float]]:
        if self._object_geom_cache:
            return self._object_geom_cache
        m, d = self.sim.model, self.sim.data
        self.sim.forward()
        for name, body in zip(OBJECT_NAMES, self.object_body_ids):
            lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
            rot_b = np.array(d.body_xmat[body]).reshape(3, 3)
            for g in range(m.ngeom):
                root = m.geom_bodyid[g]
                while root not in (body, 0):
                    root = m.body_parentid[root]
                if root != body or m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                    continue
                center, half = np.array(m.geom_aabb[g][:3]), np.array(m.geom_aabb[g][3:])
                rot_g = rot_b.T @ np.array(d.geom_xmat[g]).reshape(3, 3)
                pos_g = rot_b.T @ (np.array(d.geom_xpos[g]) - np.array(d.body_xpos[body]))
                c = pos_g + rot_g @ center
                h = np.abs(rot_g) @ half
                lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
            half_ext = np.maximum(np.abs(lo), np.abs(hi))
            self._object_geom_cache[name] = (half_ext, float(-lo[2]), float(hi[2] - lo[2]))
        return self._object_geom_cache

    def reward(self, action=None):
        return 0.0

    # -- state in the robot base frame ------------------------------------------------------------
    @property
    def base_pose(self) -> np.ndarray:
        """4x4 pose of the robot base in the world."""
        return T.make_pose(
            np.array(self.sim.data.body_xpos[self.base_body_id]),
            np.array(self.sim.data.body_xmat[self.base_body_id]).reshape(3, 3),
        )

    def world_to_base(self, points: np.ndarray) -> np.ndarray:
        pose = self.base_pose
        pts = np.asarray(points, float)
        return (pts - pose[:3, 3]) @ pose[:3, :3]

    def base_to_world(self, points: np.ndarray) -> np.ndarray:
        pose = self.base_pose
        return np.asarray(points, float) @ pose[:3, :3].T + pose[:3, 3]

    def grip_site_pos_world(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robots[0].eef_site_id["right"]])

    def grip_site_mat_world(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.robots[0].eef_site_id["right"]]).reshape(3, 3)

    def object_pos_world(self) -> np.ndarray:
        """(n_objects, 3) body positions, OBJECT_NAMES order."""
        return np.array(self.sim.data.body_xpos[self.object_body_ids])

    def object_quat_world(self) -> np.ndarray:
        """(n_objects, 4) body quaternions (w, x, y, z)."""
        return np.array(self.sim.data.body_xquat[self.object_body_ids])

    def object_bottom_z(self, name: str) -> float:
        i = OBJECT_NAMES.index(name)
        return float(self.object_pos_world()[i, 2] - self.object_bottom_offset(name))

    def is_grasping(self, name: str) -> bool:
        return bool(self._check_grasp(gripper=self.robots[0].gripper, object_geoms=self.objects[name]))

    def gripper_touches(self, name: str) -> bool:
        return bool(self.check_contact(self.robots[0].gripper, self.objects[name]))

    def arm_joint_names(self) -> list[str]:
        """Arm joint names as in the robot's robosuite robot.xml (without the robot0_ prefix)."""
        prefix = self.robots[0].robot_model.naming_prefix
        return [j[len(prefix):] if j.startswith(prefix) else j for j in self.robots[0].robot_joints]

    def arm_qpos(self) -> np.ndarray:
        return np.array(self.sim.data.qpos[self.robots[0]._ref_joint_pos_indexes])

    def gripper_opening(self) -> float:
        """Gripper opening normalised to [0, 1] (1 = fully open) from the finger joint positions."""
        robot = self.robots[0]
        idx = robot._ref_gripper_joint_pos_indexes["right"]
        q = np.array(self.sim.data.qpos[idx])
        jids = [self.sim.model.joint_name2id(n) for n in robot.gripper["right"].joints]
        lo = self.sim.model.jnt_range[jids, 0]
        hi = self.sim.model.jnt_range[jids, 1]
        init = np.array(robot.gripper["right"].init_qpos)
        # Joints whose open position is at the upper limit close towards the lower one and vice versa.
        open_pos = np.where(np.abs(init - hi) < np.abs(init - lo), hi, lo)
        closed_pos = np.where(open_pos == hi, lo, hi)
        frac = (q - closed_pos) / np.where(open_pos != closed_pos, open_pos - closed_pos, 1.0)
        return float(np.clip(np.mean(frac), 0.0, 1.0))


def osc_absolute_controller_config(robosuite_name: str) -> dict:
    """robosuite's default controller for the robot, switched to absolute base-frame pose goals."""
    cfg = load_composite_controller_config(controller="BASIC", robot=robosuite_name)
    # A single fixed-base arm: drop the composite config's parts it does not have (left, torso, head,
    # base, legs), which robosuite would otherwise warn about one by one.
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}
    arm = cfg["body_parts"]["right"]
    arm.update(
        type="OSC_POSE",
        input_type="absolute",
        input_ref_frame="base",
        kp=600,
        damping_ratio=1,
        uncouple_pos_ori=True,
        interpolation=None,
    )
    arm["gripper"] = {"type": "GRIP"}
    return cfg


def make_env(
    robot: str,
    camera_size: int = 224,
    cameras: tuple[str, ...] = (WORKSPACE_CAMERA,),
    render_samples: int = DEFAULT_RENDER_SAMPLES,
    camera_view: str = DEFAULT_CAMERA_VIEW,
    **kwargs,
) -> ModAttnTableEnv:
    """Build the scene for a robot given by its short name (see `modattn_data.sim.robots.ROBOTS`),
    with the workspace camera in the pose `camera_view` (a key of `CAMERA_VIEWS`)."""
    info = supported_robot(robot)
    if camera_size < 16 or camera_size > 2048:
        raise ValueError(f"camera size must be between 16 and 2048 pixels, got {camera_size}")
    kwargs.setdefault("controller_configs", osc_absolute_controller_config(info.robosuite_name))
    kwargs.setdefault("gripper_types", info.gripper)
    env = ModAttnTableEnv(
        robots=info.scene_robot or info.robosuite_name,
        camera_names=tuple(cameras),
        camera_size=camera_size,
        render_samples=render_samples,
        camera_view=camera_view,
        **kwargs,
    )
    logger.debug("built %s scene (robosuite %s)", info.robosuite_name, robosuite.__version__)
    return env
