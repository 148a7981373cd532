"""Pre/post-processing for the BC-Z baseline: the same LeRobot pipeline as ModAttn's
(`processor_modattn`: rename -> batch -> device -> normalise; unnormalise -> cpu), every statistic from
the dataset's stats. The instruction is embedded inside the policy (as ModAttn does), and the image is
resized there to ``image_size``, after normalisation.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_bcz import BCZConfig


def make_bcz_pre_post_processors(
    config: BCZConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
