"""One expert episode in the scene: reset to a seeded layout, run the expert, judge success.

The recorder and the benchmarks share this loop. `on_step` receives each control step's data
*before* the action is applied (observation → action), with simulator ground truth read after
`sim.forward()` so that body positions match the joint positions (see design.md).

With `noise` (`modattn_data.sim.noise`, DART) the arm executes the expert's goal plus a seeded
perturbation, while `on_step` still receives the expert's clean goal for the observed state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from modattn_data.sim.experts import make_expert
from modattn_data.sim.noise import GoalPerturbation, NoiseSpec
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.scene import ModAttnTableEnv
from modattn_data.sim.tasks import TaskMonitor

SETTLE_STEPS = 5
NOISE_STREAM = 7  # the perturbations' generator: SeedSequence([layout seed, NOISE_STREAM])


@dataclass
class EpisodeResult:
    success: bool
    num_frames: int
    target: str
    task: str
    seed: int
    layout: list[dict]
    final_state: dict = field(default_factory=dict)
    plan_info: dict = field(default_factory=dict)


def reset_episode(env: ModAttnTableEnv, seed: int) -> dict:
    """Reset the scene to the layout drawn from `seed`; returns the first observation."""
    env.layout_rng = np.random.default_rng(seed)
    obs = env.reset()
    return obs


def run_expert_episode(
    env: ModAttnTableEnv,
    task: str,
    target: str,
    seed: int,
    on_step: Callable[[dict, np.ndarray], None] | None = None,
    max_extra_steps: int = 0,
    noise: NoiseSpec | None = None,
) -> EpisodeResult:
    obs = reset_episode(env, seed)
    # Let the objects settle on the table while the arm holds its pose (not recorded).
    hold = make_expert(task, env, target).hold_action()
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(hold)
    expert = make_expert(task, env, target, np.random.default_rng(seed))
    monitor = TaskMonitor(task, target).start(env)
    target_index = OBJECT_NAMES.index(target)
    perturb = GoalPerturbation(noise, np.random.default_rng([seed, NOISE_STREAM])) if noise else None
    n = 0
    while not expert.done():
        goal = expert.goal()
        if on_step is not None:
            env.sim.forward()
            on_step(obs, goal)
        executed = goal
        if perturb is not None:
            near = np.linalg.norm(env.grip_site_pos_world() - env.object_pos_world()[target_index]) < noise.calm_radius
            executed = perturb.apply(goal, calm=near)
        obs, _, _, _ = env.step(expert.to_controller(executed))
        monitor.update(env)
        n += 1
    return EpisodeResult(
        success=monitor.success,
        num_frames=n,
        target=target,
        task=task,
        seed=seed,
        layout=[{"name": p.name, "x": p.x, "y": p.y, "yaw": p.yaw} for p in env.layout],
        final_state=dict(monitor.last, max_rise=monitor.max_rise),
        plan_info=expert.plan.info,
    )
