"""`ModAttnPolicy`: LeRobot policy for ModAttn (supervised attention + hierarchical modularity).

The model, per frame (B frames in a batch; shapes after LeRobot's preprocessor):

* inputs: ``observation.images.<camera>`` (B, 3, H, W) float, normalised with the dataset's stats
  and resized to ``image_size``; ``observation.state`` (B, S) the robot's joints (normalised);
  ``task`` (B strings) the instruction; with ``state_history``, also the state's differences to the
  states k frames back (B, H * S), from the dataset in training and kept by `select_action` at run
  time (`state_history`).
* tokens (`network.ModAttnNet`): G*G image patches (G = ``grid_size``), one language token, one
  proprioception token (plus the history's encoding, with ``state_history``), one register slot per module of the hierarchy spec: N = G*G + 2 + M tokens
  of ``dim_model`` dims. Each module's slot is a query over all N tokens; its attention map is
  (B, heads, N) and its decoder reads the slot.
* outputs: per module the decoded slot: LANG logits (B, n_objects), TAR2D / EE2D uv (B, 2),
  TAR3D / EE3D / DISP positions (B, 3) (normalised with the label stats), CTRL an action chunk
  (B, chunk_size * action_dim) (normalised actions; LeRobot's postprocessor un-normalises it).

Losses (`compute_losses`), one total per module; the curriculum (paper Alg. 1) sums the totals of the
modules trained so far:

* supervised attention (paper Eq. 2): for each input j a module declares, the attention mass M_ij of
  the module's slot i on token j (an image input: the patch holding the labelled point,
  ``label.<point>_uv``) enters as (M_ij - 1)^2 (or -log M_ij), averaged over the heads that the pair
  owns (``attention_heads``), masked by ``label.valid`` and the point's visibility;
* task loss of the module's decoder: cross-entropy (integer targets, e.g. ``label.target_index``;
  frames with no known target, index < 0, are skipped), MSE on the normalised label (positions, uv),
  L1 on the normalised action chunk for the controller (padded steps skipped).

The ``label.*`` targets come from the batch when present, otherwise from the dataset the policy was
built with, by frame ``index`` (`supervision.LabelTable`: LeRobot's preprocessor drops ``label.*``).
Reported errors are de-normalised (metres for positions, image fractions for uv).

The hierarchy spec comes from the config (a checkpoint), else from the dataset (``label.valid``'s
info), else it is the paper's graph (`modattn_data.hierarchy.default_hierarchy`); the label sizes
come from the dataset's features, else from the data contract. So the policy builds from defaults
with any dataset's metadata, or none; only training on a dataset without the labels fails, naming
the missing features.
"""

import json
import logging
from pathlib import Path

import torch
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from modattn_data.contract import (
    LABEL_FEATURES,
    OBJECT_NAMES,
    feature_meta,
)
from modattn_data.errors import ConfigError
from modattn_data.hierarchy import IMAGE_PREFIX, HierarchySpec, dataset_hierarchy

from .augment import (
    calling_objects,
    colour_jitter,
    crop_images,
    crop_uv,
    geometric_transforms_of,
    geometric_transforms_of_config,
    sample_views,
)
from .configuration_modattn import ENCODER_GROUPS, ModAttnConfig
from .curriculum import Curriculum
from .losses import (
    attention_on,
    masked_cross_entropy,
    masked_mean,
    masked_mse,
    pair_heads,
    supervised_attention_loss,
    uv_to_patch,
)
from .modeling_chunk_policy import ChunkPolicy
from .network import ModAttnNet
from .state_history import PastStates, StateBuffer, history_features, state_units
from .supervision import (
    VALID_KEY,
    LabelNormalizer,
    LabelTable,
    point_of_uv_target,
    required_label_keys,
    uv_key,
    visible_key,
)

logger = logging.getLogger(__name__)


def _object_names_from_dataset(meta) -> list[str] | None:
    """The recording's object names (``objects`` of its recording metadata), None when unknown."""
    rec = feature_meta(meta.features, "recording")
    for key in ("object_names", "objects"):
        names = (rec or {}).get(key)
        if isinstance(names, list) and names and all(isinstance(n, str) for n in names):
            return list(names)
    return None


class ModAttnPolicy(ChunkPolicy, PreTrainedPolicy):
    """ModAttn as a LeRobot policy (see the module docstring for its tensors and losses; the behaviour
    it shares with BC-Z, `modeling_chunk_policy.ChunkPolicy`'s).

    `dataset_meta` (LeRobot's ``make_policy`` passes it) completes an unset config: hierarchy spec,
    label sizes, object names; and provides the per-frame labels for training.
    """

    config_class = ModAttnConfig
    name = "modattn"
    # parts a checkpoint may lack: the history's last layer starts at zero, so the policy starts as the
    # checkpoint; class embeddings start from the first training frames' slots (network.ClassEmbedding)
    optional_prefixes = ("net.history.", "net.class_embed.")

    def __init__(self, config: ModAttnConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        self._fill_config_from_dataset(config, dataset_meta, dataset_stats)
        config.validate_features()
        config.validate_action_execution()
        self.config = config
        self.spec = HierarchySpec.from_dict(json.loads(config.hierarchy_json))
        self._check_modules(config.freeze_modules, "freeze_modules")
        self._check_modules(config.reinit_modules, "reinit_modules")
        self._check_class_readers(config.class_readers)

        text = self._setup_inputs(config, dataset_stats)
        state_dim = config.robot_state_feature.shape[0]
        action_dim = config.action_feature.shape[0]
        self.net = ModAttnNet(
            config, self.spec, state_dim, action_dim, text.dim, len(config.target_names),
            dict(config.label_dims), list(config.class_targets),
        )
        # state history: past states of the training dataset's frames; those given since reset() at run time
        self._past_states: PastStates | None = None
        self._state_scale: Tensor | None = None
        self._state_buffer = StateBuffer(config.state_history) if config.state_history else None
        if config.state_history and dataset_meta is not None:
            self.attach_past_states(dataset_meta.root, dataset_stats)
        # per-frame labels of the dataset the policy was built with, by global frame `index`
        self.label_keys = required_label_keys(self.spec) + [VALID_KEY]
        self._label_table: LabelTable | None = None
        self._dataset_root: Path | None = None
        if dataset_meta is not None:
            self._dataset_root = Path(dataset_meta.root)
            keys = [k for k in self.label_keys if k in dataset_meta.features]
            if keys:
                self._label_table = LabelTable(dataset_meta.root, keys)
        # label normalisation: the dataset's stats, or the labels' own where the stats lack them
        label_stats = dict(dataset_stats) if dataset_stats is not None else None
        if label_stats is not None and self._label_table is not None:
            for key in config.label_dims:
                if "mean" not in label_stats.get(key, {}) and key in self._label_table.tables:
                    own = self._label_table.stats(key)
                    if own is not None:
                        label_stats[key] = own
        self.label_norm = LabelNormalizer(dict(config.label_dims), label_stats)
        # points whose uv labels the losses read: image transforms must move them with the image
        self.uv_points = [pt for k in self.label_keys if (pt := point_of_uv_target(k)) and k == uv_key(pt)]
        self._refuse_geometric_image_transforms()
        self._transforms_checked = False
        trainable = [m for m in self.spec.curriculum() if m not in config.freeze_modules]
        if not trainable:
            raise ValueError("freeze_modules freezes every module: nothing would be trained")
        self.curriculum = Curriculum(
            trainable, config.curriculum_patience, config.curriculum_min_delta, config.curriculum_min_steps,
            config.curriculum_max_steps, enabled=config.hierarchical,
            min_delta_abs=config.curriculum_min_delta_abs,
        )
        # heads that carry each (module, input) supervision pair, and the heads shown as a module's
        # image attention (those of its image pairs, else all)
        self.pair_heads: dict[str, dict[str, list[int]]] = {}
        self.image_heads: dict[str, list[int]] = {}
        for m in self.spec.modules:
            groups = pair_heads(len(m.inputs), config.n_heads, config.attention_heads)
            self.pair_heads[m.name] = dict(zip(m.inputs, groups, strict=True))
            img = sorted({h for inp, g in self.pair_heads[m.name].items() if inp.startswith(IMAGE_PREFIX) for h in g})
            self.image_heads[m.name] = img or list(range(config.n_heads))
        self._apply_freeze()
        self._val_sum, self._val_n = 0.0, 0
        self._win_sum, self._win_n = 0.0, 0
        self._seen_validation = False
        self._last_stage_loss: float | None = None
        self.last_module_outputs: dict | None = None
        self.reset()

    # -- construction helpers ---------------------------------------------------------------------
    @staticmethod
    def _fill_config_from_dataset(config: ModAttnConfig, meta, stats: dict | None) -> None:
        """Complete the config's unset fields: the hierarchy spec (the dataset's, else the paper's),
        label sizes and integer targets (the dataset's features, else the data contract's), object
        names (the recording's, else the contract's); and re-create the joint encoder's input size
        when the dataset's robot has another joint count than a checkpoint (transfer)."""
        ModAttnPolicy._fill_state_from_dataset(config, meta)
        features = meta.features if meta is not None else {}
        if config.hierarchy_json is None:
            config.hierarchy_json = json.dumps(dataset_hierarchy(features).to_dict())
        spec = HierarchySpec.from_dict(json.loads(config.hierarchy_json))
        if config.label_dims is None or config.class_targets is None:
            label_dims, class_targets = {}, []
            for m in spec.modules:
                if m.target is None or m.target == ACTION:
                    continue
                ft = features.get(m.target) or LABEL_FEATURES.get(m.target)
                if ft is None:
                    raise ValueError(
                        f"module {m.name} regresses {m.target!r}, which is neither a feature of the dataset nor a "
                        "label of the data contract: train on a dataset that has it, or set "
                        "--policy.label_dims / --policy.class_targets"
                    )
                if "int" in ft["dtype"]:
                    class_targets.append(m.target)
                else:
                    label_dims[m.target] = int(ft["shape"][0])
            config.label_dims, config.class_targets = label_dims, class_targets
        if config.target_names is None:
            names = (_object_names_from_dataset(meta) if meta is not None else None) or list(OBJECT_NAMES)
            n = len(names)
            for key in config.class_targets:
                st = (stats or {}).get(key, {})
                if "max" in st:
                    n = max(n, int(torch.as_tensor(st["max"]).max().item()) + 1)
            config.target_names = names + [f"object_{i}" for i in range(len(names), n)]

    def _check_modules(self, names: list[str], option: str) -> None:
        valid = set(self.spec.module_names) | set(ENCODER_GROUPS)
        bad = [n for n in names if n not in valid]
        if bad:
            raise ValueError(f"{option}: unknown module(s) {bad}; valid: {sorted(valid)}")

    def _check_class_readers(self, readers: list[str]) -> None:
        """Each reader must come after a classifier module (one with an integer target) in the hierarchy."""
        layers = [self.spec.layer_of(m.name) for m in self.spec.modules if m.target in self.config.class_targets]
        valid = [m for m in self.spec.module_names if layers and self.spec.layer_of(m) > min(layers)]
        bad = [r for r in readers if r not in valid]
        if bad:
            raise ValueError(
                f"class_readers: {bad} come after no classifier module (one with an integer target, e.g. LANG -> "
                f"label.target_index); the modules that can read one as its class: {valid or 'none in this hierarchy'}"
            )
        if not self.config.class_readers_see_language:
            hearing = [r for r in readers if "language" in self.spec.module(r).inputs]
            if hearing:
                raise ValueError(f"class_readers_see_language=false masks the sentence out of {hearing}'s keys, but "
                                 "they declare 'language' as an input (their attention on it is supervised): take "
                                 "them out of class_readers or keep class_readers_see_language=true")

    def _group_prefixes(self, name: str) -> list[str]:
        if name == "VISION":
            return ["net.vision."]
        if name == "LANGUAGE":
            return ["net.text_proj.", "text_encoder."]
        if name == "PROPRIO":
            return ["net.proprio.", "net.history."]
        return [f"net.blocks.{name}.", f"net.decoders.{name}.", f"net.slots.{name}", f"net.class_embed.{name}."]

    def _apply_freeze(self) -> None:
        prefixes = [p for n in self.config.freeze_modules for p in self._group_prefixes(n)]
        frozen = 0
        for pname, p in self.named_parameters():
            if any(pname == pre or pname.startswith(pre) for pre in prefixes):
                p.requires_grad_(False)
                frozen += p.numel()
        if prefixes:
            logger.info("frozen %s (%d parameters)", ", ".join(self.config.freeze_modules), frozen)

    @classmethod
    def _load_as_safetensor(cls, model: "ModAttnPolicy", model_file: str, map_location: str, strict: bool):
        """Load weights (`ChunkPolicy._load_tensors`); on transfer the curriculum restarts, and the
        frozen modules are frozen again."""
        cls._load_tensors(model, model_file)
        if model.config._transferred_from_state_dim is not None or model.config.reinit_modules:
            model.curriculum.reset()
            logger.info("transfer: curriculum restarts at stage 0 (%s)", model.curriculum.stages[0])
        cls._clear_reinit(model)
        model._apply_freeze()
        return model

    # -- LeRobot API ------------------------------------------------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        if mode and getattr(self, "_val_n", 0) > 0:
            # lerobot-train's held-out eval ran forward() in eval mode: one validation round.
            self._seen_validation = True
            self.curriculum.observe(self._val_sum / self._val_n)
            self._val_sum, self._val_n = 0.0, 0
        return self

    def update(self) -> None:
        """Called by lerobot-train after each optimizer step: curriculum step budget and loss windows."""
        self.curriculum.step()
        if self._last_stage_loss is not None:
            self._win_sum += self._last_stage_loss
            self._win_n += 1
        if self._win_n >= self.config.curriculum_window:
            if not self._seen_validation:
                self.curriculum.observe(self._win_sum / self._win_n, source=f"{self._win_n}-step training")
            self._win_sum, self._win_n = 0.0, 0

    # -- augmentation -----------------------------------------------------------------------------
    def augment(self, img: Tensor, labels: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Label-consistent augmentation of a training batch (`modattn_train.augment`): `img` (B, 3, S,
        S) normalised, S = ``image_size``; `labels` {key: (B, dim)} as `_labels` gives them. A random
        shift / crop per sample moves every ``label.<point>_uv`` with the image (visibility 0 where the
        point leaves the view); colour jitter acts in pixel units. Returns the new image and labels."""
        cfg = self.config
        labels = dict(labels)
        if cfg.augment_shift > 0 or cfg.augment_crop_scale < 1:
            scale, x0, y0 = sample_views(img.shape[0], img.shape[-1], cfg.augment_shift, cfg.augment_crop_scale,
                                         device=img.device)
            scale, x0, y0 = (t.to(img.dtype) for t in (scale, x0, y0))
            img = crop_images(img, scale, x0, y0)
            for pt in self.uv_points:
                uk, vk = uv_key(pt), visible_key(pt)
                if uk in labels and vk in labels:
                    labels[uk], labels[vk] = crop_uv(labels[uk].float(), labels[vk].float(), scale.float(),
                                                     x0.float(), y0.float())
        if cfg.augment_colour > 0 and self._image_stats is not None:
            scale, offset = self._pixel_units(img.device)
            img = colour_jitter(img, cfg.augment_colour, scale, offset)
        return img, labels

    def _refuse_geometric_image_transforms(self) -> None:
        """Refuse LeRobot image transforms that move pixels while uv labels are trained on: those of
        the training config (`--dataset.image_transforms`, either backend) and of the dataset object
        of this policy's dataset, as found among the callers' variables (lerobot-train's, or a
        script's that builds the policy or runs its forward)."""
        if not self.uv_points:
            return
        found: list[str] = []
        root = self._dataset_root.resolve() if self._dataset_root is not None else None
        for obj in calling_objects():
            if isinstance(obj, TrainPipelineConfig) and getattr(obj, "dataset", None) is not None:
                found += [f"--dataset.image_transforms: {n}"
                          for n in geometric_transforms_of_config(obj.dataset.image_transforms)]
            elif isinstance(obj, torch.utils.data.Dataset) and hasattr(obj, "image_transforms"):
                meta = getattr(obj, "meta", None)
                mroot = getattr(meta, "root", None)
                if root is not None and mroot is not None and Path(mroot).resolve() == root:
                    found += [f"the dataset's image_transforms: {n}" for n in geometric_transforms_of(obj.image_transforms)]
        if found:
            found = list(dict.fromkeys(found))
            labels = ", ".join(uv_key(p) for p in self.uv_points)
            raise ConfigError(
                f"image transforms that move the image are on ({'; '.join(found)}), but ModAttn trains on "
                f"attention labels ({labels}) that LeRobot's transforms leave where they were: every such "
                "frame would supervise the wrong patch. Shift and crop with the policy's own augmentation, "
                "which moves the labels with the image (e.g. --policy.augment_shift=0.06, "
                "--policy.augment_crop_scale=0.9, --policy.augment_colour=0.2), and keep LeRobot's "
                "colour-only transforms if any (brightness, contrast, saturation, hue, sharpness: "
                "--dataset.image_transforms.tfs='{\"brightness\": {\"type\": \"ColorJitter\", "
                "\"kwargs\": {\"brightness\": [0.8, 1.2]}}}' without \"affine\"; docs/policy.md)"
            )

    # -- state history --------------------------------------------------------------------------
    def attach_past_states(self, root, stats: dict | None) -> None:
        """Read the past states of dataset frames (batches with an ``index``) from the
        dataset at `root`, normalised with `stats` ({observation.state: ...}: those of the
        preprocessor the batches go through). Done at construction for the training dataset;
        `modattn_data.eval.module_errors` calls it for its held-out dataset."""
        try:
            self._state_scale = state_units(OBS_STATE, self.config.robot_state_feature,
                                            self.config.normalization_mapping, stats, "cpu")
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self._past_states = PastStates(root, OBS_STATE, self.config.state_history)

    def _history(self, batch: dict, state: Tensor) -> Tensor | None:
        """(B, H * P) `state_history.history_features` of the batch, or None without ``state_history``:
        from the dataset for dataset frames (an ``index`` in the batch), else from
        the states `select_action` was given since `reset`."""
        if not self.config.state_history:
            return None
        if "index" in batch:
            if self._past_states is None:
                raise ConfigError(
                    "this policy reads the states before each frame (state_history) and has no dataset to read "
                    "them from: build it with the dataset's metadata, or call attach_past_states(root, stats)"
                )
            index = batch["index"].reshape(-1)
            past = self._past_states(index)  # (B, H, P) raw
            now = self._past_states.table[index.long().cpu()]  # (B, P) raw
            diff = (now[:, None, :] - past) / self._state_scale  # normalised units: the offset cancels
            return diff.flatten(1).to(device=state.device, dtype=state.dtype)
        if len(self._state_buffer.frames) == 0:  # predict_action_chunk called without select_action
            self._state_buffer.push(state)
        return history_features(state, self._state_buffer.past().to(state.device, state.dtype))

    # -- forward ----------------------------------------------------------------------------------
    def _encode(self, batch: dict, image: Tensor | None = None, labels: dict[str, Tensor] | None = None) -> dict:
        """Run the network on a preprocessed batch (its camera image, or `image` (B, 3, image_size,
        image_size) in its place). Returns ``slots`` {module: (B, D)}, ``attn`` {module: (B, heads, N)}
        (softmax over the N = G*G + 2 + M tokens: patches row-major, then language, proprio, the slots
        in spec order) and ``outputs`` {module: decoded slot}. `labels` (`_labels`, training): the
        classifier labels that initialise ``class_readers``' class embeddings not yet set."""
        img, lang, state = self._inputs(batch, image)
        class_labels = None
        if labels is not None and self.net.class_embeddings_incomplete:
            class_labels = {}
            for m in self.spec.modules:
                if m.name in self.net.class_embed and m.target in labels:
                    target = labels[m.target].reshape(-1).long()
                    if VALID_KEY in labels:  # frames without labels carry no class
                        target = torch.where(labels[VALID_KEY].reshape(-1) > 0.5, target, -1)
                    class_labels[m.name] = target
        return self.net(img, lang, state, self._history(batch, state), class_labels=class_labels)

    def _labels(self, batch: dict, device) -> dict[str, Tensor]:
        """The ``label.*`` tensors the losses read, (B, dim) each: from the batch, else by the
        batch's frame ``index`` from the dataset the policy was built with."""
        labels = {k: batch[k] for k in self.label_keys if k in batch}
        missing = [k for k in self.label_keys if k not in labels]
        table = self._label_table
        if missing and table is not None and "index" in batch:
            looked_up = table.lookup(batch["index"])
            labels.update({k: v for k, v in looked_up.items() if k in missing})
            missing = [k for k in missing if k not in labels]
        if missing:
            if self._dataset_root is not None:
                where = f"the dataset at {self._dataset_root} lacks them"
                fix = f"`modattn-data label --root {self._dataset_root}` adds them"
            else:
                where = "the batch lacks them and the policy was built without a dataset"
                fix = "build it from a labelled dataset (make_policy(cfg, ds_meta=...)); `modattn-data label` labels one"
            raise ValueError(f"training needs the labels {missing}, but {where}: {fix}")
        out = {}
        for k, v in labels.items():
            v = torch.as_tensor(v).to(device)
            out[k] = v.reshape(v.shape[0], -1) if v.dim() != 1 else v.reshape(-1, 1)
        return out

    def _frame_mask(self, labels: dict, b: int, device, point: str | None = None) -> Tensor:
        mask = torch.ones(b, device=device, dtype=torch.bool)
        if VALID_KEY in labels:
            mask &= labels[VALID_KEY].reshape(b) > 0.5
        if point is not None:
            mask &= labels[visible_key(point)].reshape(b) > 0.5
        return mask

    def compute_losses(
        self, batch: dict, out: dict, labels: dict[str, Tensor] | None = None
    ) -> tuple[dict[str, Tensor], dict[str, float]]:
        """Per-module loss tensors (scalar: weighted attention terms + the decoder's task loss) and
        logging metrics (attention mass per pair, attention-peak accuracy per image pair, accuracy
        or de-normalised error per decoder). `out` is `_encode`'s result for `batch`; `labels` the
        batch's labels (`_labels`; those of the augmented image when it was augmented)."""
        cfg = self.config
        dev = out["slots"][self.spec.module_names[0]].device
        b = out["slots"][self.spec.module_names[0]].shape[0]
        if labels is None:
            labels = self._labels(batch, dev)
        g = cfg.grid_size
        losses: dict[str, Tensor] = {}
        metrics: dict[str, float] = {}
        for m in self.spec.modules:
            total = torch.zeros((), device=dev)
            # supervised attention: one (slot, key) pair per input of the module, on the pair's heads
            for inp in m.inputs:
                attn = out["attn"][m.name][:, self.pair_heads[m.name][inp]]
                if inp.startswith(IMAGE_PREFIX):  # key: the patch (row * G + col) holding the point
                    pt = inp[len(IMAGE_PREFIX):]
                    key, inside = uv_to_patch(labels[uv_key(pt)], g, g)
                    mask = self._frame_mask(labels, b, dev, pt) & inside
                    mass = attention_on(attn, key, image_grid=(g, g), neighbors=cfg.attention_patch_neighbors)
                    peak = attn.mean(1)[:, : g * g].argmax(1) == key
                    metrics[f"{m.name}_peak_acc_{pt}"] = masked_mean(peak.float(), mask).item()
                else:  # key: the language / proprio token or a parent module's slot
                    key = torch.full((b,), self.net.token_index(inp), device=dev, dtype=torch.long)
                    mask = self._frame_mask(labels, b, dev)
                    mass = attention_on(attn, key)
                la = supervised_attention_loss(mass, mask, cfg.attention_loss)
                metrics[f"{m.name}_attn_{inp.replace(IMAGE_PREFIX, 'img_')}"] = mass.detach().mean().item()
                if cfg.supervised_attention:
                    total = total + cfg.attention_loss_weight * la
            # task loss of the module's decoder
            if m.target == ACTION:  # (B, chunk, action_dim), normalised; padded steps past the episode end skipped
                pred = out["outputs"][m.name].view(b, cfg.chunk_size, -1)
                target = batch[ACTION]
                pad = batch.get("action_is_pad")
                valid = ~pad if pad is not None else torch.ones(target.shape[:2], dtype=torch.bool, device=dev)
                lt = masked_mean((pred - target).abs(), valid)
                metrics[f"{m.name}_l1"] = lt.item()
                total = total + cfg.action_loss_weight * lt
            elif m.target in cfg.class_targets:
                logits = out["outputs"][m.name]
                target = labels[m.target].reshape(b)
                mask = self._frame_mask(labels, b, dev) & (target >= 0)  # < 0: the target is unknown
                lt = masked_cross_entropy(logits, target, mask)
                metrics[f"{m.name}_acc"] = masked_mean((logits.argmax(1) == target).float(), mask).item()
                total = total + cfg.task_loss_weight * lt
            elif m.target is not None:
                pred = out["outputs"][m.name]
                raw = labels[m.target].float()
                target = self.label_norm.normalize(m.target, raw)
                mask = self._frame_mask(labels, b, dev, point_of_uv_target(m.target))
                lt = masked_mse(pred, target, mask)
                err = (self.label_norm.unnormalize(m.target, pred.detach()) - torch.nan_to_num(raw)).norm(dim=-1)
                unit = "uv" if point_of_uv_target(m.target) else "m"
                metrics[f"{m.name}_err_{unit}"] = masked_mean(err, mask).item()
                total = total + cfg.task_loss_weight * lt
            losses[m.name] = total
        return losses, metrics

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: the sum of the per-module losses of the curriculum's active modules (stage
        k: the first k+1 modules of ``spec.curriculum()``), and metrics for logging. In eval mode
        (lerobot-train's held-out pass) the loss also feeds the curriculum's plateau test. In
        training, the image is augmented (`augment_*`) with its uv labels moved along."""
        if self.training and not self._transforms_checked:
            self._transforms_checked = True
            self._refuse_geometric_image_transforms()
        if self.training and self.config.uses_augmentation:
            img = self._image(batch)
            labels = self._labels(batch, img.device)
            img, labels = self.augment(img, labels)
            out = self._encode(batch, image=img, labels=labels)
            losses, metrics = self.compute_losses(batch, out, labels)
        elif self.training and self.net.class_embeddings_incomplete:
            labels = self._labels(batch, batch[OBS_STATE].device)
            out = self._encode(batch, labels=labels)
            losses, metrics = self.compute_losses(batch, out, labels)
        else:
            out = self._encode(batch)
            losses, metrics = self.compute_losses(batch, out)
        active = self.curriculum.active()
        loss = sum(losses[m] for m in active)
        metrics.update({f"loss_{m}": v.item() for m, v in losses.items()})
        metrics["stage"] = float(self.curriculum.index)
        stage_loss = loss.item()
        if self.training:
            self._last_stage_loss = stage_loss
        else:
            self._val_sum += stage_loss
            self._val_n += 1
        return loss, metrics

    # -- inference --------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """The controller's (B, chunk_size, action_dim) normalised action chunk; keeps every
        module's outputs in ``last_module_outputs``."""
        self.eval()
        out = self._encode(batch)
        self.last_module_outputs = self.module_outputs(out)
        ctrl = [m.name for m in self.spec.modules if m.target == ACTION]
        if not ctrl:
            raise ValueError("the hierarchy has no controller module (target 'action')")
        b = out["outputs"][ctrl[0]].shape[0]
        return out["outputs"][ctrl[0]].view(b, self.config.chunk_size, -1)

    def reset(self):
        """Start a new episode: empty the action queue, the temporal ensemble and the state history."""
        super().reset()
        if getattr(self, "_state_buffer", None) is not None:
            self._state_buffer.reset()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """`ChunkPolicy.select_action`; with ``state_history`` it first keeps this step's state (call it
        once per control step, and `reset` between episodes)."""
        if self._state_buffer is not None:
            state = batch[OBS_STATE]
            self._state_buffer.push(state[:, -1] if state.dim() == 3 else state)
        return super().select_action(batch, **kwargs)

    @torch.no_grad()
    def select_action_with_modules(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Like `select_action`, plus every module's output of the last network call (see `module_outputs`)."""
        action = self.select_action(batch)
        return action, self.last_module_outputs

    def module_outputs(self, out: dict) -> dict:
        """De-normalised module outputs: positions in metres, uv in [0, 1], the picked object, and each
        module's attention over the image grid (B, G, G) (mean of the heads of its image pairs)."""
        g = self.config.grid_size
        res: dict = {}
        for m in self.spec.modules:
            heads = self.image_heads[m.name]
            entry: dict = {"attention_image": out["attn"][m.name][:, heads].mean(1)[:, : g * g].reshape(-1, g, g).cpu()}
            pred = out["outputs"].get(m.name)
            if pred is not None and m.target in self.config.class_targets:
                prob = pred.softmax(-1).cpu()
                entry["probs"] = prob
                entry["index"] = prob.argmax(-1)
                entry["names"] = [self.config.target_names[i] for i in entry["index"].tolist()]
            elif pred is not None and m.target != ACTION:
                entry["value"] = self.label_norm.unnormalize(m.target, pred).cpu()
            res[m.name] = entry
        return res
