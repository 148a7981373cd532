"""What differs between the LeRobot releases in pyproject.toml's range, read from LeRobot's public
configs (never from its internals).

`lerobot-train` tracks experiments with Weights & Biases up to LeRobot 0.6 (``--wandb.*``, off by
default) and with Trackio from 0.7 (``--trackio.*``, on by default). `tracking_off()` is the option
that turns tracking off on the installed release:

    lerobot-train ... $(python -c "from modattn_data.lerobot_compat import tracking_off; print(tracking_off())")
"""

from __future__ import annotations

import dataclasses
import functools


@functools.cache
def tracking_off() -> str:
    """The `lerobot-train` option that disables experiment tracking on the installed LeRobot."""
    from lerobot.configs.train import TrainPipelineConfig

    fields = {f.name for f in dataclasses.fields(TrainPipelineConfig)}
    return "--trackio.enable=false" if "trackio" in fields else "--wandb.enable=false"
