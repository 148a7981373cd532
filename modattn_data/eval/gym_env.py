"""The scene as a Gymnasium environment, so that LeRobot's own `lerobot-eval` can roll policies out.

    lerobot-eval --policy.path=CKPT --env.type=modattn --env.robot=panda --env.task=pick \\
        --eval.n_episodes=10 --eval.batch_size=1 --policy.device=cpu

Observations follow LeRobot's env conventions (`preprocess_observation`): ``pixels`` is a dict of
uint8 HxWx3 camera images, ``agent_pos`` the joint vector + gripper opening (the recorder's
``observation.state``). The action is the recorder's: the absolute grip-site goal
``[x, y, z, roll, pitch, yaw, gripper]`` in the robot base frame. ``task_description`` (an
attribute, which LeRobot 0.6 reads with ``env.call`` and 0.7 with ``getattr``) is the episode's
instruction; ``info["is_success"]`` is the task predicate of `modattn_data.sim.tasks`.
Episodes are drawn like `modattn-data eval`'s (held-out layouts and, by default, phrasings):
``reset(seed=i)`` gives evaluation episode `i` of the env's base ``seed`` (tasks cycle with `i`), and a
reset without a seed the next episode. The episode itself (settling, step caps, success rules) is
`modattn_data.eval.rollout.Rollout`, the loop `modattn-data eval` runs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from modattn_data.contract import CAMERA_VIEWS, DEFAULT_CAMERA_VIEW, INSTRUCTION_SPLITS
from modattn_data.errors import ConfigError
from modattn_data.eval.rollout import MAX_STEPS, Rollout, draw_eval_episode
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
        camera_view: str = DEFAULT_CAMERA_VIEW,
    ):
        from modattn_data.sim.scene import make_env

        try:
            info = robot_info(robot)
        except ValueError as e:  # lists the valid names
            raise ConfigError(str(e)) from None
        if task not in (*TASK_NAMES, "all"):
            raise ConfigError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}, all")
        if instructions not in INSTRUCTION_SPLITS:
            raise ConfigError(f"unknown instructions {instructions!r}; valid: {', '.join(INSTRUCTION_SPLITS)}")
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
        if camera_view not in CAMERA_VIEWS:
            raise ConfigError(f"unknown camera view {camera_view!r}; valid: {', '.join(CAMERA_VIEWS)}")
        self.env = make_env(info.name, camera_size=camera_size, cameras=self.cameras, render_samples=render_samples,
                            camera_view=camera_view)
        n_state = len(self.env.arm_joint_names()) + 1
        img = gym.spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({c: img for c in self.cameras}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (n_state,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)
        self.rollout = Rollout(self.env, self.cameras, max_steps)
        self.task = self.tasks[0]
        self.target = ""
        self.instruction = ""

    @property
    def task_description(self) -> str:
        """The episode's instruction: the policy's language input."""
        return self.instruction

    def _observation(self) -> dict:
        return {"pixels": self.rollout.images(), "agent_pos": self.rollout.state()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # LeRobot passes one seed per episode: it picks the episode
            self._episode = int(seed)
        episode = draw_eval_episode(self._seed, self._episode, self.tasks, self.instructions)
        self._episode += 1
        self.task, self.target, self.instruction = episode.task, episode.target, episode.instruction
        self.rollout.reset(episode)
        return self._observation(), {"task": self.task, "target": self.target, "is_success": False}

    def step(self, action):
        self.rollout.step(action)
        success = self.rollout.success
        truncated = self.rollout.truncated and not success
        return self._observation(), float(success), success, truncated, {"is_success": success}

    def render(self):
        return None if self.rollout.obs is None else self.rollout.images()[self.cameras[0]]

    def close(self):
        self.env.close()


def register() -> None:
    if GYM_ID not in gym.registry:
        # No OrderEnforcing wrapper, so that `task_description` is an attribute of what gym.make returns.
        gym.register(GYM_ID, entry_point="modattn_data.eval.gym_env:ModAttnGymEnv", order_enforce=False)


register()
