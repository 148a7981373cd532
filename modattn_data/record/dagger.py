"""Policy in the loop (DAgger): `modattn-data record --policy CKPT --beta B`.

An episode is played like an evaluation episode (`modattn_data.eval.rollout.Rollout`: the seeded
layout, the settling steps, the task's success monitor) with the recording's episode drawn from
``(seed, index)`` (`EpisodeSpec`: task, target, instruction from ``--instructions``). Each control
step:

1. the reactive expert computes its goal for the current state: the frame's ``action``;
2. the policy computes its action from the same observation (`closed_loop.policy_goal`; queried
   every step, so that an action queue or temporal ensembler stays consistent);
3. with probability B the expert's goal is executed, else the policy's (``sim.driver`` says which:
   `DRIVER_EXPERT` / `DRIVER_POLICY`). The draws come from their own generator, seeded from the
   episode's layout seed (`DRIVER_STREAM`), so a recording stays a function of ``(seed, index)``
   and of the policy.

The episode ends (`ENDINGS`) when the task is judged done as `Rollout` judges it (pick and push:
the predicate held `SUCCESS_HOLD` steps; put-down: the predicate at its step cap) -- "done"; at the
per-task step cap (`rollout.MAX_STEPS`, or ``--max-steps``) -- "step_cap"; or when the expert has no
sound action left (`expert.failed`: the target off the table, tipped over, out of reach) --
"no_sound_action", before that step is recorded. Every episode is kept; ``sim.episode_success`` is 1
on all its frames when the task was done.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from modattn_data.contract import DRIVER_EXPERT, DRIVER_POLICY
from modattn_data.errors import ConfigError
from modattn_data.eval.closed_loop import (
    load_policy,
    load_policy_config,
    policy_goal,
    policy_inputs,
    state_size_error,
)
from modattn_data.eval.rollout import EvalEpisode, Rollout
from modattn_data.sim.experts import make_expert
from modattn_data.sim.robots import robot_info

logger = logging.getLogger(__name__)

DRIVER_STREAM = 11  # the driver draws' generator: default_rng([layout seed, DRIVER_STREAM])


@dataclass
class DaggerResult:
    frames: int  # frames recorded
    ending: str  # "done", "step_cap" or "no_sound_action"
    success: bool  # the task was done


def check_policy_fits(cfg) -> None:
    """Refuse a policy the recording cannot drive: it must take cameras the recording renders, at
    the recording's camera size, and this robot's `observation.state` (config.json only)."""
    try:
        config = load_policy_config(cfg.policy)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"--policy {cfg.policy}: cannot read its config.json ({e})") from None
    cams, size, n_state = policy_inputs(config)
    if missing := [c for c in cams if c not in cfg.cameras]:
        raise ConfigError(
            f"the policy takes the cameras {cams}, but this recording renders {list(cfg.cameras)} "
            f"({missing} missing); record with --cameras {' '.join(cams)}"
        )
    if size != cfg.camera_size:
        raise ConfigError(
            f"the policy takes {size}x{size} camera images, but the recording's camera size is "
            f"{cfg.camera_size}x{cfg.camera_size}; record with --camera-size {size}"
        )
    robot_state = robot_info(cfg.robot).arm_dof + 1
    if n_state is not None and n_state != robot_state:
        raise state_size_error(n_state, cfg.robot, robot_state)


class PolicyDriver:
    """One shard's policy (loaded once) and the DAgger episode loop in its scene."""

    def __init__(self, cfg, env, policy, pre, post, cams: list[str]):
        self.cfg, self.env = cfg, env
        self.policy, self.pre, self.post, self.cams = policy, pre, post, cams
        self.rollout = Rollout(env, cfg.cameras, cfg.max_steps)

    @classmethod
    def load(cls, cfg, env, threads: int) -> PolicyDriver:
        """Load `cfg.policy` for the scene `env`; torch uses `threads` cores (the shard's share)."""
        import torch

        torch.set_num_threads(max(1, threads))
        policy, pre, post = load_policy(cfg.policy, cfg.device)
        cams, size, n_state = policy_inputs(policy.config)
        robot_state = len(env.arm_joint_names()) + 1
        if n_state is not None and n_state != robot_state:
            raise state_size_error(n_state, cfg.robot, robot_state)
        logger.info("policy %s (%s) drives with beta %.2f", cfg.policy, policy.config.type, cfg.beta)
        return cls(cfg, env, policy, pre, post, cams)

    def run_episode(self, spec, seed: int, on_step: Callable[[dict, np.ndarray, int], None]) -> DaggerResult:
        """Play episode `spec` on the layout of `seed`; `on_step(obs, expert_goal, driver)` receives
        each recorded step before its action is executed."""
        rollout, env = self.rollout, self.env
        rollout.reset(EvalEpisode(spec.task, spec.target, spec.instruction, seed))
        expert = make_expert(spec.task, env, spec.target, np.random.default_rng(seed))
        self.policy.reset()
        draws = np.random.default_rng([seed, DRIVER_STREAM])
        frames = 0
        while not rollout.done:
            goal = expert.goal()  # reads the state; the expert's failure check runs first
            if expert.failure is not None:
                logger.debug("%s episode ended at step %d: %s", spec.task, rollout.steps, expert.failure)
                return DaggerResult(frames, "no_sound_action", False)
            action, _ = policy_goal(rollout, self.policy, self.pre, self.post, self.cams, spec.instruction)
            expert_drives = bool(draws.random() < self.cfg.beta)
            env.sim.forward()
            on_step(rollout.obs, goal, DRIVER_EXPERT if expert_drives else DRIVER_POLICY)
            frames += 1
            rollout.step(goal if expert_drives else action)
        return DaggerResult(frames, "done" if rollout.success else "step_cap", bool(rollout.success))
