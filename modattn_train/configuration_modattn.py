"""`ModAttnConfig`: the ModAttn policy's configuration, registered with LeRobot as ``modattn``.

One flag picks the architecture size: ``--policy.preset=paper`` (the paper's image encoder at 224 px,
28x28 grid, 192-d, 8 heads; for GPUs) or ``--policy.preset=small`` (16-32-channel CNN at
128 px, 16x16 grid, 64-d; trains on 2 CPU cores). Any field left at ``None`` takes the preset's value; a
field set on the command line wins over the preset. The resolved values are what `save_pretrained` writes, so a
checkpoint never depends on the preset table of the code that loads it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import ClassVar

from lerobot.configs import PreTrainedConfig

from .configuration_chunk_policy import ChunkPolicyConfig
from .state_history import validate_offsets

PRESETS: dict[str, dict] = {
    # Paper, "Network Architectures": Tab. image encoder (7x7/64/s1, 3x3/128/s2, 3x3/256/s2, 3x3/256/s2,
    # 3 ResBlocks of 256), 224x224 -> 28x28x192; Tab. joint encoder (256, 128, 192); Tab. position
    # decoder (128, out); Tab. controller (2048, 1024, 256, out); 8 heads of 192 dims.
    "paper": {
        "image_size": 224,
        "cnn_kernels": [7, 3, 3, 3],
        "cnn_channels": [64, 128, 256, 256],
        "cnn_strides": [1, 2, 2, 2],
        "cnn_res_blocks": 3,
        "dim_model": 192,
        "n_heads": 8,
        "dim_feedforward": 768,
        "proprio_hidden": [256, 128],
        "decoder_hidden": 128,
        "controller_hidden": [2048, 1024, 256],
    },
    # 2-CPU-core preset: 128 px -> 16x16 grid (8 px patches), 16/32/32-channel CNN, 64-d tokens.
    # (The earlier 96 px / 12x12 version, with learned positions, localised targets worse: docs/policy.md.)
    "small": {
        "image_size": 128,
        "cnn_kernels": [5, 3, 3],
        "cnn_channels": [16, 32, 32],
        "cnn_strides": [2, 2, 2],
        "cnn_res_blocks": 1,
        "dim_model": 64,
        "n_heads": 4,
        "dim_feedforward": 128,
        "proprio_hidden": [128, 64],
        "decoder_hidden": 64,
        "controller_hidden": [256, 256],
    },
}

ATTENTION_LOSSES = ("mse", "ce")
POSITION_ENCODINGS = ("fourier", "learned")
ENCODER_GROUPS = ("VISION", "LANGUAGE", "PROPRIO")


@PreTrainedConfig.register_subclass("modattn")
@dataclass
class ModAttnConfig(ChunkPolicyConfig):
    """ModAttn (Zhou et al., CoRL 2022): supervised attention + hierarchical modularity.

    Inputs: one camera (``image_key``, default: the dataset's first image feature), ``observation.state``
    (the robot's joint vector: the only robot-specific input), the frame's ``task`` string (the language
    instruction). Output: ``action`` as a chunk of ``chunk_size`` absolute EE goals.
    The module graph (hierarchy spec) is the labelled dataset's (``label.valid``'s feature info), else
    the paper's (`modattn_data.hierarchy.default_hierarchy`); it is stored in ``hierarchy_json``, with
    the label sizes and object names, so that a checkpoint is self-contained. The fields ModAttn
    shares with BC-Z (action execution, augmentation, text encoder, optimiser, ``reinit_modules``)
    are `configuration_chunk_policy.ChunkPolicyConfig`'s; the policy's augmentation moves the
    label.*_uv targets with the image.
    """

    policy_title: ClassVar[str] = "ModAttn"
    presets: ClassVar[dict[str, dict]] = PRESETS

    # Architecture (None = the preset's value; image_size and proprio_hidden are the base's).
    cnn_kernels: list[int] | None = None
    cnn_channels: list[int] | None = None
    cnn_strides: list[int] | None = None
    cnn_res_blocks: int | None = None
    dim_model: int | None = None
    n_heads: int | None = None
    dim_feedforward: int | None = None
    decoder_hidden: int | None = None
    controller_hidden: list[int] | None = None

    # 2-D position of the image tokens: "fourier" (projected (u, v) + sin/cos features; default) or
    # "learned" (one embedding per row and column)
    position_encoding: str = "fourier"
    position_frequencies: int = 4

    # The module graph and the LANG decoder's classes (filled from the dataset when left empty).
    hierarchy_json: str | None = None
    target_names: list[str] | None = None
    label_dims: dict[str, int] | None = None  # regression targets and their sizes (label.ee_pos: 3, ...)
    class_targets: list[str] | None = None  # integer targets decoded by a classifier (label.target_index)

    # Supervised attention (paper Eq. 2).
    supervised_attention: bool = True
    attention_loss: str = "mse"  # "mse": (M_ij - 1)^2 ; "ce": -log M_ij
    attention_loss_weight: float = 1.0
    attention_heads: str = "split"  # "split": each supervision pair of a module owns some heads; "mean": all heads
    attention_patch_neighbors: int = 0  # image pairs: supervise the mass of the (2r+1)^2 patch block
    task_loss_weight: float = 1.0  # decoders of the intermediate modules (LANG, TAR3D, ...)
    action_loss_weight: float = 1.0  # the controller (CTRL)

    # Hierarchical modularity (paper Alg. 1): stage k trains the losses of modules 1..k.
    hierarchical: bool = True
    curriculum_patience: int = 3  # validation rounds without improvement = plateau
    curriculum_min_delta: float = 0.01  # relative improvement that counts as progress
    curriculum_min_delta_abs: float = 1e-3  # ... and absolute (a loss creeping towards 0 has plateaued)
    curriculum_min_steps: int = 50  # no plateau decision before this many steps in a stage
    curriculum_max_steps: int = 3000  # step budget of a stage: advance even without a plateau
    curriculum_window: int = 50  # steps per round when no held-out eval loss is available

    # Modules that read a classifier parent (LANG) as its decoded class only: a learned embedding of
    # its class probabilities in place of its slot, in their query and keys (network.ClassEmbedding).
    class_readers: list[str] = field(default_factory=list)
    # Whether the class_readers also attend to the sentence's token and to the slots of modules they
    # do not declare as inputs. False masks those keys out: readers whose inputs are classifiers or
    # readers (TAR2D, TAR3D) then see the instruction only through the decoded class, so two
    # sentences naming the same object give them the same inputs.
    class_readers_see_language: bool = True

    # Proprioceptive history (modattn_train/state_history.py): frame offsets k (e.g. [5, 15, 30, 60]);
    # the proprioception token also encodes s_t - s_{t-k} for each. Empty: the current state only.
    state_history: list[int] = field(default_factory=list)

    # Transfer: freeze named modules (module names of the spec or VISION, LANGUAGE, PROPRIO; also the
    # names `reinit_modules` takes). The proprioception encoder is re-created automatically when the
    # joint count changes.
    freeze_modules: list[str] = field(default_factory=list)

    def __post_init__(self):
        super().__post_init__()
        if not (len(self.cnn_kernels) == len(self.cnn_channels) == len(self.cnn_strides)):
            raise ValueError(
                "cnn_kernels, cnn_channels and cnn_strides must have the same length; got "
                f"{self.cnn_kernels}, {self.cnn_channels}, {self.cnn_strides}"
            )
        if self.image_size % self.grid_stride != 0:
            raise ValueError(
                f"image_size {self.image_size} must be a multiple of the CNN's total stride {self.grid_stride}"
            )
        if self.dim_model % self.n_heads != 0:
            raise ValueError(f"dim_model {self.dim_model} must be divisible by n_heads {self.n_heads}")
        if self.position_encoding not in POSITION_ENCODINGS:
            raise ValueError(
                f"unknown position_encoding {self.position_encoding!r}; valid: {', '.join(POSITION_ENCODINGS)}"
            )
        if self.attention_loss not in ATTENTION_LOSSES:
            raise ValueError(
                f"unknown attention_loss {self.attention_loss!r}; valid: {', '.join(ATTENTION_LOSSES)}"
            )
        if self.attention_heads not in ("split", "mean"):
            raise ValueError(f"attention_heads must be 'split' or 'mean'; got {self.attention_heads!r}")
        if self.attention_patch_neighbors < 0:
            raise ValueError("attention_patch_neighbors must be >= 0")
        if self.curriculum_patience < 1 or self.curriculum_window < 1:
            raise ValueError("curriculum_patience and curriculum_window must be >= 1")
        if not self.class_readers_see_language and not self.class_readers:
            raise ValueError("class_readers_see_language=false masks the sentence out of the class_readers' keys: "
                             "name the modules in class_readers (e.g. [\"TAR2D\",\"TAR3D\"]) or leave it out")
        if self.hierarchy_json is not None:
            json.loads(self.hierarchy_json)  # fail early on a malformed spec
        self.state_history = list(self.state_history)
        validate_offsets(self.state_history)

    @property
    def grid_stride(self) -> int:
        s = 1
        for x in self.cnn_strides:
            s *= x
        return s

    @property
    def grid_size(self) -> int:
        return self.image_size // self.grid_stride

