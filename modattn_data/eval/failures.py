"""Why an evaluation episode failed, from the simulator's state alone (never from the policy).

`Rollout` records an `EpisodeTrace` while it plays an episode: after the objects settled and after
every control step, the grip site's position, every object's position and lowest point above the
table, and for every object whether the gripper grasps it (``env.is_grasping``: both finger pads in
contact, the predicate `TaskMonitor` uses) or touches it (``env.gripper_touches``), plus the task's
success predicate (`TaskMonitor.success`). `classify_failure(trace, success)` is a pure function of
that record: None for a successful episode, otherwise exactly one of `FAILURE_CATEGORIES`, the first
whose condition holds in this order (the precedence):

1. ``wrong_object`` — the policy worked on another object. Pick / put-down: another object was
   grasped for at least `GRASP_MIN_STEPS` consecutive steps while the target was never lifted in a
   grasp. Push: another object moved farther (largest horizontal displacement from its start) than
   the target, and at least `DISPLACED_MIN`.
2. ``never_reached`` — the grip site never came within `REACH_DISTANCE` of the target (distance to
   the target's bounding vertical cylinder: footprint radius, bottom to top) and the gripper never
   touched it.
3. ``grasp_failed`` (pick, put-down) — reached, but the target was never lifted in a grasp (grasped
   with its lowest point at least `LIFTED_HEIGHT` above the table) and it is not grasped at the end.
4. ``dropped`` (pick, put-down) — lifted in a grasp, then lost: pick — not grasped at the end;
   put-down — the last grasp ended with the target's lowest point more than `PUTDOWN_REST_TOL`
   above the table (let go in the air rather than set down).
5. ``pushed_off_course`` (push) — reached, the target moved (at least `DISPLACED_MIN`, or it was
   raised more than `PUSH_MAX_RISE`), and at the end the push predicate fails: the instructions
   name no direction, so the course is the predicate's — at least ``PUSH_MIN_DISTANCE`` along the
   table, never raised more than `PUSH_MAX_RISE`, upright.
6. ``not_placed`` (put-down) — lifted in a grasp and not dropped, but at the end the put-down
   predicate (resting, upright, released, turned) fails.
7. ``timeout`` — none of the above: progress, but the step cap came first (e.g. the target held
   but not yet high enough, pushed far enough but not for `SUCCESS_HOLD` steps, reached but not
   yet moved).

The thresholds are those of the task predicates (`modattn_data.sim.tasks`) where one exists;
the others are named constants here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from modattn_data.sim.tasks import PUSH_MAX_RISE, PUTDOWN_REST_TOL

FAILURE_CATEGORIES = (
    "wrong_object",
    "never_reached",
    "grasp_failed",
    "dropped",
    "pushed_off_course",
    "not_placed",
    "timeout",
)
REACH_DISTANCE = 0.05  # m, grip site to the target's bounding cylinder: "came within a few cm"
GRASP_MIN_STEPS = 3  # consecutive steps of env.is_grasping that count as holding an object
LIFTED_HEIGHT = PUSH_MAX_RISE  # m, lowest point above the table: a raise the push predicate forbids
DISPLACED_MIN = 0.01  # m, horizontal displacement that counts as moving an object (settling is < 1 mm)


@dataclass
class EpisodeTrace:
    """Per-step simulator state of one episode (world frame, metres); row 0 is the settled start."""

    task: str
    target: int  # index of the target in `objects`
    objects: tuple[str, ...]
    radius: np.ndarray  # (n,) footprint radius of each object
    size_z: np.ndarray  # (n,) height of each upright object, bottom to top
    table_z: float  # world height of the table top
    ee: list = field(default_factory=list)  # (3,) grip-site position
    pos: list = field(default_factory=list)  # (n, 3) object body positions
    bottom: list = field(default_factory=list)  # (n,) lowest point above the table
    grasped: list = field(default_factory=list)  # (n,) env.is_grasping
    touched: list = field(default_factory=list)  # (n,) env.gripper_touches
    predicate: list = field(default_factory=list)  # the task's success predicate

    def record(self, ee, pos, bottom, grasped, touched, predicate: bool) -> None:
        self.ee.append(np.asarray(ee, dtype=np.float64).copy())
        self.pos.append(np.asarray(pos, dtype=np.float64).copy())
        self.bottom.append(np.asarray(bottom, dtype=np.float64).copy())
        self.grasped.append(np.asarray(grasped, dtype=bool).copy())
        self.touched.append(np.asarray(touched, dtype=bool).copy())
        self.predicate.append(bool(predicate))

    def __len__(self) -> int:
        return len(self.ee)


def _longest_run(flags: np.ndarray) -> int:
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def target_distance(trace: EpisodeTrace) -> np.ndarray:
    """(T,) distance of the grip site to the target's bounding vertical cylinder at each step."""
    k = trace.target
    ee = np.asarray(trace.ee)
    pos = np.asarray(trace.pos)[:, k]
    low = trace.table_z + np.asarray(trace.bottom)[:, k]
    dxy = np.maximum(np.linalg.norm(ee[:, :2] - pos[:, :2], axis=-1) - float(trace.radius[k]), 0.0)
    dz = np.maximum.reduce([low - ee[:, 2], ee[:, 2] - (low + float(trace.size_z[k])), np.zeros(len(ee))])
    return np.hypot(dxy, dz)


def classify_failure(trace: EpisodeTrace, success: bool) -> str | None:
    """None for a successful episode; otherwise its failure category (see the module doc)."""
    if success:
        return None
    if len(trace) == 0:
        raise ValueError("an empty trace: record the episode's start state first")
    k, task = trace.target, trace.task
    pos = np.asarray(trace.pos)
    bottom = np.asarray(trace.bottom)
    grasped = np.asarray(trace.grasped, dtype=bool)
    touched = np.asarray(trace.touched, dtype=bool)
    moved = np.linalg.norm(pos[:, :, :2] - pos[0, :, :2], axis=-1).max(axis=0)  # (n,)
    others = [i for i in range(pos.shape[1]) if i != k]
    held = grasped[:, k]
    lifted = bool(np.any(held & (bottom[:, k] >= LIFTED_HEIGHT)))

    if task == "push":
        if others and moved[others].max() >= DISPLACED_MIN and moved[others].max() > moved[k]:
            return "wrong_object"
    elif not lifted and any(_longest_run(grasped[:, i]) >= GRASP_MIN_STEPS for i in others):
        return "wrong_object"

    reached = bool(np.any(touched[:, k]) or np.any(target_distance(trace) <= REACH_DISTANCE))
    if not reached:
        return "never_reached"

    if task == "push":
        rise = float(np.max(pos[:, k, 2] - pos[0, k, 2]))
        if (moved[k] >= DISPLACED_MIN or rise > PUSH_MAX_RISE) and not trace.predicate[-1]:
            return "pushed_off_course"
        return "timeout"

    if not lifted:
        return "grasp_failed" if not held[-1] else "timeout"
    if task == "pick":
        return "dropped" if not held[-1] else "timeout"
    # put-down: how did the last grasp end?
    last = int(np.flatnonzero(held)[-1])
    if last < len(held) - 1 and bottom[last + 1, k] > PUTDOWN_REST_TOL:
        return "dropped"
    return "not_placed" if not trace.predicate[-1] else "timeout"
