"""The three task types and their success predicates, computed from simulator state.

A `TaskMonitor` is started at the beginning of an episode and updated after every control step;
`success` reads the predicate. The predicates (also written down in the README):

* pick    — at the end the target is grasped (both fingers in contact) and its lowest point is
            at least 8 cm above the table.
* push    — the target moved at least 5 cm horizontally from its start, was never raised more
            than 2 cm, and stands upright at the end (tilt < 20 deg).
* putdown — the target was lifted at least 4 cm at some point; at the end it rests on the table
            (lowest point within 1.5 cm of the table), upright (tilt < 20 deg), released (no
            gripper contact), and turned about the vertical by at least 45 deg (for the cans and
            the bottle, whose turn cannot be seen, the same predicate is computed from the
            simulated pose).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from modattn_data.contract import TASK_NAMES
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.scene import TABLE_TOP_Z, ModAttnTableEnv

PICK_MIN_HEIGHT = 0.08
PUSH_MIN_DISTANCE = 0.05
PUSH_MAX_RISE = 0.02
PUTDOWN_MIN_LIFT = 0.04
PUTDOWN_REST_TOL = 0.015
PUTDOWN_MIN_TURN = np.deg2rad(45)
MAX_TILT = np.deg2rad(20)


def _tilt_and_yaw(quat_wxyz: np.ndarray) -> tuple[float, float]:
    rot = Rotation.from_quat(quat_wxyz, scalar_first=True).as_matrix()
    tilt = float(np.arccos(np.clip(rot[2, 2], -1.0, 1.0)))
    yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    return tilt, yaw


@dataclass
class TaskMonitor:
    task: str
    target: str
    start_pos: np.ndarray = field(default=None)
    start_yaw: float = 0.0
    max_rise: float = 0.0
    last: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASK_NAMES)}")
        if self.target not in OBJECT_NAMES:
            raise ValueError(f"unknown target {self.target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
        self.index = OBJECT_NAMES.index(self.target)

    def start(self, env: ModAttnTableEnv) -> "TaskMonitor":
        self.start_pos = env.object_pos_world()[self.index].copy()
        _, self.start_yaw = _tilt_and_yaw(env.object_quat_world()[self.index])
        self.max_rise = 0.0
        self.update(env)
        return self

    def update(self, env: ModAttnTableEnv) -> None:
        pos = env.object_pos_world()[self.index]
        tilt, yaw = _tilt_and_yaw(env.object_quat_world()[self.index])
        self.max_rise = max(self.max_rise, float(pos[2] - self.start_pos[2]))
        self.last = {
            "height": env.object_bottom_z(self.target) - TABLE_TOP_Z,
            "moved": float(np.linalg.norm(pos[:2] - self.start_pos[:2])),
            "tilt": tilt,
            "turn": abs(float((yaw - self.start_yaw + np.pi) % (2 * np.pi) - np.pi)),
            "grasped": env.is_grasping(self.target),
            "touched": env.gripper_touches(self.target),
        }

    @property
    def success(self) -> bool:
        s = self.last
        if self.task == "pick":
            return bool(s["grasped"] and s["height"] >= PICK_MIN_HEIGHT)
        if self.task == "push":
            return bool(s["moved"] >= PUSH_MIN_DISTANCE and self.max_rise <= PUSH_MAX_RISE and s["tilt"] < MAX_TILT)
        return bool(
            self.max_rise >= PUTDOWN_MIN_LIFT
            and abs(s["height"]) <= PUTDOWN_REST_TOL
            and s["tilt"] < MAX_TILT
            and not s["touched"]
            and s["turn"] >= PUTDOWN_MIN_TURN
        )
