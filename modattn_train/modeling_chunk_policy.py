"""`ChunkPolicy`: the behaviour ModAttn and the BC-Z baseline share (configured by
`configuration_chunk_policy.ChunkPolicyConfig`): the frozen sentence encoder, the camera image at the
preset's size, colour jitter in pixel units, object names swapped in training sentences
(`instruction_augment`), the action queue or ACT-style temporal ensembling, and
loading a checkpoint onto another robot, where tensors whose shape changed, or named in
``reinit_modules``, keep their fresh initialisation.
"""

from __future__ import annotations

import logging
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from modattn_data.errors import ConfigError

from .augment import pixel_units
from .configuration_chunk_policy import ChunkPolicyConfig
from .instruction_augment import NameSwap
from .text_encoder import SentenceEncoder

logger = logging.getLogger(__name__)


class ChunkPolicy:
    """The behaviour ModAttn and BC-Z share, mixed in before LeRobot's `PreTrainedPolicy`
    (``class ModAttnPolicy(ChunkPolicy, PreTrainedPolicy)``). The policy calls `_setup_inputs` in its
    ``__init__`` (once its config is complete), builds its network, calls `reset`, and names the
    state_dict prefixes of each of its `reinit_modules` groups in `_group_prefixes`."""

    config: ChunkPolicyConfig
    # state_dict prefixes of optional parts a checkpoint may lack (they keep their initialisation,
    # which leaves the checkpoint's behaviour unchanged); ModAttn: its state-history encoder
    optional_prefixes: tuple[str, ...] = ()

    # -- construction -----------------------------------------------------------------------------
    def _setup_inputs(self, config: ChunkPolicyConfig, dataset_stats: dict | None) -> SentenceEncoder:
        """The sentence encoder (a submodule only when it is trained), the camera's stats for colour
        jitter, the temporal ensembler. Returns the sentence encoder."""
        text = SentenceEncoder(config.text_encoder, config.text_encoder_path, frozen=config.freeze_text_encoder)
        if config.freeze_text_encoder:
            object.__setattr__(self, "_text_encoder", text)  # not a submodule: not saved, stays on CPU
        else:
            self.text_encoder = text
        cam_stats = (dataset_stats or {}).get(config.camera_key)
        self._image_stats = {config.camera_key: cam_stats} if cam_stats else None
        self._pixel_affine = None
        if config.augment_colour > 0 and self._image_stats is None:
            logger.warning("augment_colour is set but there are no dataset stats for %s: colour jitter is off",
                           config.camera_key)
        self._name_swap = None
        if config.augment_names and config.augment_names_prob > 0:
            self._name_swap = NameSwap(config.augment_names, config.augment_names_prob)
        self._ensembler = None
        if config.temporal_ensemble_coeff is not None:
            from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

            self._ensembler = ACTTemporalEnsembler(config.temporal_ensemble_coeff, config.chunk_size)
        return text

    @staticmethod
    def _fill_state_from_dataset(config: ChunkPolicyConfig, meta) -> None:
        """Re-create the state encoder's input size when the dataset's robot has another
        observation.state size than the checkpoint the config comes from (transfer); the old size is
        kept in ``config._transferred_from_state_dim`` (None when nothing changed)."""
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

    def _group_prefixes(self, name: str) -> list[str]:
        """state_dict prefixes of a `reinit_modules` name."""
        raise NotImplementedError

    # -- loading a checkpoint ---------------------------------------------------------------------
    @staticmethod
    def _load_tensors(model: ChunkPolicy, model_file: str) -> list[str]:
        """Load a checkpoint's tensors into `model`, except those whose shape changed (PROPRIO on
        transfer) and those of `reinit_modules`, which keep their fresh initialisation. Returns the
        keys kept fresh."""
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
        added = [k for k in missing if k.startswith(model.optional_prefixes)]
        if added:
            logger.info("parts added to a checkpoint without them keep their initialisation: %s",
                        sorted({k.rsplit('.', 2)[0] for k in added}))
            missing = [k for k in missing if k not in added]
        if missing or unexpected:
            logger.warning("checkpoint keys missing: %s; unexpected: %s", missing, unexpected)
        if dropped:
            logger.info("kept fresh weights for %d tensors: %s", len(dropped), sorted({k.rsplit('.', 2)[0] for k in dropped}))
        return dropped

    @staticmethod
    def _clear_reinit(model: ChunkPolicy) -> None:
        """`reinit_modules` is an instruction for the load that starts a fine-tune: cleared, so that
        the fine-tuned checkpoint (evaluation, lerobot-train --resume) loads the tensors it was trained to."""
        if model.config.reinit_modules:
            logger.info("re-initialised %s; reinit_modules cleared, so the fine-tuned checkpoint loads as trained",
                        ", ".join(model.config.reinit_modules))
            model.config.reinit_modules = []

    @classmethod
    def _load_as_safetensor(cls, model: ChunkPolicy, model_file: str, map_location: str, strict: bool):
        cls._load_tensors(model, model_file)
        cls._clear_reinit(model)
        return model

    # -- LeRobot API ------------------------------------------------------------------------------
    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self):
        """Start a new episode: empty the action queue and the temporal ensemble."""
        self._action_queue = deque([], maxlen=self.config.n_action_steps)
        if getattr(self, "_ensembler", None) is not None:
            self._ensembler.reset()

    # -- inputs -----------------------------------------------------------------------------------
    def _text(self) -> SentenceEncoder:
        return self._text_encoder if self.config.freeze_text_encoder else self.text_encoder

    def _image(self, batch: dict) -> Tensor:
        """The camera image of a preprocessed batch, (B, 3, image_size, image_size), normalised."""
        cfg = self.config
        img = batch[cfg.camera_key]  # (B, 3, H, W), or (B, 1, 3, H, W)
        if img.dim() == 5:  # (B, T, C, H, W) with n_obs_steps = 1
            img = img[:, -1]
        if img.shape[-1] != cfg.image_size or img.shape[-2] != cfg.image_size:
            img = F.interpolate(img, size=(cfg.image_size, cfg.image_size), mode="bilinear",
                                align_corners=False, antialias=True)
        return img

    def _inputs(self, batch: dict, image: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """The network's inputs from a preprocessed batch: the image (B, 3, image_size, image_size) (the
        batch's camera image, or `image` in its place), the instructions' sentence embeddings (B, E) (in
        training, of the sentences with their object names maybe swapped: ``augment_names``) and the
        state (B, P), on the image's device and dtype."""
        img = self._image(batch) if image is None else image
        state = batch[OBS_STATE]
        if state.dim() == 3:  # (B, T, P) with n_obs_steps = 1
            state = state[:, -1]
        task = batch.get("task")
        if task is None:
            raise KeyError("the batch has no 'task' (the language instruction)")
        if isinstance(task, str):
            task = [task] * img.shape[0]
        if self.training and self._name_swap is not None:
            task = self._name_swap(list(task))
        lang = self._text()(list(task)).to(device=img.device, dtype=img.dtype)
        return img, lang, state.to(img.dtype)

    def _pixel_units(self, device) -> tuple[Tensor, Tensor]:
        """Per-channel (3,) ``scale`` and ``offset`` with pixels = input * scale + offset: the camera's
        normalisation, read off LeRobot's own unnormaliser step built with the dataset's stats (every
        LeRobot normalisation mode is a per-channel affine map)."""
        if self._pixel_affine is None or self._pixel_affine[0] != str(device):
            cam = self.config.camera_key
            try:
                scale, offset = pixel_units(cam, self.config.image_features[cam], self.config.normalization_mapping,
                                            self._image_stats, device)
            except ValueError as e:
                raise ConfigError(str(e)) from None
            self._pixel_affine = (str(device), scale, offset)
        return self._pixel_affine[1], self._pixel_affine[2]

    # -- inference --------------------------------------------------------------------------------
    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The (B, action_dim) normalised action for this step. With ``temporal_ensemble_coeff``: a new
        chunk every step, the action the exponentially weighted average of every chunk's prediction
        for this step (LeRobot's `ACTTemporalEnsembler`); otherwise ``n_action_steps`` actions of each
        chunk from a queue."""
        self.eval()
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_action_chunk(batch))
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
