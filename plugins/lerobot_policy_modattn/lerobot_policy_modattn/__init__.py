"""LeRobot discovers third-party plugins by distribution name (`lerobot_policy_*`) and imports them:
this import registers `--policy.type=modattn` and the BC-Z baseline `--policy.type=bcz` (the code lives
in `modattn_train`) and `--env.type=modattn`, the simulated scene for `lerobot-eval` (in `modattn_data.eval.lerobot_env`)."""

from modattn_data.eval.lerobot_env import ModAttnEnvConfig
from modattn_train import BCZConfig, ModAttnConfig

__all__ = ["BCZConfig", "ModAttnConfig", "ModAttnEnvConfig"]
