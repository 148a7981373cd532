"""LeRobot discovers third-party plugins by distribution name (`lerobot_policy_*`) and imports them:
this import registers `--policy.type=modattn` (the code lives in `modattn_train`) and
`--env.type=modattn`, the simulated scene for `lerobot-eval` (in `modattn_data.eval.lerobot_env`)."""

from modattn_data.eval.lerobot_env import ModAttnEnvConfig
from modattn_train import ModAttnConfig

__all__ = ["ModAttnConfig", "ModAttnEnvConfig"]
