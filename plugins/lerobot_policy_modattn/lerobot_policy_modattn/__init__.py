"""LeRobot discovers third-party policies by distribution name (`lerobot_policy_*`) and imports it:
this import registers `--policy.type=modattn` (the code lives in `modattn_train`)."""

from modattn_train import ModAttnConfig

__all__ = ["ModAttnConfig"]
