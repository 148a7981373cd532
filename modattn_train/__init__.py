"""modattn_train: the ModAttn policy as a LeRobot plugin (`--policy.type=modattn`), and the BC-Z
baseline (`--policy.type=bcz`).

Importing this package registers both configs with LeRobot; the policy and processor classes are found
by LeRobot's naming convention (configuration_modattn -> modeling_modattn / processor_modattn,
configuration_bcz -> modeling_bcz / processor_bcz).
"""

from .configuration_bcz import BCZConfig
from .configuration_modattn import PRESETS, ModAttnConfig

__all__ = ["PRESETS", "BCZConfig", "ModAttnConfig"]
