"""modattn_train: the ModAttn policy as a LeRobot plugin (`--policy.type=modattn`).

Importing this package registers the config with LeRobot; the policy and processor classes are found
by LeRobot's naming convention (configuration_modattn -> modeling_modattn / processor_modattn).
"""

from .configuration_modattn import PRESETS, ModAttnConfig

__all__ = ["PRESETS", "ModAttnConfig"]
