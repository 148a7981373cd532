"""`--env.type=modattn`: the simulated scene as a LeRobot environment (for `lerobot-eval`).

Registered when LeRobot imports its plugins (the `lerobot_policy_modattn` distribution imports this
module), so that

    lerobot-eval --policy.path=CKPT --env.type=modattn --env.robot=panda --env.task=pick \\
        --env.camera_size=128 --eval.n_episodes=10 --eval.batch_size=1 --policy.device=cpu

rolls a checkpoint out with LeRobot's own evaluation loop (success rate, rewards, videos). The
camera size must be the one the policy was trained on. Importing this module is cheap: the scene
(robosuite, MuJoCo) is only built when LeRobot creates the environment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from modattn_data.contract import (
    CAMERA_SIZE_BOUNDS,
    CAMERA_VIEWS,
    DEFAULT_CAMERA_VIEW,
    INSTRUCTION_SPLITS,
    RENDER_SAMPLES,
    TASK_NAMES,
)
from modattn_data.errors import ConfigError
from modattn_data.sim.robots import ROBOTS, robot_info

GYM_ID = "modattn/Table-v0"  # the id `modattn_data.eval.gym_env` registers
GYM_ENTRY_POINT = "modattn_data.eval.gym_env:ModAttnGymEnv"

# LeRobot makes the env with `gym.make(gym_id)` and reads the episode's instruction from its
# `task_description` attribute: register the id here, where LeRobot's plugin import reaches (the
# entry point is a string, so nothing heavy is imported until the env is made), without the
# OrderEnforcing wrapper, which would hide that attribute.
if GYM_ID not in gym.registry:
    gym.register(GYM_ID, entry_point=GYM_ENTRY_POINT, order_enforce=False)


@EnvConfig.register_subclass("modattn")
@dataclass
class ModAttnEnvConfig(EnvConfig):
    # pick, push, putdown or all (episodes cycle through the three)
    task: str | None = "all"
    fps: int = 20
    robot: str = "panda"
    camera_size: int = 224
    cameras: list[str] = field(default_factory=lambda: ["workspace"])
    # instruction phrasings: eval (held out from training), train or all
    instructions: str = "eval"
    seed: int = 0
    # cap on control steps per episode (default: per task, as `modattn-data eval`)
    episode_length: int | None = None
    # anti-aliasing samples per pixel; what the training data was recorded with (0 unless changed)
    render_samples: int = 0
    # pose of the workspace camera (framed or wide); what the training data was recorded with
    camera_view: str = DEFAULT_CAMERA_VIEW
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        try:
            info = robot_info(self.robot)
        except ValueError:
            raise ConfigError(f"unknown --env.robot {self.robot!r}; valid robots: {', '.join(ROBOTS)}") from None
        self.robot = info.name
        if self.task not in (*TASK_NAMES, "all"):
            raise ConfigError(f"unknown --env.task {self.task!r}; valid tasks: {', '.join(TASK_NAMES)}, all")
        if self.instructions not in INSTRUCTION_SPLITS:
            raise ConfigError(f"--env.instructions must be one of {', '.join(INSTRUCTION_SPLITS)}, got {self.instructions!r}")
        if self.render_samples not in RENDER_SAMPLES:
            raise ConfigError(f"--env.render_samples must be one of {RENDER_SAMPLES}, got {self.render_samples}")
        if self.camera_view not in CAMERA_VIEWS:
            raise ConfigError(f"--env.camera_view must be one of {', '.join(CAMERA_VIEWS)}, got {self.camera_view!r}")
        lo, hi = CAMERA_SIZE_BOUNDS
        if not lo <= self.camera_size <= hi:
            raise ConfigError(f"--env.camera_size must be between {lo} and {hi} pixels, got {self.camera_size}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(info.arm_dof + 1,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in self.cameras:
            key = f"pixels/{cam}"
            self.features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(self.camera_size, self.camera_size, 3))
            self.features_map[key] = f"{OBS_IMAGES}.{cam}"

    @property
    def package_name(self) -> str:
        return "modattn_data.eval.gym_env"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "robot": self.robot,
            "task": self.task,
            "camera_size": self.camera_size,
            "cameras": tuple(self.cameras),
            "instructions": self.instructions,
            "seed": self.seed,
            "max_steps": self.episode_length,
            "render_samples": self.render_samples,
            "camera_view": self.camera_view,
        }
