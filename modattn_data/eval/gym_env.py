"""The scene as a Gymnasium environment, so that LeRobot's own `lerobot-eval` can roll policies out.

    lerobot-eval --policy.path=CKPT --env.type=modattn --env.robot=panda --env.task=pick \\
        --eval.n_episodes=10 --eval.batch_size=1 --policy.device=cpu

Observations follow LeRobot's env conventions (`preprocess_observation`): ``pixels`` is a dict of
uint8 HxWx3 camera images, ``agent_pos`` the joint vector + gripper opening (the recorder's
``observation.state``). The action is the recorder's: the absolute grip-site goal
``[x, y, z, roll, pitch, yaw, gripper]`` in the robot base frame. ``task_description()`` is the
episode's instruction; ``info["is_success"]`` is the task predicate of `modattn_data.sim.tasks`.
Episodes are drawn like `modattn-data eval`'s (held-out layouts and, by default, phrasings):
``reset(seed=i)`` gives evaluation episode `i` of the env's base ``seed`` (tasks cycle with `i`), and a
reset without a seed the next episode.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from modattn_data.eval.closed_loop import MAX_STEPS, SUCCESS_HOLD
from modattn_data.sim.robots import robot_info
from modattn_data.sim.tasks import TASK_NAMES

GYM_ID = "modattn/Table-v0"


class ModAttnGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        robot: str = "panda",
        task: str = "all",
        camera_size: int = 224,
        cameras: tuple[str, ...] | list[str] = ("workspace",),
        instructions: str = "eval",
        seed: int = 0,
        render_mode: str = "rgb_array",
        max_steps: int | None = None,
        render_samples: int = 0,
    ):
        from modattn_data.sim.scene import make_env

        info = robot_info(robot)  # ValueError listing the valid names
        if task not in (*TASK_NAMES, "all"):
            raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}, all")
        self.robot = info.name
        self.tasks = TASK_NAMES if task == "all" else (task,)
        self.cameras = tuple(cameras)
        self.instructions = instructions
        self.render_mode = render_mode
        self.max_steps = max_steps
        # LeRobot's rollout bound; each episode also ends at its own task's cap (`modattn-data eval`'s)
        self._max_episode_steps = max_steps or max(MAX_STEPS[t] for t in self.tasks)
        self._seed = seed
        self._episode = 0
        self.env = make_env(info.name, camera_size=camera_size, cameras=self.cameras, render_samples=render_samples)
        n_state = len(self.env.arm_joint_names()) + 1
        img = gym.spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({c: img for c in self.cameras}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (n_state,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)
        self.task = self.tasks[0]
        self.target = ""
        self.instruction = ""
        self._monitor = None
        self._obs = None
        self._steps = 0
        self._held = 0

    # LeRobot reads these through `env.call(...)`.
    def task_description(self) -> str:
        return self.instruction

    def _observation(self, obs: dict) -> dict:
        state = np.concatenate([self.env.arm_qpos(), [self.env.gripper_opening()]]).astype(np.float32)
        return {
            "pixels": {c: np.ascontiguousarray(obs[f"{c}_image"]) for c in self.cameras},
            "agent_pos": state,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        from modattn_data.eval.closed_loop import draw_eval_episode
        from modattn_data.sim.episode import SETTLE_STEPS, reset_episode
        from modattn_data.sim.experts import make_expert
        from modattn_data.sim.tasks import TaskMonitor

        super().reset(seed=seed)
        if seed is not None:  # LeRobot passes one seed per episode: it picks the episode
            self._episode = int(seed)
        self.task, self.target, self.instruction, layout_seed = draw_eval_episode(
            self._seed, self._episode, self.tasks, self.instructions
        )
        self._episode += 1
        obs = reset_episode(self.env, layout_seed)
        hold = make_expert(self.task, self.env, self.target).hold_action()
        for _ in range(SETTLE_STEPS):
            obs, _, _, _ = self.env.step(hold)
        self._monitor = TaskMonitor(self.task, self.target).start(self.env)
        self._obs = obs
        self._steps = self._held = 0
        return self._observation(obs), {"task": self.task, "target": self.target, "is_success": False}

    def step(self, action):
        from modattn_data.sim.experts import ScriptedExpert

        goal = np.asarray(action, dtype=np.float64).reshape(-1)
        if goal.shape != (7,):
            raise ValueError(f"action must be the 7-d goal [x, y, z, roll, pitch, yaw, gripper]; got shape {goal.shape}")
        obs, _, _, _ = self.env.step(ScriptedExpert.to_controller(goal))
        self._monitor.update(self.env)
        self._obs = obs
        self._steps += 1
        self._held = self._held + 1 if self._monitor.success else 0
        truncated = self._steps >= (self.max_steps or MAX_STEPS[self.task])
        # as in `modattn-data eval`: pick and push succeed once the predicate has held for
        # SUCCESS_HOLD steps (the episode ends there); put-down is judged when its time is up
        if self.task == "putdown":
            success = truncated and bool(self._monitor.success)
        else:
            success = self._held >= SUCCESS_HOLD
        return self._observation(obs), float(success), success, truncated and not success, {"is_success": success}

    def render(self):
        return None if self._obs is None else np.ascontiguousarray(self._obs[f"{self.cameras[0]}_image"])

    def close(self):
        self.env.close()


def register() -> None:
    if GYM_ID not in gym.registry:
        gym.register(GYM_ID, entry_point="modattn_data.eval.gym_env:ModAttnGymEnv")


register()
