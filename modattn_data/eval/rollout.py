"""The evaluation episode: the one rollout loop behind `modattn-data eval` and the Gymnasium /
`lerobot-eval` env (`modattn_data.eval.gym_env`).

An evaluation episode is drawn from ``(seed, index)`` alone (`draw_eval_episode`: task, target,
instruction and layout seed, disjoint from every recorded episode), or given a task, target and
sentence in the layout of that index (`file_episode`, an instructions file's line). `Rollout` plays it in a scene:

* ``reset(episode)`` — the seeded layout, then `SETTLE_STEPS` steps holding the arm's pose while the
  objects settle (as the recorder does), then the task's success monitor starts;
* ``images()`` / ``state()`` — the observation: uint8 HxWx3 camera images and the recorder's
  ``observation.state`` (arm joints + gripper opening);
* ``step(goal)`` — one control step towards an absolute grip-site goal
  ``[x, y, z, roll, pitch, yaw, gripper]`` in the robot base frame (the recorder's action);
* ``success`` / ``truncated`` / ``done`` — pick and push succeed once the task predicate has held for
  `SUCCESS_HOLD` consecutive steps (the episode ends there); put-down is judged when its time is up.
  Each task has its own step cap (`MAX_STEPS`) unless ``max_steps`` overrides it.
* ``trace`` / ``failure`` — the simulator state after the settling and after every step
  (`modattn_data.eval.failures.EpisodeTrace`: grip site, objects, grasp and contact flags, the
  predicate), and, once a failed episode is done, its failure category (`classify_failure`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modattn_data.errors import ConfigError
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.tasks import TASK_NAMES

EVAL_SEED_OFFSET = 1_000_000  # evaluation layouts never coincide with recorded ones
MAX_STEPS = {"pick": 200, "push": 220, "putdown": 320}
SUCCESS_HOLD = 10  # pick/push end once the predicate has held for this many steps
JUDGED_AT_END = ("putdown",)  # tasks whose success is the predicate at the end of the episode


@dataclass(frozen=True)
class EvalEpisode:
    task: str
    target: str
    instruction: str
    layout_seed: int
    synonym: str | None = None  # the synonym that names the target in `instruction` (--synonyms)


def draw_eval_episode(seed: int, index: int, tasks: tuple[str, ...], split: str,
                      synonyms: dict[str, tuple[str, ...]] | None = None) -> EvalEpisode:
    """Evaluation episode `index` of base `seed` (tasks cycle with `index`), from (seed, index) alone
    and disjoint from every recorded episode's seeds; `split` picks the instruction phrasings.

    `synonyms` ({object: synonyms}, `modattn_data.eval.language.read_synonyms_file`): the
    instruction names the target by one of its synonyms, drawn from its own stream of (seed, index),
    in place of the template's object phrase; task, target, layout and the rest of the sentence are
    those of the episode without synonyms. A target without synonyms keeps its phrase."""
    from modattn_data.sim.instructions import generate

    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown or not tasks:
        raise ConfigError(f"unknown tasks {unknown}; valid tasks: {', '.join(TASK_NAMES)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, EVAL_SEED_OFFSET + index]))
    task = tasks[index % len(tasks)]
    target = OBJECT_NAMES[int(rng.integers(len(OBJECT_NAMES)))]
    phrase = None
    if synonyms and synonyms.get(target):
        options = synonyms[target]
        pick = np.random.default_rng(np.random.SeedSequence([seed, EVAL_SEED_OFFSET + index, 1]))
        phrase = options[int(pick.integers(len(options)))]
    instruction = generate(task, target, rng, split=split, object_phrase=phrase)
    return EvalEpisode(task, target, instruction, eval_layout_seed(seed, index), phrase)


def eval_layout_seed(seed: int, index: int) -> int:
    """The layout seed of evaluation episode `index` of base `seed` (whatever its task or instruction)."""
    return int(np.random.SeedSequence([seed, EVAL_SEED_OFFSET + index, 0]).generate_state(1)[0])


def file_episode(seed: int, index: int, task: str, target: str, sentence: str) -> EvalEpisode:
    """Evaluation episode `index` with a given task, target and sentence (an instructions file's
    line): the layout of `draw_eval_episode(seed, index, ...)`, the sentence unchanged."""
    if task not in TASK_NAMES:
        raise ConfigError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
    if target not in OBJECT_NAMES:
        raise ConfigError(f"unknown object {target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
    return EvalEpisode(task, target, sentence, eval_layout_seed(seed, index))


class _ContactFlags:
    """Every object's ``env.is_grasping`` and ``env.gripper_touches`` in one pass over the contacts
    (the same geom groups robosuite checks: a grasp is a contact of a geom of each finger-pad group
    with the object, a touch one of any gripper contact geom)."""

    def __init__(self, env):
        m = env.sim.model
        gripper = env.robots[0].gripper["right"] if isinstance(env.robots[0].gripper, dict) else env.robots[0].gripper
        ids = lambda names: {m.geom_name2id(g) for g in names}  # noqa: E731
        self.env = env
        self.left = ids(gripper.important_geoms["left_fingerpad"])
        self.right = ids(gripper.important_geoms["right_fingerpad"])
        self.gripper = ids(gripper.contact_geoms)
        self.owner = {g: i for i, n in enumerate(OBJECT_NAMES) for g in ids(env.objects[n].contact_geoms)}

    def flags(self) -> tuple[np.ndarray, np.ndarray]:
        """(grasped, touched), each (n_objects,) bool, OBJECT_NAMES order."""
        n = len(OBJECT_NAMES)
        left, right, touched = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        d = self.env.sim.data
        for c in d.contact[: d.ncon]:
            for g, o in ((int(c.geom1), int(c.geom2)), (int(c.geom2), int(c.geom1))):
                i = self.owner.get(o)
                if i is None:
                    continue
                touched[i] |= g in self.gripper
                left[i] |= g in self.left
                right[i] |= g in self.right
        return left & right, touched


class Rollout:
    """Plays evaluation episodes in a `ModAttnTableEnv` (see the module doc)."""

    def __init__(self, env, cameras: tuple[str, ...] | list[str], max_steps: int | None = None):
        self.env = env
        self.cameras = tuple(cameras)
        self.max_steps = max_steps
        self.episode: EvalEpisode | None = None
        self.obs: dict | None = None
        self.steps = 0
        self.held = 0  # consecutive steps the task predicate has held
        self._monitor = None
        self.trace = None
        self._contacts = None

    def reset(self, episode: EvalEpisode) -> None:
        from modattn_data.sim.episode import SETTLE_STEPS, reset_episode
        from modattn_data.sim.experts import make_expert
        from modattn_data.sim.tasks import TaskMonitor

        self.episode = episode
        obs = reset_episode(self.env, episode.layout_seed)
        hold = make_expert(episode.task, self.env, episode.target).hold_action()
        for _ in range(SETTLE_STEPS):
            obs, _, _, _ = self.env.step(hold)
        self._monitor = TaskMonitor(episode.task, episode.target).start(self.env)
        self.obs = obs
        self.steps = self.held = 0
        self._start_trace()

    def _start_trace(self) -> None:
        from modattn_data.eval.failures import EpisodeTrace
        from modattn_data.sim.scene import TABLE_TOP_Z

        env = self.env
        self.trace = EpisodeTrace(
            task=self.episode.task,
            target=OBJECT_NAMES.index(self.episode.target),
            objects=tuple(OBJECT_NAMES),
            radius=np.array([env.footprint_radius(n) for n in OBJECT_NAMES]),
            size_z=np.array([env.object_height(n) for n in OBJECT_NAMES]),
            table_z=float(TABLE_TOP_Z),
        )
        self._table_z = float(TABLE_TOP_Z)
        if self._contacts is None:
            self._contacts = _ContactFlags(env)
        self._bottom_offset = np.array([env.object_bottom_offset(n) for n in OBJECT_NAMES])
        self._record()

    def _record(self) -> None:
        """Append the current simulator state to `trace` (what `classify_failure` reads)."""
        env = self.env
        pos = env.object_pos_world()
        self.trace.record(
            ee=env.grip_site_pos_world(),
            pos=pos,
            bottom=pos[:, 2] - self._bottom_offset - self._table_z,  # as env.object_bottom_z
            **dict(zip(("grasped", "touched"), self._contacts.flags(), strict=True)),
            predicate=self._monitor.success,
        )

    # -- observation ---------------------------------------------------------------------------
    def images(self) -> dict[str, np.ndarray]:
        """{camera: uint8 (H, W, 3) image} of the current step."""
        return {c: np.ascontiguousarray(self.obs[f"{c}_image"]) for c in self.cameras}

    def state(self) -> np.ndarray:
        """The recorder's `observation.state`: arm joint angles + gripper opening, float32."""
        return np.concatenate([self.env.arm_qpos(), [self.env.gripper_opening()]]).astype(np.float32)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(grip-site position, target object position) in the robot base frame, metres, from the
        simulator (after `sim.forward()`, so bodies match the joints)."""
        self.env.sim.forward()
        ee = self.env.world_to_base(self.env.grip_site_pos_world())
        target = self.env.world_to_base(self.env.object_pos_world()[OBJECT_NAMES.index(self.episode.target)])
        return ee, target

    # -- stepping and judging -----------------------------------------------------------------
    @property
    def step_cap(self) -> int:
        return self.max_steps or MAX_STEPS[self.episode.task]

    def step(self, goal) -> None:
        """One control step towards the absolute goal `[x, y, z, roll, pitch, yaw, gripper]`."""
        from modattn_data.sim.experts import ScriptedExpert

        if self.episode is None:
            raise RuntimeError("reset() the rollout before stepping it")
        goal = np.asarray(goal, dtype=np.float64).reshape(-1)
        if goal.shape != (7,):
            raise ValueError(f"action must be the 7-d goal [x, y, z, roll, pitch, yaw, gripper]; got shape {goal.shape}")
        self.obs, _, _, _ = self.env.step(ScriptedExpert.to_controller(goal))
        self._monitor.update(self.env)
        self.steps += 1
        self.held = self.held + 1 if self._monitor.success else 0
        self._record()

    @property
    def truncated(self) -> bool:
        return self.steps >= self.step_cap

    @property
    def success(self) -> bool:
        if self.episode.task in JUDGED_AT_END:
            return self.truncated and bool(self._monitor.success)
        return self.held >= SUCCESS_HOLD

    @property
    def done(self) -> bool:
        return self.success or self.truncated

    @property
    def end_state(self) -> dict:
        """The task predicate's terms at the current step (`TaskMonitor`): ``height`` (m, the
        target's lowest point above the table), ``moved`` (m, horizontal), ``tilt`` and ``turn``
        (rad), ``grasped``, ``touched``, and ``max_rise`` (m, the highest lift so far) — after the
        episode, which term of the predicate failed."""
        if self._monitor is None:
            raise RuntimeError("reset() the rollout before reading its state")
        state = {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v)) for k, v in self._monitor.last.items()}
        return {**state, "max_rise": float(self._monitor.max_rise)}

    @property
    def failure(self) -> str | None:
        """The failure category of a finished, failed episode (`modattn_data.eval.failures`);
        None while it runs and for a success."""
        from modattn_data.eval.failures import classify_failure

        if self.episode is None or not self.done:
            return None
        return classify_failure(self.trace, self.success)
