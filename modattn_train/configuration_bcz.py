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

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from .configuration_modattn import _DECAY_SPAN, SCHEDULERS, TEXT_ENCODERS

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
class BCZConfig(PreTrainedConfig):
    """BC-Z (Jang et al. 2021) as the ModAttn paper's baseline: FiLM-conditioned ResNet + MLP head.

    Inputs: one camera (``image_key``, default: the dataset's first image feature), ``observation.state``,
    the frame's ``task`` string. Output: ``action`` as a chunk of ``chunk_size`` absolute EE goals,
    trained with an L1 loss on the normalised chunk (padded steps skipped), as ModAttn's controller.
    """

    # Input / output structure (as ModAttn's).
    n_obs_steps: int = 1
    chunk_size: int = 10
    n_action_steps: int = 10  # actions of each predicted chunk that select_action plays before predicting again
    # ACT-style temporal ensembling (LeRobot's ACTTemporalEnsembler); needs n_action_steps=1. None: off.
    temporal_ensemble_coeff: float | None = None
    image_key: str | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # Architecture (None = the preset's value).
    preset: str = "small"
    image_size: int | None = None
    stem_kernel: int | None = None
    stem_channels: int | None = None
    stem_stride: int | None = None
    stem_pool: bool | None = None  # 3x3 / stride-2 max-pool after the stem (ResNet's)
    stage_channels: list[int] | None = None
    stage_blocks: list[int] | None = None  # residual blocks per stage; each block has its own FiLM layer
    stage_strides: list[int] | None = None  # stride of each stage's first block
    proprio_hidden: list[int] | None = None  # MLP on observation.state
    head_hidden: list[int] | None = None  # MLP from [pooled image features, proprio features] to the chunk
    dropout: float = 0.0

    # Training-time image augmentation (modattn_train/augment.py; off at 0 / 1, never at inference).
    augment_shift: float = 0.0  # random shift up to this fraction of the image side (border pixels repeat)
    augment_crop_scale: float = 1.0  # random square crop of side in [augment_crop_scale, 1], resized back
    augment_colour: float = 0.0  # per-sample brightness, contrast, saturation factors in [1 - x, 1 + x]

    # Language encoder: the same choices as ModAttn's ("minilm": the packaged all-MiniLM-L6-v2; "clip":
    # a local CLIP text encoder folder). Never downloaded.
    text_encoder: str = "minilm"
    text_encoder_path: str | None = None
    freeze_text_encoder: bool = True

    # Transfer (--policy.path=CKPT on another robot's dataset): parts of the network (REINIT_GROUPS:
    # VISION, PROPRIO, HEAD) that keep their fresh initialisation instead of the checkpoint's tensors.
    # Applied once, when the checkpoint is loaded, and then cleared from the config, so the fine-tuned
    # checkpoint (evaluation, `lerobot-train --resume`) loads the weights it was trained to. The state
    # encoder is re-created anyway when observation.state changes size.
    reinit_modules: list[str] = field(default_factory=list)

    # Training preset (as ModAttn's: Adam(W), lr 1e-4, constant or cosine schedule).
    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 1e-4
    scheduler: str = "constant"
    scheduler_final_lr_ratio: float = 0.05

    def __post_init__(self):
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                setattr(self, key, list(value) if isinstance(value, list) else value)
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
        if self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(f"unknown text_encoder {self.text_encoder!r}; valid: {', '.join(TEXT_ENCODERS)}")
        if self.text_encoder == "clip" and not self.text_encoder_path:
            raise ValueError(
                "text_encoder=clip needs --policy.text_encoder_path=<local folder of a CLIP model> "
                "(nothing is downloaded)"
            )
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"unknown scheduler {self.scheduler!r}; valid: {', '.join(SCHEDULERS)}")
        if self.n_obs_steps != 1:
            raise ValueError(f"BC-Z uses the current observation only; got n_obs_steps={self.n_obs_steps}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1; got {self.chunk_size}")
        self.validate_action_execution()
        if not 0.0 <= self.augment_shift < 0.5:
            raise ValueError(f"augment_shift must be in [0, 0.5) (a fraction of the image side); got {self.augment_shift}")
        if not 0.0 < self.augment_crop_scale <= 1.0:
            raise ValueError(f"augment_crop_scale must be in (0, 1] (1: no crop); got {self.augment_crop_scale}")
        if not 0.0 <= self.augment_colour < 1.0:
            raise ValueError(f"augment_colour must be in [0, 1); got {self.augment_colour}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1); got {self.dropout}")
        bad = [n for n in self.reinit_modules if n not in REINIT_GROUPS]
        if bad:
            raise ValueError(f"reinit_modules: unknown module(s) {bad}; valid: {sorted(REINIT_GROUPS)}")

    def validate_action_execution(self) -> None:
        """n_action_steps and temporal ensembling (checked again when a policy is built, since an
        evaluation may set them on a loaded config)."""
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be between 1 and chunk_size ({self.chunk_size})"
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                f"temporal_ensemble_coeff={self.temporal_ensemble_coeff} predicts a chunk every step and plays "
                f"the ensembled action, so it needs n_action_steps=1 (got {self.n_action_steps}): add "
                "--policy.n_action_steps=1"
            )

    @property
    def total_stride(self) -> int:
        s = self.stem_stride * (2 if self.stem_pool else 1)
        for x in self.stage_strides:
            s *= x
        return s

    @property
    def uses_augmentation(self) -> bool:
        return self.augment_shift > 0 or self.augment_crop_scale < 1 or self.augment_colour > 0

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        if self.scheduler == "constant":
            return None
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=0,
            num_decay_steps=_DECAY_SPAN,  # LeRobot shrinks it to the run's --steps
            peak_lr=self.optimizer_lr,
            decay_lr=self.optimizer_lr * self.scheduler_final_lr_ratio,
        )

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("BC-Z needs a camera: the dataset has no observation.images.* feature")
        if self.image_key is not None and self.image_key not in self.image_features:
            raise ValueError(
                f"image_key {self.image_key!r} is not an image feature; available: {list(self.image_features)}"
            )
        if self.robot_state_feature is None:
            raise ValueError("BC-Z needs observation.state (the robot's joint vector) among the inputs")
        if self.action_feature is None:
            raise ValueError("BC-Z needs an 'action' output feature")

    @property
    def camera_key(self) -> str:
        return self.image_key or next(iter(self.image_features))

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
