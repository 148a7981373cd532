"""Scripted experts: one motion plan per task, replayed as absolute end-effector pose goals.

An expert looks at the scene once (object poses at the start of the episode), plans a sequence of
waypoints in the robot base frame — position, gripper yaw, gripper command — and then emits, at
every control step, the next goal on a straight-line, speed-limited path between waypoints. The
goal is what robosuite's OSC controller receives and what the recorder stores as `action`:
`[x, y, z, roll, pitch, yaw, gripper]`, gripper -1 open … +1 closed.

The gripper always points down; its yaw is chosen so that the fingers close across the object's
narrow side (for boxes and the loaf) and keep as far as possible from the neighbouring objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from modattn_data.sim.objects import OBJECT_INFO, OBJECT_NAMES
from modattn_data.sim.scene import TABLE_TOP_Z, ModAttnTableEnv

OPEN, CLOSED = -1.0, 1.0
TRANSIT_HEIGHT = 0.25  # above the table: clears the tallest object (16 cm) with the fingers


@dataclass
class Waypoint:
    pos: np.ndarray  # grip-site goal, base frame
    yaw: float  # finger-axis angle about the base z axis
    gripper: float  # OPEN or CLOSED
    speed: float = 0.35  # m/s along the path to this waypoint
    hold: int = 0  # extra control steps spent at the waypoint
    name: str = ""


@dataclass
class Plan:
    waypoints: list[Waypoint]
    info: dict = field(default_factory=dict)


def down_rotation(yaw: float, finger_axis_site: np.ndarray) -> np.ndarray:
    """Rotation (base frame) of a grip site pointing straight down with its finger axis at `yaw`."""
    a_s = finger_axis_site / np.linalg.norm(finger_axis_site)
    z_s = np.array([0.0, 0.0, 1.0])
    site_basis = np.stack([a_s, np.cross(z_s, a_s), z_s], axis=1)
    f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z_w = np.array([0.0, 0.0, -1.0])
    world_basis = np.stack([f, np.cross(z_w, f), z_w], axis=1)
    return world_basis @ site_basis.T


def rotation_to_rpy(rot: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z (roll, pitch, yaw) with roll in [0, 2pi): no wrap for a down-pointing gripper."""
    rpy = Rotation.from_matrix(rot).as_euler("xyz")
    rpy[0] = np.mod(rpy[0], 2 * np.pi)
    return rpy


def rpy_to_rotation(rpy: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("xyz", rpy).as_matrix()


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class ScriptedExpert:
    """Base class: turns a `Plan` into one absolute OSC goal per control step."""

    task: str = ""

    def __init__(self, env: ModAttnTableEnv, target: str, rng: np.random.Generator | None = None):
        if target not in OBJECT_NAMES:
            raise ValueError(f"unknown target {target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
        self.env = env
        self.target = target
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.dt = 1.0 / env.control_freq
        self.finger_axis_site, self._open_half_width = self._finger_geometry()
        self.start = self._start()
        self.plan = self.make_plan()
        self._goals = self._interpolate(self.plan.waypoints)
        self._t = 0

    # -- scene queries (base frame) ----------------------------------------------------------------
    def _finger_geometry(self) -> tuple[np.ndarray, float]:
        """Closing axis of the fingers in the grip-site frame, and half the open pad distance."""
        env = self.env
        g = env.robots[0].gripper["right"]
        m, d = env.sim.model, env.sim.data
        left = d.geom_xpos[m.geom_name2id(g.important_geoms["left_fingerpad"][0])]
        right = d.geom_xpos[m.geom_name2id(g.important_geoms["right_fingerpad"][0])]
        axis = env.grip_site_mat_world().T @ (left - right)
        axis[2] = 0.0
        return axis / np.linalg.norm(axis), 0.5 * float(np.linalg.norm(left - right))

    def object_pos(self, name: str) -> np.ndarray:
        return self.env.world_to_base(self.env.object_pos_world()[OBJECT_NAMES.index(name)])

    def object_yaw(self, name: str) -> float:
        """Yaw of the object's body x axis in the base frame."""
        q = self.env.object_quat_world()[OBJECT_NAMES.index(name)]
        rot_w = Rotation.from_quat(q, scalar_first=True).as_matrix()
        rot_b = self.env.base_pose[:3, :3].T @ rot_w
        return float(np.arctan2(rot_b[1, 0], rot_b[0, 0]))

    @property
    def table_z(self) -> float:
        return float(self.env.world_to_base(np.array([0.0, 0.0, TABLE_TOP_Z]))[2])

    def others(self) -> list[str]:
        return [n for n in OBJECT_NAMES if n != self.target]

    def grasp_yaw_candidates(self) -> np.ndarray:
        """Finger-axis yaws that grasp the target across a narrow side, within [-pi/2, pi/2]."""
        info = OBJECT_INFO[self.target]
        base = self.object_yaw(self.target)
        half = self.env.object_half_extents(self.target)
        if info.graspable_yaw_period is None:
            cands = np.linspace(-np.pi / 2, np.pi / 2, 13)[:-1]
        else:
            # Close along the body axis with the smaller half extent.
            narrow = base if half[0] <= half[1] else base + np.pi / 2
            step = info.graspable_yaw_period
            cands = np.array([wrap_angle(narrow + k * step) for k in range(int(round(2 * np.pi / step)))])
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

    def best_grasp_yaw(self, finger_reach: float) -> float:
        c = self.object_pos(self.target)[:2]
        scores = []
        cands = self.grasp_yaw_candidates()
        for yaw in cands:
            f = np.array([np.cos(yaw), np.sin(yaw)])
            pts = np.stack([c + f * s for s in np.linspace(-finger_reach, finger_reach, 9) if abs(s) > 0.02])
            # Prefer small wrist rotations when clearance is equal.
            scores.append(min(self.clearance(pts), 0.08) - 0.01 * abs(yaw))
        return float(cands[int(np.argmax(scores))])

    @property
    def finger_reach(self) -> float:
        """Half the distance between the open finger pads, plus a margin for the pads themselves."""
        return max(self._open_half_width, 0.04) + 0.015

    def grasp_z(self) -> float:
        info = OBJECT_INFO[self.target]
        bottom = self.object_pos(self.target)[2] - self.env.object_bottom_offset(self.target)
        height = min(info.grasp_height, self.env.object_height(self.target) - 0.015)
        return float(max(bottom + height, self.table_z + 0.012))

    # -- plan -> goals -----------------------------------------------------------------------------
    def make_plan(self) -> Plan:
        raise NotImplementedError

    def _start(self) -> Waypoint:
        pos = self.env.world_to_base(self.env.grip_site_pos_world())
        rot = self.env.base_pose[:3, :3].T @ self.env.grip_site_mat_world()
        f = rot @ self.finger_axis_site
        return Waypoint(pos, float(np.arctan2(f[1], f[0])), OPEN, name="start")

    def near_start(self, yaw: float) -> float:
        """The finger axis is symmetric under a half turn: of yaw + k*pi, the one nearest the
        arm's starting yaw, so that the wrist never spins needlessly."""
        ref = self.start.yaw
        return float(yaw + np.pi * np.round((ref - yaw) / np.pi))

    def transit(self, gripper: float) -> Waypoint:
        """Straight up from the start to a height that clears every object, before moving sideways."""
        pos = self.start.pos.copy()
        pos[2] = max(pos[2], self.table_z + TRANSIT_HEIGHT)
        return Waypoint(pos, self.start.yaw, gripper, speed=0.3, name="transit")

    def _interpolate(self, waypoints: list[Waypoint]) -> list[tuple[np.ndarray, float, float]]:
        goals: list[tuple[np.ndarray, float, float]] = []
        prev = self.start
        for wp in waypoints:
            dist = float(np.linalg.norm(wp.pos - prev.pos))
            dyaw = wp.yaw - prev.yaw
            n = max(1, int(np.ceil(max(dist / (wp.speed * self.dt), abs(dyaw) / (1.2 * self.dt)))))
            for k in range(1, n + 1):
                a = k / n
                goals.append((prev.pos + a * (wp.pos - prev.pos), prev.yaw + a * dyaw, wp.gripper))
            goals.extend([(wp.pos.copy(), wp.yaw, wp.gripper)] * wp.hold)
            prev = wp
        return goals

    def hold_action(self) -> np.ndarray:
        """Controller action that keeps the arm where it is, gripper open."""
        pos = self.env.world_to_base(self.env.grip_site_pos_world())
        rot = self.env.base_pose[:3, :3].T @ self.env.grip_site_mat_world()
        return self.to_controller(np.concatenate([pos, rotation_to_rpy(rot), [OPEN]]))

    @property
    def num_steps(self) -> int:
        return len(self._goals)

    def done(self) -> bool:
        return self._t >= len(self._goals)

    def goal(self) -> np.ndarray:
        """The next goal as recorded: [x, y, z, roll, pitch, yaw, gripper] in the base frame."""
        pos, yaw, grip = self._goals[min(self._t, len(self._goals) - 1)]
        self._t += 1
        rpy = rotation_to_rpy(down_rotation(yaw, self.finger_axis_site))
        return np.concatenate([pos, rpy, [grip]]).astype(np.float32)

    @staticmethod
    def to_controller(goal: np.ndarray) -> np.ndarray:
        """Recorded goal -> robosuite absolute OSC action [x, y, z, rotvec, gripper]."""
        rotvec = Rotation.from_matrix(rpy_to_rotation(goal[3:6])).as_rotvec()
        return np.concatenate([goal[:3], rotvec, goal[6:7]])


class PickExpert(ScriptedExpert):
    """Grasp the target and lift it."""

    task = "pick"
    lift_height = 0.15

    def grasp_waypoints(self, yaw: float) -> list[Waypoint]:
        c = self.object_pos(self.target)
        z = self.grasp_z()
        above = np.array([c[0], c[1], max(z + 0.12, self.table_z + 0.2)])
        pre = np.array([c[0], c[1], z + 0.05])
        at = np.array([c[0], c[1], z])
        return [
            self.transit(OPEN),
            Waypoint(above, yaw, OPEN, speed=0.4, hold=3, name="above"),
            Waypoint(pre, yaw, OPEN, speed=0.25, hold=6, name="pre-grasp"),
            Waypoint(at, yaw, OPEN, speed=0.1, hold=6, name="grasp"),
            Waypoint(at, yaw, CLOSED, hold=12, name="close"),
        ]

    def make_plan(self) -> Plan:
        yaw = self.near_start(self.best_grasp_yaw(self.finger_reach))
        wps = self.grasp_waypoints(yaw)
        up = wps[-1].pos + np.array([0.0, 0.0, self.lift_height])
        wps.append(Waypoint(up, yaw, CLOSED, speed=0.15, hold=8, name="lift"))
        return Plan(wps, {"grasp_yaw": yaw})


class PutDownExpert(PickExpert):
    """Pick the target, rotate it a quarter turn in the air, and place it back down."""

    task = "putdown"
    lift_height = 0.10
    turn = np.pi / 2

    def make_plan(self) -> Plan:
        yaw = self.near_start(self.best_grasp_yaw(self.finger_reach))
        wps = self.grasp_waypoints(yaw)
        at = wps[-1].pos
        up = at + np.array([0.0, 0.0, self.lift_height])
        # Turn back towards the arm's starting yaw: the wrist stays near its home configuration.
        new_yaw = yaw - self.turn if yaw >= self.start.yaw else yaw + self.turn
        down = at + np.array([0.0, 0.0, 0.008])
        wps += [
            Waypoint(up, yaw, CLOSED, speed=0.15, hold=2, name="lift"),
            Waypoint(up, new_yaw, CLOSED, hold=2, name="rotate"),
            Waypoint(down, new_yaw, CLOSED, speed=0.1, hold=3, name="lower"),
            Waypoint(down, new_yaw, OPEN, hold=10, name="release"),
            Waypoint(down + np.array([0.0, 0.0, 0.12]), new_yaw, OPEN, speed=0.2, hold=5, name="retreat"),
        ]
        return Plan(wps, {"grasp_yaw": yaw, "place_yaw": new_yaw})


class PushExpert(ScriptedExpert):
    """Push the target along the table, with a closed gripper held low, without lifting it."""

    task = "push"
    distance = 0.10

    def push_direction(self) -> np.ndarray:
        c = self.object_pos(self.target)[:2]
        r = self.env.footprint_radius(self.target)
        best, best_score = None, -np.inf
        for ang in np.linspace(-np.pi, np.pi, 16, endpoint=False):
            d = np.array([np.cos(ang), np.sin(ang)])
            end = c + d * self.distance
            start = c - d * (r + 0.045)
            # Points the object sweeps and the gripper passes through.
            path = np.stack([c + d * s for s in np.linspace(-(r + 0.06), self.distance + r, 14)])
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

    def make_plan(self) -> Plan:
        c = self.object_pos(self.target)
        r = self.env.footprint_radius(self.target)
        d2 = self.push_direction()
        d = np.array([d2[0], d2[1], 0.0])
        yaw = wrap_angle(float(np.arctan2(d[1], d[0])) + np.pi / 2)  # fingers across the push direction
        yaw = self.near_start(yaw)
        z_push = self.table_z + 0.02
        start = c - d * (r + 0.045)
        start[2] = z_push
        above = start.copy()
        above[2] = max(self.table_z + 0.2, c[2] + 0.15)
        end = start + d * (self.distance + 0.02)
        wps = [
            self.transit(CLOSED),
            Waypoint(above, yaw, CLOSED, speed=0.4, hold=3, name="above"),
            Waypoint(start, yaw, CLOSED, speed=0.2, hold=6, name="lower"),
            Waypoint(end, yaw, CLOSED, speed=0.06, hold=2, name="push"),
            Waypoint(end - d * 0.03, yaw, CLOSED, speed=0.08, name="back off"),
            Waypoint(end - d * 0.03 + np.array([0.0, 0.0, 0.12]), yaw, CLOSED, speed=0.2, hold=3, name="retreat"),
        ]
        return Plan(wps, {"push_direction": d2.tolist()})


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "pick": PickExpert,
    "push": PushExpert,
    "putdown": PutDownExpert,
}


def make_expert(task: str, env: ModAttnTableEnv, target: str, rng=None) -> ScriptedExpert:
    if task not in EXPERTS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(EXPERTS)}")
    return EXPERTS[task](env, target, rng)
