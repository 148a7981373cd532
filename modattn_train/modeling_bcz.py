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
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .augment import colour_jitter, crop_images, pixel_units, sample_views
from .configuration_bcz import REINIT_GROUPS, BCZConfig
from .losses import masked_mean
from .network import _norm, mlp
from .text_encoder import SentenceEncoder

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


class BCZPolicy(PreTrainedPolicy):
    """BC-Z as a LeRobot policy (see the module docstring for its tensors and loss)."""

    config_class = BCZConfig
    name = "bcz"

    def __init__(self, config: BCZConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        self._fill_state_from_dataset(config, dataset_meta)
        config.validate_features()
        config.validate_action_execution()
        self.config = config
        text = SentenceEncoder(config.text_encoder, config.text_encoder_path, frozen=config.freeze_text_encoder)
        if config.freeze_text_encoder:
            object.__setattr__(self, "_text_encoder", text)  # not a submodule: not saved, stays on CPU
        else:
            self.text_encoder = text
        state_dim = config.robot_state_feature.shape[0]
        self.action_dim = config.action_feature.shape[0]
        self.net = BCZNet(config, state_dim, self.action_dim, text.dim)
        # pixel units for colour jitter: LeRobot's unnormaliser with the camera's dataset stats
        cam_stats = (dataset_stats or {}).get(config.camera_key)
        self._image_stats = {config.camera_key: cam_stats} if cam_stats else None
        self._pixel_affine = None
        if config.augment_colour > 0 and self._image_stats is None:
            logger.warning("augment_colour is set but there are no dataset stats for %s: colour jitter is off",
                           config.camera_key)
        self._ensembler = None
        if config.temporal_ensemble_coeff is not None:
            from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

            self._ensembler = ACTTemporalEnsembler(config.temporal_ensemble_coeff, config.chunk_size)
        self.reset()

    # -- transfer ---------------------------------------------------------------------------------
    @staticmethod
    def _fill_state_from_dataset(config: BCZConfig, meta) -> None:
        """Re-create the state encoder's input size when the dataset's robot has another
        observation.state size than the checkpoint the config comes from (transfer)."""
        config._transferred_from_state_dim = None
        st = meta.features.get(OBS_STATE) if meta is not None else None
        if st is None or not config.input_features or OBS_STATE not in config.input_features:
            return
        old = config.input_features[OBS_STATE].shape[0]
        if old != st["shape"][0]:
            logger.info("transfer: the dataset's robot has %d state dims, the checkpoint's %d; "
                        "re-creating the proprioception encoder (PROPRIO)", st["shape"][0], old)
            config.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=tuple(st["shape"]))
            config._transferred_from_state_dim = old

    @staticmethod
    def _group_prefixes(name: str) -> list[str]:
        """state_dict prefixes of a `reinit_modules` name (VISION, PROPRIO, HEAD)."""
        return list(REINIT_GROUPS[name])

    @classmethod
    def _load_as_safetensor(cls, model: "BCZPolicy", model_file: str, map_location: str, strict: bool):
        """Load weights, keeping fresh the tensors whose shape changed (PROPRIO on transfer) and those
        of `reinit_modules`, which is then cleared (it applies to this one load)."""
        from safetensors.torch import load_file

        state = load_file(model_file, device="cpu")
        own = model.state_dict()
        reinit = [p for n in model.config.reinit_modules for p in model._group_prefixes(n)]
        dropped = [k for k in state
                   if (k in own and own[k].shape != state[k].shape) or any(k.startswith(p) for p in reinit)]
        for k in dropped:
            state.pop(k)
        missing, unexpected = model.load_state_dict(state, strict=False)
        missing = [k for k in missing if k not in dropped]
        if missing or unexpected:
            logger.warning("checkpoint keys missing: %s; unexpected: %s", missing, unexpected)
        if dropped:
            logger.info("kept fresh weights for %d tensors: %s", len(dropped), sorted({k.rsplit('.', 2)[0] for k in dropped}))
        if model.config.reinit_modules:
            logger.info("re-initialised %s; reinit_modules cleared, so the fine-tuned checkpoint loads as trained",
                        ", ".join(model.config.reinit_modules))
            model.config.reinit_modules = []
        return model

    # -- LeRobot API ------------------------------------------------------------------------------
    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self):
        """Start a new episode: empty the action queue and the temporal ensemble."""
        self._action_queue = deque([], maxlen=self.config.n_action_steps)
        if getattr(self, "_ensembler", None) is not None:
            self._ensembler.reset()

    # -- forward ----------------------------------------------------------------------------------
    def _text(self) -> SentenceEncoder:
        return self._text_encoder if self.config.freeze_text_encoder else self.text_encoder

    def _image(self, batch: dict) -> Tensor:
        """The camera image of a preprocessed batch, (B, 3, image_size, image_size), normalised."""
        cfg = self.config
        img = batch[cfg.camera_key]
        if img.dim() == 5:  # (B, T, C, H, W) with n_obs_steps = 1
            img = img[:, -1]
        if img.shape[-1] != cfg.image_size or img.shape[-2] != cfg.image_size:
            img = F.interpolate(img, size=(cfg.image_size, cfg.image_size), mode="bilinear",
                                align_corners=False, antialias=True)
        return img

    def _run(self, batch: dict, image: Tensor | None = None) -> Tensor:
        """The normalised action chunk (B, chunk_size, action_dim) for a preprocessed batch (its
        camera image, or `image` (B, 3, image_size, image_size) in its place)."""
        img = self._image(batch) if image is None else image
        state = batch[OBS_STATE]
        if state.dim() == 3:
            state = state[:, -1]
        task = batch.get("task")
        if task is None:
            raise KeyError("the batch has no 'task' (the language instruction)")
        if isinstance(task, str):
            task = [task] * img.shape[0]
        lang = self._text()(list(task)).to(device=img.device, dtype=img.dtype)  # (B, E)
        out = self.net(img, lang, state.to(img.dtype))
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
            if self._pixel_affine is None or self._pixel_affine[0] != str(img.device):
                cam = cfg.camera_key
                self._pixel_affine = (str(img.device), *pixel_units(
                    cam, cfg.image_features[cam], cfg.normalization_mapping, self._image_stats, img.device))
            img = colour_jitter(img, cfg.augment_colour, self._pixel_affine[1], self._pixel_affine[2])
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

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The (B, action_dim) normalised action for this step: ``n_action_steps`` actions of each
        chunk from a queue, or with ``temporal_ensemble_coeff`` a new chunk every step, ensembled
        (LeRobot's `ACTTemporalEnsembler`)."""
        self.eval()
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_action_chunk(batch))
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
