"""Reactive scripted experts: at every control step, the next goal from the current simulator state.

An expert is a *phase machine* over the simulator state. At every control step `goal()` reads the
scene (the target's pose, the grip site's pose and speed, the finger-pad gap, contacts, the grasp),
decides which phase the task is in from conditions on that state alone, and emits the next absolute
grip-site goal `[x, y, z, roll, pitch, yaw, gripper]` in the robot base frame (gripper -1 open …
+1 closed) — what robosuite's OSC controller receives and what the recorder stores as `action`.
The roll lies in [0, 2pi) and the yaw in `action_yaw_range(env)` (within pi of the home yaw), so
that neither jumps by 2pi along a demonstration.
Nothing is replayed: from any state the arm can be in (including one a policy led it to) the
expert gives the right next goal, and when the target moved or slipped the targets move with it
(the grasp yaw is re-chosen from the target's current pose and its neighbours at every step).

Bounded speed. A phase has a *target* pose and a speed v. The goal is the current grip-site
position moved towards the target by at most ``v * LEAD_TIME`` (and the yaw by at most
``YAW_LEAD``): the OSC (kp 600, critically damped) then moves the arm at about v, and once the
target is within that lead the goal *is* the target. The recorded goals are as smooth as the arm's
own path — never a jump to a distant target. The gripper always points straight down; its yaw is
chosen so that the fingers close across the target's narrow side (boxes, the loaf; any yaw for the
round ones) with room to the neighbouring objects (`SAFE_CLEARANCE`): of those yaws the one the
fingers reach with the smallest turn (the most room when none has enough), and of ``yaw + k*pi``
the one nearest the arm's home yaw.

Phases and their transitions: conditions on the state, checked in this order at every step (the
phase names are what `phase` and `plan.info["phases"]` report).

Pick (``PickExpert``; also the grasp of put-down). "Held": both finger pads touch the target, or
the fingers are closed on its width and some gripper geom touches it; "firm": held, and the fingers
have stopped closing or the target is already off the table.

* ``lift`` / ``hold`` — firm: raise straight up until the target's lowest point is `lift_height`
  above the table, then hold it there.
* ``close`` — grasped, or the grip site at the grasp point (8 mm vertically, 1 cm horizontally),
  or stopped within 1.5 cm above it (the hand on a tall target's top), or the fingers already
  closing within 2.5 cm of it (pad gap not open, still wider than the target): hold, close.
* ``reopen`` — the fingers closed past the target's width without holding it (a missed or slipped
  grasp): open while rising to the pre-grasp height; the approach then starts again from wherever
  the target now is.
* ``descend`` — open, yaw within 0.12 rad of the grasp yaw, at most 1 cm above the pre-grasp point
  (5 cm over the grasp point) and as near the target's axis as the open fingers allow (half the
  pad gap beyond the target's width less 5 mm, clipped to 1.2–3 cm): down to the grasp point at
  10 cm/s, the horizontal goal following the target.
* ``centre`` — open, at most 1 cm above the pre-grasp point, up to 4 cm off the target's axis and
  0.3 rad off the grasp yaw, but with the target between the open pads along the closing axis
  (8 mm to spare, at the fingers' yaw and at the grasp yaw): straight to the grasp point at 10 cm/s,
  correcting on the way down. A grip site a policy brought down slightly off-centre is not sent
  back up: near the target the expert's goal is the grasp point.
* ``shift`` — as for ``centre``, but a pad over the target's edge (at the fingers' yaw): slide along
  the closing axis onto the target's axis at the current height and yaw (the nearer pad moves away
  from the target, the farther one stops half the pad gap from its axis), then ``centre``.
* approach, otherwise (gripper open) — ``rise`` (farther than 4 cm from the pre-grasp point, 5 cm
  once below the transit height, and below it: straight up to `TRANSIT_HEIGHT`); ``above`` (over
  the target at the transit height); ``lower`` (within 1 cm, within 4 cm once below the transit
  height, or within 3 cm with the arm stopped — a wrist joint at its limit over a far target comes
  off it lower down: down to the pre-grasp point); ``align`` (otherwise: over it at the current
  height). Below the pre-grasp point and not aligned: ``rise`` back to it.

Push (``PushExpert``; gripper closed throughout; the push direction `d` is chosen once, from the
layout when the expert starts, for the most clearance; the push line follows the target).

* ``back off`` / ``retreat`` — the target advanced `distance` along `d` from where it started (once
  it has, 4 cm less, so that a target rocking back does not call the gripper back): at the target's
  foot, back off along the table (rising while touching a tall target would tip it); then rise
  12 cm behind it.
* ``push`` — the grip site at push height (2 cm), behind the target along `d` and on its line
  (1.5 cm; 2.5 cm once in contact): forward along the line at 6 cm/s, correcting sideways.
* approach, otherwise — ``rise`` / ``above`` / ``align`` / ``lower`` as above, to the point behind
  the target at push height (behind it, sideways corrections happen at push height).

Put-down (``PutDownExpert``; the target yaw is its start yaw plus a quarter turn, counter-clockwise
in every episode — a sense that depended on the start pose would be one a policy cannot see once the
target is lifted; the grasp yaw is one from which the wrist has that quarter turn within its range
(`turnable`); the target goes back down on its start spot).

* held: ``release`` (turned to within 0.1 rad and its bottom within 1 cm of the table: open);
  firm: ``lift`` (less than 5 cm up with turning left: straight up), ``rotate`` (towards the
  target yaw, rising to `lift_height`, over the start spot), ``place`` (turned: down over the start
  spot until the bottom is 4 mm above the table); else the pick phases (still closing).
* not held: ``release`` / ``retreat`` (turned ≥ 55°, lifted once, resting on the table: open until
  the fingers clear it, then rise 10 cm above its top); ``let go`` (not resting: open, wait); else
  the pick phases.

State with no sound action. Before deciding, `failure_reason()` checks for states the expert cannot
recover from: the target off the table (outside it, or more than 3 cm below its top), tipped over
(lying on the table untouched more than 25° off upright; for a pick the cube may lie on any face),
or, untouched, beyond the arm's reach. Then `failed` is true, `failure` says why, `done()` is
true and `goal()` holds the arm where it is, gripper open.

`done()` is a state condition: the task achieved and held for `DONE_HOLD` steps (pick: grasped,
bottom at least `lift_height` - 3 cm above the table; push: advanced, gripper 11 cm up; put-down:
turned ≥ 55°, lifted once, resting, untouched, gripper 7 cm above its top), a failure, or the step
cap `MAX_STEPS`. `plan.info` holds what was decided (grasp yaw or push direction, the phase
sequence, `replans` — how often the expert went back to approaching — and any `failure`).

Memory. Besides the counters for `done()`, an expert remembers only what its task is defined by:
the target's start pose (push progress, the quarter turn, the put-down spot), whether the target
was lifted (put-down) or pushed the full distance (push). Everything else is read from the state
at each step, so the same state gives the same goal whatever happened before (a fresh expert
gives it too).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from modattn_data.sim.objects import OBJECT_INFO, OBJECT_NAMES
from modattn_data.sim.scene import TABLE_SIZE, TABLE_TOP_Z, ModAttnTableEnv

logger = logging.getLogger(__name__)

OPEN, CLOSED = -1.0, 1.0
TRANSIT_HEIGHT = 0.20  # above the table: clears the tallest object (16 cm) with the fingers
LEAD_TIME = 0.12  # s: goal lead per unit speed (the OSC moves the arm at about lead / LEAD_TIME)
YAW_LEAD = 0.2  # rad: yaw lead (the wrist turns at about 1 rad/s)
DONE_HOLD = 5  # steps the task condition must hold before done()
MAX_STEPS = {"pick": 300, "push": 320, "putdown": 450}
MAX_REACH = 0.85  # m, horizontal distance from the base beyond which the expert gives up
MAX_TILT = np.deg2rad(25)
WRIST_MARGIN = 0.2  # rad: the put-down's turn stays this far inside the last arm joint's range
# m: room between the open fingers' path and the neighbouring objects that makes a grasp yaw
# acceptable; of the acceptable ones the expert takes the one the fingers reach with the smallest turn.
SAFE_CLEARANCE = 0.02


CENTRE_MAX_XY = 0.04  # m: off-centre grip site (below the pre-grasp point) that goes on down, correcting
CENTRE_MAX_YAW = 0.3  # rad: ... with the finger yaw this far off the grasp yaw
PAD_MARGIN = 0.008  # m: room between a pad's centre and the target for that correction (pad half-thickness + slack)


_APPROACH_PHASES = {"rise", "above", "align", "lower", "reopen"}
_LATER_PHASES = {"descend", "centre", "shift", "close", "lift", "hold", "push", "rotate", "place", "release", "back off"}


@dataclass
class Plan:
    """What the expert decided, for the episode record (`EpisodeResult.plan_info`)."""

    info: dict = field(default_factory=dict)


@dataclass
class State:
    """The simulator state one decision reads (base frame, metres, radians)."""

    ee: np.ndarray  # grip-site position
    ee_yaw: float  # finger-axis yaw
    ee_speed: float  # grip-site linear speed, m/s
    obj: np.ndarray  # target body position
    obj_yaw: float  # target body x-axis yaw
    tilt: float  # target body z axis vs vertical
    height: float  # target's lowest point above the table
    grasped: bool  # both finger pads touch the target
    touched: bool  # any gripper collision geom (fingers, pads, palm) touches the target
    gap: float  # distance between the finger pads' centres
    finger_speed: float  # fastest finger joint, in joint ranges per second


def down_rotation(yaw: float, finger_axis_site: np.ndarray) -> np.ndarray:
    """Rotation (base frame) of a grip site pointing straight down with its finger axis at `yaw`."""
    a_s = finger_axis_site / np.linalg.norm(finger_axis_site)
    z_s = np.array([0.0, 0.0, 1.0])
    site_basis = np.stack([a_s, np.cross(z_s, a_s), z_s], axis=1)
    f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z_w = np.array([0.0, 0.0, -1.0])
    world_basis = np.stack([f, np.cross(z_w, f), z_w], axis=1)
    return world_basis @ site_basis.T


def rotation_to_rpy(rot: np.ndarray, yaw_low: float = -np.pi) -> np.ndarray:
    """Extrinsic x-y-z (roll, pitch, yaw) with roll in [0, 2pi) and yaw in [yaw_low, yaw_low + 2pi):
    no wrap for a down-pointing gripper, nor, with `yaw_low` the low end of the arm's
    `action_yaw_range`, along any turn of the wrist about its home yaw."""
    rpy = Rotation.from_matrix(rot).as_euler("xyz")
    rpy[0] = np.mod(rpy[0], 2 * np.pi)
    rpy[2] = np.mod(rpy[2] - yaw_low, 2 * np.pi) + yaw_low
    return rpy


def home_geometry(env: ModAttnTableEnv) -> tuple[np.ndarray, float, float]:
    """Closing axis of the fingers in the grip-site frame, the open pad gap and the home finger yaw
    (base frame), from the robot's initial joint positions (a scratch copy of the model's data, so
    that the result is the same whatever state the arm is in)."""
    robot = env.robots[0]
    gripper = robot.gripper["right"]
    m = env.sim.model
    model = m._model
    pad_geoms = [m.geom_name2id(gripper.important_geoms[k][0]) for k in ("left_fingerpad", "right_fingerpad")]
    data = mujoco.MjData(model)
    data.qpos[:] = env.sim.data.qpos
    data.qpos[robot._ref_joint_pos_indexes] = robot.init_qpos
    # The fingers fully open: each finger joint at the limit nearer its initial position, or
    # all at the other limits, whichever leaves the pads further apart.
    jids = [m.joint_name2id(n) for n in gripper.joints]
    lo, hi = m.jnt_range[jids, 0], m.jnt_range[jids, 1]
    init = np.array(gripper.init_qpos)
    near = np.where(np.abs(init - hi) < np.abs(init - lo), hi, lo)
    best = None
    for q in (near, lo + hi - near):
        data.qpos[robot._ref_gripper_joint_pos_indexes["right"]] = q
        mujoco.mj_kinematics(model, data)
        pads = data.geom_xpos[pad_geoms[0]].copy(), data.geom_xpos[pad_geoms[1]].copy()
        if best is None or np.linalg.norm(pads[0] - pads[1]) > np.linalg.norm(best[0] - best[1]):
            best = pads
    left, right = best
    sid = robot.eef_site_id["right"]
    site_mat = data.site_xmat[sid].reshape(3, 3)
    axis = site_mat.T @ (left - right)
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    base_rot = env.base_pose[:3, :3]
    f = base_rot.T @ site_mat @ axis
    return axis, float(np.linalg.norm(left - right)), float(np.arctan2(f[1], f[0]))


def action_yaw_range(env: ModAttnTableEnv) -> tuple[float, float]:
    """[low, high) of the action's yaw for this arm: within pi of the yaw of the down-pointing grip
    site at the home finger yaw. An Euler yaw in (-pi, pi] jumps by 2pi where the fingers turn
    through +-pi (a put-down's quarter turn often does); centred on the home yaw it is continuous
    along every turn the wrist's range allows, so that a policy regresses one number per pose."""
    axis, _, home_yaw = home_geometry(env)
    low = _yaw_low(axis, home_yaw)
    return low, low + 2 * np.pi


def robot_action_yaw_range(robot: str) -> tuple[float, float]:
    """`action_yaw_range` of a robot given by its short name (a scene built without rendering)."""
    from modattn_data.sim.scene import make_env

    env = make_env(robot, cameras=(), use_camera_obs=False, has_offscreen_renderer=False)
    try:
        env.reset()
        return action_yaw_range(env)
    finally:
        env.close()


def yaw_range_meta(low_high: tuple[float, float]) -> list[float]:
    """The recording metadata's `contract.ACTION_YAW_RANGE`: [low, high), rounded to 1e-6 rad so that
    every recording of one arm writes the same numbers."""
    return [round(float(v), 6) for v in low_high]


def _yaw_low(finger_axis_site: np.ndarray, home_yaw: float) -> float:
    return float(Rotation.from_matrix(down_rotation(home_yaw, finger_axis_site)).as_euler("xyz")[2]) - np.pi


def rpy_to_rotation(rpy: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("xyz", rpy).as_matrix()


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _toward(cur: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    delta = target - cur
    n = float(np.linalg.norm(delta))
    return target.copy() if n <= max_step else cur + delta * (max_step / n)


class ScriptedExpert:
    """Base class: state reading, geometry helpers, the bounded-speed goal and `done()`.

    Interface used by the recorder and the evaluation: `goal()` (one call per control step),
    `done()`, `to_controller(goal)`, `hold_action()`, `failed` / `failure`, `phase`, `plan.info`.
    """

    task: str = ""

    def __init__(self, env: ModAttnTableEnv, target: str, rng: np.random.Generator | None = None):
        if target not in OBJECT_NAMES:
            raise ValueError(f"unknown target {target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
        self.env = env
        self.target = target
        self.index = OBJECT_NAMES.index(target)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.dt = 1.0 / env.control_freq
        env.sim.forward()
        self._gripper = env.robots[0].gripper["right"]
        m = env.sim.model
        self._pad_geoms = [m.geom_name2id(self._gripper.important_geoms[k][0]) for k in ("left_fingerpad", "right_fingerpad")]
        robot = env.robots[0]
        self._finger_qvel = np.array(robot._ref_gripper_joint_vel_indexes["right"])
        jids = [m.joint_name2id(n) for n in self._gripper.joints]
        self._finger_range = np.maximum(np.abs(m.jnt_range[jids, 1] - m.jnt_range[jids, 0]), 1e-6)
        # Every collision geom of the gripper (fingers, pads, palm): `touched` means any of them.
        root = m.body_name2id(self._gripper.root_body)
        under = np.zeros(m.nbody, dtype=bool)
        for b in range(m.nbody):
            a = b
            while a not in (root, 0):
                a = m.body_parentid[a]
            under[b] = a == root
        self._gripper_geoms = {g for g in range(m.ngeom) if under[m.geom_bodyid[g]]}
        self._target_geoms = {m.geom_name2id(n) for n in env.objects[target].contact_geoms}
        self.finger_axis_site, self.open_gap, self.home_yaw = home_geometry(env)
        self.yaw_low = _yaw_low(self.finger_axis_site, self.home_yaw)  # goals' yaw: in `action_yaw_range(env)`
        self._open_half_width = 0.5 * self.open_gap
        self.start_obj = self.object_pos(target).copy()
        self.start_obj_yaw = self.object_yaw(target)
        self.steps = 0
        self.phase = "start"
        self.failure: str | None = None
        self._held = 0
        self.plan = Plan({"reactive": True, "phases": [], "replans": 0})

    # -- geometry that does not depend on the episode's state ---------------------------------------
    # -- scene queries (base frame) ----------------------------------------------------------------
    def object_pos(self, name: str) -> np.ndarray:
        return self.env.world_to_base(self.env.object_pos_world()[OBJECT_NAMES.index(name)])

    def _object_rot_base(self, name: str) -> np.ndarray:
        q = self.env.object_quat_world()[OBJECT_NAMES.index(name)]
        return self.env.base_pose[:3, :3].T @ Rotation.from_quat(q, scalar_first=True).as_matrix()

    def object_yaw(self, name: str) -> float:
        """Yaw of the object's body x axis in the base frame."""
        rot_b = self._object_rot_base(name)
        return float(np.arctan2(rot_b[1, 0], rot_b[0, 0]))

    @property
    def table_z(self) -> float:
        return float(self.env.world_to_base(np.array([0.0, 0.0, TABLE_TOP_Z]))[2])

    def others(self) -> list[str]:
        return [n for n in OBJECT_NAMES if n != self.target]

    def read_state(self) -> State:
        """The state one decision reads (after `sim.forward()`, so bodies match the joints)."""
        env = self.env
        env.sim.forward()
        m, d = env.sim.model, env.sim.data
        base_rot = env.base_pose[:3, :3]
        rot = base_rot.T @ env.grip_site_mat_world()
        f = rot @ self.finger_axis_site
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m._model, d._data, mujoco.mjtObj.mjOBJ_SITE, env.robots[0].eef_site_id["right"], vel, 0)
        rot_o = self._object_rot_base(self.target)
        left, right = d.geom_xpos[self._pad_geoms[0]], d.geom_xpos[self._pad_geoms[1]]
        qv = np.abs(np.array(d.qvel[self._finger_qvel])) / self._finger_range
        return State(
            ee=env.world_to_base(env.grip_site_pos_world()),
            ee_yaw=float(np.arctan2(f[1], f[0])),
            ee_speed=float(np.linalg.norm(vel[3:])),
            obj=self.object_pos(self.target),
            obj_yaw=float(np.arctan2(rot_o[1, 0], rot_o[0, 0])),
            tilt=float(np.arccos(np.clip(rot_o[2, 2], -1.0, 1.0))),
            height=float(env.object_bottom_z(self.target) - TABLE_TOP_Z),
            grasped=env.is_grasping(self.target),
            touched=self._touches(),
            gap=float(np.linalg.norm(np.array(left) - np.array(right))),
            finger_speed=float(qv.max()) if qv.size else 0.0,
        )

    def _touches(self) -> bool:
        """Any gripper geom (palm included) in contact with the target."""
        d = self.env.sim.data
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in self._gripper_geoms and g2 in self._target_geoms) or (g2 in self._gripper_geoms and g1 in self._target_geoms):
                return True
        return False

    def grasp_yaw_candidates(self, obj_yaw: float | None = None) -> np.ndarray:
        """Finger-axis yaws that grasp the target across a narrow side, within [-pi/2, pi/2]."""
        info = OBJECT_INFO[self.target]
        base = self.object_yaw(self.target) if obj_yaw is None else obj_yaw
        half = self.env.object_half_extents(self.target)
        if info.graspable_yaw_period is None:
            cands = np.linspace(-np.pi / 2, np.pi / 2, 13)[:-1]
        else:
            # Close along the body axis with the smaller half extent.
            narrow = base if half[0] <= half[1] else base + np.pi / 2
            step = info.graspable_yaw_period
            cands = np.array([wrap_angle(narrow + k * step) for k in range(round(2 * np.pi / step))])
        cands = np.array([wrap_angle(c) for c in cands])
        # The finger axis is symmetric under a half turn: fold into [-pi/2, pi/2).
        cands = np.where(cands >= np.pi / 2, cands - np.pi, cands)
        cands = np.where(cands < -np.pi / 2, cands + np.pi, cands)
        return np.unique(np.round(cands, 6))

    def clearance(self, points_xy: np.ndarray) -> float:
        """Smallest gap between any of the points and the other objects' footprints."""
        best = np.inf
        for n in self.others():
            c = self.object_pos(n)[:2]
            r = self.env.footprint_radius(n)
            best = min(best, float(np.min(np.linalg.norm(points_xy - c, axis=-1)) - r))
        return best

    def best_grasp_yaw(self, finger_reach: float, s: State | None = None) -> float:
        """The grasp yaw, near the home yaw. Given the state: of the yaws whose fingers keep
        `SAFE_CLEARANCE` from the neighbours, the one the fingers reach with the smallest turn;
        otherwise (and without a state) the one with the most room to the neighbours (ties: the
        smaller wrist turn from the base's x axis, then the one the fingers already have)."""
        c = (s.obj if s is not None else self.object_pos(self.target))[:2]
        cands = self.grasp_yaw_candidates(s.obj_yaw if s is not None else None)
        room, scores = [], []
        for yaw in cands:
            f = np.array([np.cos(yaw), np.sin(yaw)])
            pts = np.stack([c + f * k for k in np.linspace(-finger_reach, finger_reach, 9) if abs(k) > 0.02])
            room.append(min(self.clearance(pts), 0.08))
            score = room[-1] - 0.01 * abs(yaw)
            if s is not None:
                # Hysteresis: keep the yaw the fingers already have when it is nearly as good.
                score += 0.004 * (abs(wrap_angle(2 * (s.ee_yaw - yaw))) < 0.2)
            scores.append(score)
        best = int(np.argmax(scores))
        if s is not None:
            safe = [i for i, r in enumerate(room) if r >= SAFE_CLEARANCE]
            if safe:  # the fingers are symmetric under a half turn: the turn is taken modulo pi
                best = min(safe, key=lambda i: (abs(wrap_angle(2 * (s.ee_yaw - cands[i]))), -scores[i]))
        return self.near_home(float(cands[best]))

    @property
    def finger_reach(self) -> float:
        """Half the distance between the open finger pads, plus a margin for the pads themselves."""
        return max(self._open_half_width, 0.04) + 0.015

    def grasp_z(self, s: State | None = None) -> float:
        info = OBJECT_INFO[self.target]
        obj_z = s.obj[2] if s is not None else self.object_pos(self.target)[2]
        # An object pressed into the table (soft contact) does not pull the grasp point down.
        bottom = max(obj_z - self.env.object_bottom_offset(self.target), self.table_z)
        height = min(info.grasp_height, self.env.object_height(self.target) - 0.015)
        return float(max(bottom + height, self.table_z + 0.012))

    def object_width(self, yaw: float, s: State) -> float:
        """Width of the target along the finger axis at `yaw`."""
        half = self.env.object_half_extents(self.target)
        if OBJECT_INFO[self.target].graspable_yaw_period is None:
            return float(2 * min(half[0], half[1]))
        a = yaw - s.obj_yaw
        return float(2 * (abs(np.cos(a)) * half[0] + abs(np.sin(a)) * half[1]))

    def near_home(self, yaw: float) -> float:
        """The finger axis is symmetric under a half turn: of yaw + k*pi, the one nearest the
        arm's home yaw, so that the wrist never spins needlessly."""
        return float(yaw + np.pi * np.round((self.home_yaw - yaw) / np.pi))

    # -- failure: states with no sound action --------------------------------------------------------
    def failure_reason(self, s: State) -> str | None:
        """Why the expert has no sound action left in state `s` (None when it has one)."""
        world = self.env.object_pos_world()[self.index]
        if abs(world[0]) > TABLE_SIZE[0] / 2 + 0.02 or abs(world[1]) > TABLE_SIZE[1] / 2 + 0.02 or s.height < -0.03:
            return "the target fell off the table"
        if not s.touched and s.height < 0.02 and self._tipped(s):
            return "the target tipped over"
        if not s.touched and float(np.linalg.norm(s.obj[:2])) > MAX_REACH:
            return "the target is beyond the arm's reach"
        return None

    def _tipped(self, s: State) -> bool:
        if self.target == "cube" and self.task == "pick":
            # Any face down will do for a pick: the tilt off the nearest face normal.
            rot = self._object_rot_base(self.target)
            return float(np.arccos(np.clip(np.max(np.abs(rot[2, :])), -1.0, 1.0))) > MAX_TILT
        return s.tilt > MAX_TILT

    @property
    def failed(self) -> bool:
        """True once the expert found a state with no sound action (see `failure`)."""
        return self.failure is not None

    # -- the decision ---------------------------------------------------------------------------------
    def decide(self, s: State) -> tuple[str, np.ndarray, float, float, float]:
        """(phase, target position, speed m/s, target yaw, gripper) for state `s`."""
        raise NotImplementedError

    def achieved(self, s: State) -> bool:
        """The task is done in state `s` (the arm may still be retreating)."""
        raise NotImplementedError

    def goal(self) -> np.ndarray:
        """The next goal for the current state: [x, y, z, roll, pitch, yaw, gripper] in the base frame."""
        s = self.read_state()
        self.steps += 1
        if self.failure is None:
            self.failure = self.failure_reason(s)
            if self.failure is not None:
                logger.debug("%s expert: %s (step %d)", self.task, self.failure, self.steps)
                self.plan.info["failure"] = self.failure
        if self.failure is not None:
            phase, target, speed, yaw, grip = "failed", s.ee, 0.0, s.ee_yaw, OPEN
        else:
            phase, target, speed, yaw, grip = self.decide(s)
        self._held = self._held + 1 if self.failure is None and self.achieved(s) else 0
        if phase != self.phase:
            if self.phase in _LATER_PHASES and phase in _APPROACH_PHASES:
                self.plan.info["replans"] += 1  # back to approaching: the target moved, slipped or was missed
            phases = self.plan.info["phases"]
            if len(phases) < 64:
                phases.append([self.steps, phase])
            self.phase = phase
        pos = _toward(s.ee, np.asarray(target, float), speed * LEAD_TIME)
        yaw_goal = s.ee_yaw + float(np.clip(wrap_angle(yaw - s.ee_yaw), -YAW_LEAD, YAW_LEAD))
        rpy = rotation_to_rpy(self.goal_rotation(yaw_goal, s), self.yaw_low)
        return np.concatenate([pos, rpy, [grip]]).astype(np.float32)

    def goal_rotation(self, yaw_goal: float, s: State) -> np.ndarray:
        """Goal orientation (base frame) for a finger-axis yaw goal: pointing straight down."""
        return down_rotation(yaw_goal, self.finger_axis_site)

    def done(self) -> bool:
        """The task achieved and held `DONE_HOLD` steps, no sound action left, or the step cap."""
        if self.failure is None and self.steps == 0:
            self.failure = self.failure_reason(self.read_state())
        return self.failure is not None or self._held >= DONE_HOLD or self.steps >= MAX_STEPS[self.task]

    def hold_action(self) -> np.ndarray:
        """Controller action that keeps the arm where it is, gripper open."""
        pos = self.env.world_to_base(self.env.grip_site_pos_world())
        rot = self.env.base_pose[:3, :3].T @ self.env.grip_site_mat_world()
        return self.to_controller(np.concatenate([pos, rotation_to_rpy(rot, self.yaw_low), [OPEN]]))

    @staticmethod
    def to_controller(goal: np.ndarray) -> np.ndarray:
        """Recorded goal -> robosuite absolute OSC action [x, y, z, rotvec, gripper]."""
        rotvec = Rotation.from_matrix(rpy_to_rotation(goal[3:6])).as_rotvec()
        return np.concatenate([goal[:3], rotvec, goal[6:7]])

    # -- shared approach ----------------------------------------------------------------------------
    def approach(self, s: State, point: np.ndarray, above_z: float, yaw: float, grip: float,
                 low_ok: bool = False) -> tuple[str, np.ndarray, float, float, float]:
        """Reach `point` from above: rise, move over it at the transit height, align, go down.
        `low_ok`: lateral corrections near `point` may happen at its height (push, behind the target)."""
        safe_z = self.table_z + TRANSIT_HEIGHT
        e_xy = float(np.linalg.norm(s.ee[:2] - point[:2]))
        if e_xy > (0.05 if s.ee[2] < above_z - 0.01 else 0.04) and not (low_ok and e_xy < 0.06 and abs(s.ee[2] - point[2]) < 0.02):
            if s.ee[2] < safe_z - 0.03:
                return "rise", np.array([s.ee[0], s.ee[1], safe_z]), 0.3, yaw, grip
            return "above", np.array([point[0], point[1], max(above_z, safe_z)]), 0.4, yaw, grip
        if s.ee[2] < point[2] - 0.015 and not low_ok:
            return "rise", np.array([s.ee[0], s.ee[1], point[2]]), 0.2, yaw, grip
        stuck = s.ee_speed < 0.01 and e_xy <= 0.03  # e.g. a wrist joint at its limit: going down frees it
        if e_xy <= 0.01 or (e_xy <= 0.04 and s.ee[2] < above_z - 0.01) or stuck or (low_ok and s.ee[2] < point[2] + 0.02):
            return "lower", point.copy(), 0.2, yaw, grip
        z = float(np.clip(s.ee[2], point[2], max(above_z, point[2])))
        return "align", np.array([point[0], point[1], z]), 0.2, yaw, grip


class PickExpert(ScriptedExpert):
    """Grasp the target and lift it."""

    task = "pick"
    lift_height = 0.15

    def pick_phase(self, s: State) -> tuple[str, np.ndarray, float, float, float]:
        """Grasp the target (the pick phases up to and including ``lift``)."""
        g_z = self.grasp_z(s)
        if self.firm(s):
            up = s.ee[2] + (self.lift_height - s.height)
            phase = "lift" if s.height < self.lift_height - 0.01 else "hold"
            return phase, np.array([s.ee[0], s.ee[1], up]), 0.15, s.ee_yaw, CLOSED
        yaw = self.best_grasp_yaw(self.finger_reach, s)
        self.plan.info["grasp_yaw"] = yaw
        width = self.object_width(yaw, s)
        e_xy = float(np.linalg.norm(s.ee[:2] - s.obj[:2]))
        dz = s.ee[2] - g_z
        # Open: fully, or stopped and clear of the target (some grippers stop short of the joint limits).
        is_open = s.gap >= self.open_gap - 0.01 or (s.finger_speed < 0.05 and s.gap >= width + 0.008)
        closing = not is_open and s.gap > width - 0.002
        stalled = e_xy < 0.012 and dz < 0.015 and s.ee_speed < 0.01
        if s.grasped or (abs(dz) < 0.008 and e_xy < 0.01) or stalled or (closing and e_xy < 0.025 and abs(dz) < 0.03):
            return "close", np.array([s.ee[0], s.ee[1], g_z]), 0.05, s.ee_yaw, CLOSED
        if self.missed(s, width):
            pre_z = g_z + 0.05
            return "reopen", np.array([s.ee[0], s.ee[1], max(s.ee[2], pre_z)]), 0.1, s.ee_yaw, OPEN
        pre_z = g_z + 0.05
        yaw_err = abs(wrap_angle(yaw - s.ee_yaw))
        grasp = np.array([s.obj[0], s.obj[1], g_z])
        # Horizontal error the open fingers tolerate around the target (1.2 to 3 cm): a wide
        # gripper goes down even where the arm cannot get closer (a wrist joint at its limit).
        tol = float(np.clip(0.5 * (s.gap - width) - 0.005, 0.012, 0.03))
        if is_open and yaw_err < 0.12 and s.ee[2] <= pre_z + 0.01 and e_xy <= tol:
            return "descend", grasp, 0.1, yaw, OPEN
        if is_open and s.ee[2] <= pre_z + 0.01 and yaw_err < CENTRE_MAX_YAW and e_xy <= CENTRE_MAX_XY:
            # Low and off-centre: corrected in place, not by rising back to the pre-grasp point.
            if self.pads_clear(s, yaw):  # the target between the open pads: straight to the grasp point
                return "centre", grasp, 0.1, yaw, OPEN
            if self.pad_room(s, s.ee_yaw) < 0:
                # A pad over the target's edge: slide along the closing axis onto the target's axis
                # (at this height and yaw; the near pad moves away from the target, the far one stops
                # half the pad gap from its axis), then ``centre``.
                f = np.array([np.cos(s.ee_yaw), np.sin(s.ee_yaw)])
                xy = s.ee[:2] + float((s.obj[:2] - s.ee[:2]) @ f) * f
                return "shift", np.array([xy[0], xy[1], s.ee[2]]), 0.1, s.ee_yaw, OPEN
        above_z = max(g_z + 0.12, self.table_z + TRANSIT_HEIGHT)
        return self.approach(s, np.array([s.obj[0], s.obj[1], pre_z]), above_z, yaw, OPEN)

    def pad_room(self, s: State, yaw: float) -> float:
        """Room (m) between the nearer open pad and the target along a closing axis at `yaw`, less
        `PAD_MARGIN`: negative where that pad is over the target's edge."""
        along = abs(float((s.obj[:2] - s.ee[:2]) @ np.array([np.cos(yaw), np.sin(yaw)])))
        return 0.5 * s.gap - PAD_MARGIN - along - 0.5 * self.object_width(yaw, s)

    def pads_clear(self, s: State, yaw: float) -> bool:
        """The target lies between the open finger pads along the closing axis, with `PAD_MARGIN`
        to spare at the fingers' yaw and at the grasp yaw: moving straight to the grasp point (which
        only shortens that offset) cannot bring a pad onto the target."""
        return self.pad_room(s, s.ee_yaw) >= 0 and self.pad_room(s, yaw) >= 0

    def held(self, s: State) -> bool:
        """Grasped, or closed on the target's width and touching it (one pad's contact may flicker)."""
        if s.grasped:
            return True
        width = self.object_width(s.ee_yaw, s)
        return bool(s.touched and width - 0.015 < s.gap < width + 0.012)

    def firm(self, s: State) -> bool:
        """Held, and the fingers have stopped closing (or the target is already off the table)."""
        return self.held(s) and (s.finger_speed < 0.3 or s.height > 0.003)

    def missed(self, s: State, width: float) -> bool:
        """The fingers closed past the target's width without holding it."""
        return bool((not s.touched and s.gap < width - 0.002) or s.gap < width - 0.015)

    def decide(self, s: State):
        return self.pick_phase(s)

    def achieved(self, s: State) -> bool:
        return bool(s.grasped and s.height >= self.lift_height - 0.03)  # the predicate asks for 8 cm


class PutDownExpert(PickExpert):
    """Pick the target, turn it a quarter turn in the air, place it back down and release it."""

    task = "putdown"
    lift_height = 0.10
    turn = np.pi / 2
    turned_enough = np.deg2rad(55)  # the predicate asks for 45 degrees

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lifted = False
        self.turnable = self._turnable_yaws()

    def _turnable_yaws(self) -> tuple[float, float]:
        """The finger yaws (low, high; unwrapped about the home yaw) from which the wrist can turn a
        quarter turn counter-clockwise within the last arm joint's range, `WRIST_MARGIN` to spare:
        from that range and the finger yaw's rate in that joint, on a scratch copy of the model's
        data at the robot's initial joint positions."""
        env, robot = self.env, self.env.robots[0]
        model = env.sim.model._model
        idx = list(robot._ref_joint_pos_indexes)
        jid = env.sim.model.joint_name2id(robot.robot_joints[-1])
        if not model.jnt_limited[jid]:
            return -np.inf, np.inf
        data = mujoco.MjData(model)
        data.qpos[:] = env.sim.data.qpos
        data.qpos[idx] = robot.init_qpos
        sid = robot.eef_site_id["right"]
        base_rot = env.base_pose[:3, :3]

        def finger_yaw(q: float) -> float:
            data.qpos[idx[-1]] = q
            mujoco.mj_kinematics(model, data)
            f = base_rot.T @ data.site_xmat[sid].reshape(3, 3) @ self.finger_axis_site
            return float(np.arctan2(f[1], f[0]))

        q0 = float(robot.init_qpos[-1])
        rate = wrap_angle(finger_yaw(q0 + 0.1) - finger_yaw(q0)) / 0.1  # about +-1: the finger yaw follows the joint
        lo, hi = (float(v) for v in model.jnt_range[jid])
        # finger yaw at joint position q: home_yaw + rate * (q - q0)
        ends = sorted(self.home_yaw + rate * (q - q0) for q in (lo + WRIST_MARGIN, hi - WRIST_MARGIN))
        return ends[0], ends[1] - self.turn

    def near_home(self, yaw: float) -> float:
        """Of ``yaw + k*pi`` (the fingers are symmetric under a half turn), the one in `turnable`,
        the nearest a quarter turn's half short of home (so that the turn ends about as far past the
        home yaw as it started before it); where none is in it, the one nearest it."""
        lo, hi = self.turnable
        aim = float(np.clip(self.home_yaw - self.turn / 2, lo, hi))
        options = yaw + np.pi * np.arange(-3, 4)
        inside = options[(options >= lo) & (options <= hi)]
        pool = inside if inside.size else options[[int(np.argmin(np.maximum(lo - options, options - hi)))]]
        return float(pool[int(np.argmin(np.abs(pool - aim)))])

    def turn_left(self, s: State) -> float:
        """Object yaw still to turn, towards the start yaw plus a quarter turn: always counter-
        clockwise, so that the sense of the turn is the same in every state a policy can see (a
        sense chosen per episode, from the start pose it no longer sees, is not)."""
        return wrap_angle(self.start_obj_yaw + self.turn - s.obj_yaw)

    def turned(self, s: State) -> float:
        return abs(wrap_angle(s.obj_yaw - self.start_obj_yaw))

    def decide(self, s: State):
        held = self.held(s)
        if held and s.height >= 0.04:
            self.lifted = True
        if held:
            left = self.turn_left(s)
            if abs(left) <= 0.1 and s.height <= 0.01:
                return "release", s.ee.copy(), 0.05, s.ee_yaw, OPEN
            if self.firm(s):
                # Where the grip site must be for the target to stand over its start spot.
                anchor = self.start_obj[:2] + (s.ee[:2] - s.obj[:2])
                if abs(left) > 0.1:
                    up = s.ee[2] + (self.lift_height - s.height)
                    if s.height < 0.05:
                        return "lift", np.array([s.ee[0], s.ee[1], up]), 0.15, s.ee_yaw, CLOSED
                    return "rotate", np.array([anchor[0], anchor[1], up]), 0.1, s.ee_yaw + left, CLOSED
                down = s.ee[2] - (s.height - 0.004)
                return "place", np.array([anchor[0], anchor[1], down]), 0.1, s.ee_yaw + left, CLOSED
            return self.pick_phase(s)  # the fingers are still closing
        resting = abs(s.height) <= 0.015
        if self.lifted and self.turned(s) >= self.turned_enough and resting:
            if s.touched or s.gap < self.object_width(s.ee_yaw, s) + 0.01:
                return "release", s.ee.copy(), 0.05, s.ee_yaw, OPEN
            top = self.table_z + self.env.object_height(self.target)
            return "retreat", np.array([s.ee[0], s.ee[1], top + 0.10]), 0.2, s.ee_yaw, OPEN
        if s.height > 0.02:
            # Held by one finger or falling: let go and wait.
            return "let go", s.ee.copy(), 0.05, s.ee_yaw, OPEN
        return self.pick_phase(s)

    def achieved(self, s: State) -> bool:
        top = self.table_z + self.env.object_height(self.target)
        return bool(
            self.lifted and self.turned(s) >= self.turned_enough and abs(s.height) <= 0.015
            and not s.touched and s.ee[2] >= top + 0.07
        )


PUSH_SPEED = 0.06  # m/s
PUSH_RAMP = 0.04  # m: the push slows down over its last 4 cm ...
PUSH_MIN_SPEED = 0.015  # m/s: ... to this speed


class PushExpert(ScriptedExpert):
    """Push the target along the table, with a closed gripper held low, without lifting it."""

    task = "push"
    distance = 0.10

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.direction = self.push_direction()
        self.pushed = False  # the target has advanced `distance` (task progress)
        self.plan.info["push_direction"] = self.direction.tolist()

    def push_direction(self) -> np.ndarray:
        """The push direction with the most clearance, chosen from the layout when the expert starts."""
        c = self.object_pos(self.target)[:2]
        r = self.env.footprint_radius(self.target)
        best, best_score = None, -np.inf
        for ang in np.linspace(-np.pi, np.pi, 16, endpoint=False):
            d = np.array([np.cos(ang), np.sin(ang)])
            end = c + d * self.distance
            start = c - d * (r + 0.045)
            # Points the object sweeps and the gripper passes through.
            path = np.stack([c + d * k for k in np.linspace(-(r + 0.06), self.distance + r, 14)])
            side = np.array([-d[1], d[0]])
            swept = np.concatenate([path, path + side * r, path - side * r])
            score = min(self.clearance(swept), 0.06)
            reach = np.linalg.norm(end)
            # Stay inside a comfortable reach band and away from the robot's own base.
            if not (0.3 < reach < 0.68 and 0.3 < np.linalg.norm(start) < 0.7):
                score -= 1.0
            # The arm reaches over the object when pushing towards the robot: its wrist would hit
            # tall objects. Push away from the base or sideways.
            if d @ (c / np.linalg.norm(c)) < -0.25:
                score -= 0.5
            score -= 0.002 * abs(ang)  # deterministic tie-break
            if score > best_score:
                best, best_score = d, score
        return best

    def progress(self, s: State) -> float:
        return float((s.obj[:2] - self.start_obj[:2]) @ self.direction)

    def decide(self, s: State):
        d2 = self.direction
        d = np.array([d2[0], d2[1], 0.0])
        side = np.array([-d2[1], d2[0], 0.0])
        r = self.env.footprint_radius(self.target)
        yaw = self.near_home(wrap_angle(float(np.arctan2(d2[1], d2[0])) + np.pi / 2))
        z_push = self.table_z + 0.02
        c = np.array([s.obj[0], s.obj[1], z_push])
        rel = s.ee - c
        along, lateral = float(rel @ d), float(rel @ side)
        in_push_region = abs(s.ee[2] - z_push) < 0.02 and -(r + 0.08) <= along <= -0.01
        in_contact = along > -(r + 0.02)
        progress = self.progress(s)
        if progress >= self.distance - 0.005:
            self.pushed = True
        # Done pushing; a target that rocks back a few millimetres once pushed (the bottle) does
        # not call the gripper back, one moved back by 4 cm does.
        if progress >= self.distance - 0.005 or (self.pushed and progress >= self.distance - 0.04):
            back = c - d * (r + 0.07)
            if s.ee[2] < z_push + 0.03 and along > -(r + 0.05):
                # Still at the target's foot: back off along the table first; rising while the
                # fingers touch a tall target (the milk) would tip it over.
                return "back off", np.array([back[0], back[1], z_push]), 0.08, s.ee_yaw, CLOSED
            back[2] = z_push + 0.12
            return "retreat", back, 0.2, s.ee_yaw, CLOSED
        if in_push_region and abs(lateral) <= (0.025 if in_contact else 0.015):
            ahead = c + d * (along + 0.05)
            # Slow down over the last PUSH_RAMP of the push: a tall target (the milk) that slides
            # free when the gripper stops is braked by friction at its foot alone and tips forward.
            ramp = float(np.clip((self.distance - progress) / PUSH_RAMP, PUSH_MIN_SPEED / PUSH_SPEED, 1.0))
            return "push", ahead, PUSH_SPEED * ramp, yaw, CLOSED
        behind = c - d * (r + 0.045)
        above_z = max(self.table_z + TRANSIT_HEIGHT, s.obj[2] + 0.15)
        return self.approach(s, behind, above_z, yaw, CLOSED, low_ok=along < -(r + 0.02))

    def achieved(self, s: State) -> bool:
        return bool(self.progress(s) >= self.distance - 0.03 and s.ee[2] >= self.table_z + 0.11)


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "pick": PickExpert,
    "push": PushExpert,
    "putdown": PutDownExpert,
}


def make_expert(task: str, env: ModAttnTableEnv, target: str, rng=None) -> ScriptedExpert:
    if task not in EXPERTS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(EXPERTS)}")
    return EXPERTS[task](env, target, rng)
