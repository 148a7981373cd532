"""`BCZConfig`: the BC-Z baseline's configuration, registered with LeRobot as ``bcz``.

BC-Z (Jang et al., CoRL 2021): a ResNet image encoder whose residual blocks are FiLM-conditioned on
the instruction's sentence embedding, then an MLP to the action. Here it takes the same inputs and
gives the same output as ModAttn (one camera, ``observation.state``, the ``task`` string -> a chunk
of ``chunk_size`` absolute EE goals), with the same frozen sentence encoder, so the two compare on
the same recordings. ``label.*`` features are not used.

One flag picks the architecture size: ``--policy.preset=paper`` (ResNet-18-like: 7x7/64/s2 stem +
max-pool, 4 stages of 2 blocks, 64-128-256-512 channels, at 224 px; for GPUs) or
``--policy.preset=small`` (5x5/16/s2 stem, 3 stages of 1 block, 16-32-64 channels, at 128 px; trains
on 2 CPU cores). Any architecture field left at ``None`` takes the preset's value; a field set on the
command line wins. The resolved values are what `save_pretrained` writes.

Transfer to another robot: ``--policy.path=CKPT`` with that robot's dataset. When the dataset's
``observation.state`` has another size than the checkpoint's, the state encoder (``PROPRIO``) is
re-created for it and every other tensor is loaded; ``--policy.reinit_modules=["PROPRIO"]``
re-initialises it also when the size is the same (``reinit_modules``: ``VISION``, ``PROPRIO``,
``HEAD``, see `REINIT_GROUPS`). Nothing is frozen: the whole network is fine-tuned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs import PreTrainedConfig

from .configuration_chunk_policy import ChunkPolicyConfig

# Parts of the network that `reinit_modules` names, and the state_dict prefixes of each.
REINIT_GROUPS: dict[str, tuple[str, ...]] = {
    "VISION": ("net.vision.",),  # the FiLM-ResNet, FiLM layers included
    "PROPRIO": ("net.proprio.",),  # the observation.state MLP
    "HEAD": ("net.head.",),  # the MLP to the action chunk
}

PRESETS: dict[str, dict] = {
    # ResNet-18 layout (He et al. 2016) as BC-Z uses it: 7x7/64/s2 stem, 3x3/s2 max-pool, four stages
    # of two basic blocks (64, 128, 256, 512 channels), global average pool; 224 px input.
    "paper": {
        "image_size": 224,
        "stem_kernel": 7,
        "stem_channels": 64,
        "stem_stride": 2,
        "stem_pool": True,
        "stage_channels": [64, 128, 256, 512],
        "stage_blocks": [2, 2, 2, 2],
        "stage_strides": [1, 2, 2, 2],
        "proprio_hidden": [256, 128],
        "head_hidden": [256, 256],
    },
    # 2-CPU-core preset: 128 px, 5x5/16/s2 stem, three single-block stages (16, 32, 64 channels,
    # stride 2 each): 128 -> 64 -> 32 -> 16 -> 8 px feature map.
    "small": {
        "image_size": 128,
        "stem_kernel": 5,
        "stem_channels": 16,
        "stem_stride": 2,
        "stem_pool": False,
        "stage_channels": [16, 32, 64],
        "stage_blocks": [1, 1, 1],
        "stage_strides": [2, 2, 2],
        "proprio_hidden": [128, 64],
        "head_hidden": [256, 256],
    },
}


@PreTrainedConfig.register_subclass("bcz")
@dataclass
class BCZConfig(ChunkPolicyConfig):
    """BC-Z (Jang et al. 2021) as the ModAttn paper's baseline: FiLM-conditioned ResNet + MLP head.

    Inputs: one camera (``image_key``, default: the dataset's first image feature), ``observation.state``,
    the frame's ``task`` string. Output: ``action`` as a chunk of ``chunk_size`` absolute EE goals,
    trained with an L1 loss on the normalised chunk (padded steps skipped), as ModAttn's controller.
    The fields BC-Z shares with ModAttn (action execution, augmentation, text encoder, transfer,
    optimiser) are `configuration_chunk_policy.ChunkPolicyConfig`'s; ``reinit_modules`` names `REINIT_GROUPS`.
    """

    policy_title: ClassVar[str] = "BC-Z"
    presets: ClassVar[dict[str, dict]] = PRESETS

    # Architecture (None = the preset's value; image_size and proprio_hidden are the base's).
    stem_kernel: int | None = None
    stem_channels: int | None = None
    stem_stride: int | None = None
    stem_pool: bool | None = None  # 3x3 / stride-2 max-pool after the stem (ResNet's)
    stage_channels: list[int] | None = None
    stage_blocks: list[int] | None = None  # residual blocks per stage; each block has its own FiLM layer
    stage_strides: list[int] | None = None  # stride of each stage's first block
    head_hidden: list[int] | None = None  # MLP from [pooled image features, proprio features] to the chunk

    def __post_init__(self):
        super().__post_init__()
        if not (len(self.stage_channels) == len(self.stage_blocks) == len(self.stage_strides)) or not self.stage_channels:
            raise ValueError(
                "stage_channels, stage_blocks and stage_strides must be non-empty and of the same length; got "
                f"{self.stage_channels}, {self.stage_blocks}, {self.stage_strides}"
            )
        for name in ("stage_channels", "stage_blocks", "stage_strides"):
            if any(int(v) < 1 for v in getattr(self, name)):
                raise ValueError(f"{name} must be >= 1 each; got {getattr(self, name)}")
        if self.stem_kernel < 1 or self.stem_channels < 1 or self.stem_stride < 1:
            raise ValueError("stem_kernel, stem_channels and stem_stride must be >= 1")
        if self.image_size < self.total_stride:
            raise ValueError(
                f"image_size {self.image_size} is smaller than the encoder's total stride {self.total_stride}"
            )
        bad = [n for n in self.reinit_modules if n not in REINIT_GROUPS]
        if bad:
            raise ValueError(f"reinit_modules: unknown module(s) {bad}; valid: {sorted(REINIT_GROUPS)}")

    @property
    def total_stride(self) -> int:
        s = self.stem_stride * (2 if self.stem_pool else 1)
        for x in self.stage_strides:
            s *= x
        return s
