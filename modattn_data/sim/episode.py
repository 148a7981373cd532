"""One expert episode in the scene: reset to a seeded layout, run the expert, judge success.

The recorder and the benchmarks share this loop. `on_step` receives each control step's data
*before* the action is applied (observation → action), with simulator ground truth read after
`sim.forward()` so that body positions match the joint positions (see design.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from modattn_data.sim.experts import make_expert
from modattn_data.sim.scene import ModAttnTableEnv
from modattn_data.sim.tasks import TaskMonitor

SETTLE_STEPS = 5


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
) -> EpisodeResult:
    obs = reset_episode(env, seed)
    # Let the objects settle on the table while the arm holds its pose (not recorded).
    hold = make_expert(task, env, target).hold_action()
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(hold)
    expert = make_expert(task, env, target, np.random.default_rng(seed))
    monitor = TaskMonitor(task, target).start(env)
    n = 0
    while not expert.done():
        goal = expert.goal()
        if on_step is not None:
            env.sim.forward()
            on_step(obs, goal)
        obs, _, _, _ = env.step(expert.to_controller(goal))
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
