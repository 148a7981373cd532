"""Pre/post-processing for ModAttn: LeRobot's standard pipeline (rename -> batch -> device -> normalise;
unnormalise -> cpu), with every statistic taken from the dataset's stats (no constants in code).

Images are resized to the preset's size inside the policy, after normalisation, so a 224 px dataset
feeds the `small` preset unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_modattn import ModAttnConfig


def make_modattn_pre_post_processors(
    config: ModAttnConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
