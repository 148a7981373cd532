"""`BCZPolicy`: the BC-Z baseline (Jang et al. 2021) as a LeRobot policy, with ModAttn's inputs and output.

Tensors, per batch of B frames (shapes after LeRobot's preprocessor, which normalises with the
dataset's stats):

* ``observation.images.<camera>`` (B, 3, H, W) float (or (B, 1, 3, H, W)), resized inside the policy
  to (B, 3, S, S), S = ``image_size``;
* ``observation.state`` (B, P): the robot's joint vector (normalised);
* ``task``: B strings, the instructions -> the frozen sentence encoder (`text_encoder.SentenceEncoder`,
  the same one ModAttn uses) -> e (B, E), E = 384 for MiniLM;
* image encoder (`FiLMResNet`): stem conv (B, C0, S/s, S/s) [+ max-pool /2], then per stage k
  ``stage_blocks[k]`` residual blocks of ``stage_channels[k]`` channels, the first one of stride
  ``stage_strides[k]``: (B, C_k, S_k, S_k). In every block
  ``y = relu(FiLM(norm2(conv2(relu(norm1(conv1(x))))), e) + shortcut(x))`` with
  ``FiLM(h, e) = (1 + gamma(e)) * h + beta(e)``, gamma, beta (B, C_k) = a linear map of e per block
  (broadcast over the S_k x S_k positions) — BC-Z's conditioning, after the block's normalisation;
  global average pool -> (B, C_last);
* proprioception MLP: (B, P) -> (B, ``proprio_hidden[-1]``);
* head MLP on [pooled image, proprio] (B, C_last + proprio_hidden[-1]) -> (B, chunk_size * A) ->
  the action chunk (B, chunk_size, A), A = 7 (x, y, z, roll, pitch, yaw, gripper: absolute EE goals),
  normalised; LeRobot's postprocessor un-normalises it.

Language enters only through the FiLM layers. Loss: L1 between the predicted and the dataset's
normalised action chunk ``action`` (B, chunk_size, A), steps past the episode end
(``action_is_pad`` (B, chunk_size)) skipped — the regression loss of ModAttn's controller. ``label.*``
features (ModAttn's supervision) are never read, so the policy trains on datasets with or without them.

Transfer (``lerobot-train --policy.path=CKPT`` on another robot's dataset), as ModAttn's: when the
dataset's ``observation.state`` size P' differs from the checkpoint's P, the config's state feature
becomes (P',) and the proprioception MLP is built for it — its first layer (or, without
``proprio_hidden``, the head's) keeps its fresh initialisation, being the only tensors whose shape
changed; every other tensor is loaded. ``reinit_modules`` (`configuration_bcz.REINIT_GROUPS`) keeps
named parts fresh also when the shapes match; it is applied when the checkpoint is loaded and then
cleared from the config, so the fine-tuned checkpoint loads as it was trained.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from .augment import colour_jitter, crop_images, sample_views
from .configuration_bcz import REINIT_GROUPS, BCZConfig
from .losses import masked_mean
from .modeling_chunk_policy import ChunkPolicy
from .network import _norm, mlp

logger = logging.getLogger(__name__)


class FiLMBlock(nn.Module):
    """ResNet basic block whose second normalisation is followed by FiLM from the sentence embedding."""

    def __init__(self, c_in: int, c_out: int, stride: int, text_dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _norm(c_out)
        self.film = nn.Linear(text_dim, 2 * c_out)  # e -> (gamma, beta)
        self.shortcut = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out))
            if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        gamma, beta = self.film(emb).chunk(2, dim=-1)  # (B, C) each
        h = (1 + gamma)[:, :, None, None] * h + beta[:, :, None, None]
        return F.relu(h + self.shortcut(x))


class FiLMResNet(nn.Module):
    """(B, 3, S, S) image, (B, E) sentence embedding -> (B, C_last) pooled features."""

    def __init__(self, cfg: BCZConfig, text_dim: int):
        super().__init__()
        k = cfg.stem_kernel
        stem: list[nn.Module] = [nn.Conv2d(3, cfg.stem_channels, k, cfg.stem_stride, k // 2, bias=False),
                                 _norm(cfg.stem_channels), nn.ReLU(inplace=True)]
        if cfg.stem_pool:
            stem.append(nn.MaxPool2d(3, 2, 1))
        self.stem = nn.Sequential(*stem)
        blocks = []
        c_in = cfg.stem_channels
        for c, n, s in zip(cfg.stage_channels, cfg.stage_blocks, cfg.stage_strides, strict=True):
            for i in range(n):
                blocks.append(FiLMBlock(c_in, c, s if i == 0 else 1, text_dim))
                c_in = c
        self.blocks = nn.ModuleList(blocks)
        self.out_dim = c_in

    def forward(self, img: Tensor, emb: Tensor) -> Tensor:
        x = self.stem(img)
        for block in self.blocks:
            x = block(x, emb)
        return x.mean(dim=(2, 3))


class BCZNet(nn.Module):
    """FiLM-ResNet image encoder + proprioception MLP + head MLP -> (B, chunk_size * action_dim)."""

    def __init__(self, cfg: BCZConfig, state_dim: int, action_dim: int, text_dim: int):
        super().__init__()
        self.vision = FiLMResNet(cfg, text_dim)
        self.proprio = mlp(state_dim, cfg.proprio_hidden[:-1], cfg.proprio_hidden[-1], cfg.dropout) \
            if cfg.proprio_hidden else nn.Identity()
        proprio_dim = cfg.proprio_hidden[-1] if cfg.proprio_hidden else state_dim
        self.head = mlp(self.vision.out_dim + proprio_dim, cfg.head_hidden, cfg.chunk_size * action_dim, cfg.dropout)

    def forward(self, image: Tensor, lang: Tensor, state: Tensor) -> Tensor:
        feat = self.vision(image, lang)  # (B, C_last)
        prop = F.gelu(self.proprio(state)) if not isinstance(self.proprio, nn.Identity) else state
        return self.head(torch.cat([feat, prop], dim=-1))

    def film_layers(self) -> list[nn.Linear]:
        return [b.film for b in self.vision.blocks]


class BCZPolicy(ChunkPolicy, PreTrainedPolicy):
    """BC-Z as a LeRobot policy (see the module docstring for its tensors and loss; the behaviour it
    shares with ModAttn, `modeling_chunk_policy.ChunkPolicy`'s)."""

    config_class = BCZConfig
    name = "bcz"

    def __init__(self, config: BCZConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        self._fill_state_from_dataset(config, dataset_meta)
        config.validate_features()
        config.validate_action_execution()
        self.config = config
        text = self._setup_inputs(config, dataset_stats)
        state_dim = config.robot_state_feature.shape[0]
        self.action_dim = config.action_feature.shape[0]
        self.net = BCZNet(config, state_dim, self.action_dim, text.dim)
        self.reset()

    def _group_prefixes(self, name: str) -> list[str]:
        """state_dict prefixes of a `reinit_modules` name (VISION, PROPRIO, HEAD)."""
        return list(REINIT_GROUPS[name])

    # -- forward ----------------------------------------------------------------------------------
    def _run(self, batch: dict, image: Tensor | None = None) -> Tensor:
        """The normalised action chunk (B, chunk_size, action_dim) for a preprocessed batch (its
        camera image, or `image` (B, 3, image_size, image_size) in its place)."""
        img, lang, state = self._inputs(batch, image)
        out = self.net(img, lang, state)
        return out.view(img.shape[0], self.config.chunk_size, self.action_dim)

    def augment(self, img: Tensor) -> Tensor:
        """Training augmentation of (B, 3, S, S) normalised images (`modattn_train.augment`): a random
        shift / crop per sample, colour jitter in pixel units."""
        cfg = self.config
        if cfg.augment_shift > 0 or cfg.augment_crop_scale < 1:
            scale, x0, y0 = sample_views(img.shape[0], img.shape[-1], cfg.augment_shift, cfg.augment_crop_scale,
                                         device=img.device)
            img = crop_images(img, *(t.to(img.dtype) for t in (scale, x0, y0)))
        if cfg.augment_colour > 0 and self._image_stats is not None:
            img = colour_jitter(img, cfg.augment_colour, *self._pixel_units(img.device))
        return img

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: L1 on the normalised action chunk (padded steps skipped), and metrics."""
        image = None
        if self.training and self.config.uses_augmentation:
            image = self.augment(self._image(batch))
        pred = self._run(batch, image)  # (B, chunk, A)
        target = batch[ACTION]  # (B, chunk, A)
        if target.dim() == 2:  # (B, A): chunk_size 1
            target = target.unsqueeze(1)
        pad = batch.get("action_is_pad")
        valid = ~pad if pad is not None else torch.ones(target.shape[:2], dtype=torch.bool, device=target.device)
        loss = masked_mean((pred - target).abs(), valid)
        return loss, {"l1": loss.item()}

    # -- inference --------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The (B, chunk_size, action_dim) normalised action chunk."""
        self.eval()
        return self._run(batch)
