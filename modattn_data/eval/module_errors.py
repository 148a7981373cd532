"""Held-out module errors of a trained ModAttn checkpoint on a labelled dataset.

    python -m modattn_data.eval.module_errors --policy CKPT --root DATASET [--episodes 36 37 ...]
        [--last-fraction 0.1] [--batch-size 32] [--repo-id ID] [--synonyms FILE] [--json OUT]

Per frame (frames with ``label.valid``; 2-D metrics only where the point is visible):
TAR3D / EE3D / DISP error (Euclidean, metres), LANG accuracy and LANG's mean softmax probability
of the labelled object (``LANG_p``; both only on frames whose ``label.target_index`` names an
object: -1, no known target, is left out as the LANG loss leaves it out), TAR2D / EE2D attention
peak on the labelled patch (argmax of the head-averaged image attention == the label's patch), and
the controller's error of the first goal position of the chunk (metres). The target modules'
figures are also given per target object (``per_target``).

``--synonyms FILE`` (``object<TAB>synonym`` lines, as `modattn-data eval --synonyms`) evaluates the
same frames with each instruction naming its target by a synonym in place of the template's object
phrase (`modattn_data.sim.instructions.rename_object`); an episode uses its target's synonym number
``episode_index mod count``. Frames with no known target keep their sentence. Run once without and
once with it to see what a new name does to LANG and to the target modules on recorded frames.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.errors import ConfigError, DatasetError
from modattn_data.hierarchy import IMAGE_PREFIX

logger = logging.getLogger(__name__)


@dataclass
class ModuleErrorsConfig:
    """Held-out module errors of a ModAttn checkpoint on a labelled dataset."""

    # Checkpoint folder (<output_dir>/checkpoints/last/pretrained_model).
    policy: Path | None = None
    # Labelled LeRobot dataset (`modattn-data label`).
    root: Path | None = None
    # Repo id of the dataset (default: local/<root name>).
    repo_id: str | None = None
    # Episodes to evaluate (default: the last --last-fraction of the episodes).
    episodes: list[int] | None = None
    # Without --episodes: the last fraction of the episodes (held out from training).
    last_fraction: float = 0.1
    batch_size: int = 32
    # object<TAB>synonym lines: name each frame's target by a synonym in its instruction.
    synonyms: Path | None = None
    # Also write the result (JSON) here.
    json: Path | None = None

    def validate(self) -> None:
        if self.policy is None:
            raise ConfigError("--policy is required: a checkpoint folder (<output_dir>/checkpoints/last/pretrained_model)")
        check_checkpoint(Path(self.policy))
        if self.root is None:
            raise ConfigError("--root is required: the labelled LeRobot dataset to evaluate on")
        self.policy, self.root = Path(self.policy), Path(self.root)
        info = labelled_dataset_info(self.root)
        n = int(info["total_episodes"])
        if not 0 < self.last_fraction <= 1:
            raise ConfigError(f"--last-fraction must be in (0, 1], got {self.last_fraction}")
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        bad = [e for e in self.episodes or [] if not 0 <= e < n]
        if bad:
            raise ConfigError(f"--episodes {bad} are not in {self.root} (it has episodes 0-{n - 1})")
        if not self.episodes:
            self.episodes = list(range(n - max(1, round(n * self.last_fraction)), n))
        if self.synonyms is not None and not Path(self.synonyms).is_file():
            raise ConfigError(f"--synonyms {self.synonyms}: no such file (object<TAB>synonym lines)")


def check_checkpoint(path: Path) -> None:
    if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
        raise ConfigError(
            f"{path} is not a policy checkpoint (config.json + model.safetensors); use "
            "<output_dir>/checkpoints/last/pretrained_model"
        )


def labelled_dataset_info(root: Path) -> dict:
    """The dataset's `meta/info.json`; raises unless it is a labelled LeRobot dataset."""
    if not (root / "meta" / "info.json").is_file():
        raise ConfigError(f"{root} is not a LeRobot dataset (no meta/info.json); pass the dataset's root folder")
    info = json.loads((root / "meta" / "info.json").read_text())
    if "label.valid" not in info.get("features", {}):
        raise DatasetError(f"{root} is not labelled: run `modattn-data label --root {root} --calib FILE` first")
    return info


def load_policy_and_processors(path: str | Path, device: str = "cpu"):
    from modattn_data.eval.closed_loop import load_policy
    from modattn_train.modeling_modattn import ModAttnPolicy

    path = Path(path)
    check_checkpoint(path)
    policy, pre, post = load_policy(str(path), device)
    if not isinstance(policy, ModAttnPolicy):
        raise ConfigError(f"{path} holds a {policy.config.type!r} policy; module errors need a ModAttn checkpoint")
    return policy, pre, post


def episode_frames(root: Path, episodes: list[int], fps: int | None = None, chunk: int = 10, repo_id: str | None = None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    if not (root / "meta" / "info.json").is_file():
        raise ConfigError(f"{root} is not a LeRobot dataset (no meta/info.json); pass the dataset's root folder")
    meta = LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)
    fps = fps or meta.fps
    bad = [e for e in episodes if not 0 <= e < meta.total_episodes]
    if bad:
        raise ConfigError(f"episodes {bad} not in the dataset (it has {meta.total_episodes})")
    return LeRobotDataset(meta.repo_id, root=root, episodes=episodes, video_backend="pyav",
                          delta_timestamps={"action": [i / fps for i in range(chunk)]})


def class_target_mask(valid: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The frames a classifier module (LANG) is scored on: valid, and a known class (``>= 0``;
    ``label.target_index`` is -1 where the target is unknown)."""
    return valid & (target.reshape(valid.shape) >= 0)


def synonym_renamer(synonyms: dict[str, tuple[str, ...]], names: list[str]):
    """fn(sentences, episode_index (B,), target_index (B,)) -> the sentences with each known target
    named by its synonym number ``episode mod count`` (`rename_object`); objects without synonyms
    and frames without a known target keep theirs."""
    from modattn_data.sim.instructions import rename_object

    def rename(sentences: list[str], episodes: torch.Tensor, targets: torch.Tensor) -> list[str]:
        out = []
        for sentence, ep, t in zip(sentences, episodes.tolist(), targets.tolist(), strict=True):
            syns = synonyms.get(names[t], ()) if 0 <= t < len(names) else ()
            try:
                out.append(rename_object(sentence, names[t], syns[ep % len(syns)]) if syns else sentence)
            except ValueError as e:
                raise DatasetError(f"episode {ep}: {e}; --synonyms needs instructions made by the recorder's "
                                   "templates") from e
        return out

    return rename


@torch.no_grad()
def evaluate(policy, pre, post, dataset, batch_size: int = 32, rename=None) -> dict:
    """The module errors of `policy` on `dataset` (see the module doc); `rename`, when given, is
    `synonym_renamer()`'s function, applied to each batch's instructions."""
    policy.eval()
    cfg = policy.config
    g = cfg.grid_size
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    names = list(cfg.target_names or [])
    by_target: dict[str, dict[str, list[float]]] = {}  # object -> metric -> [sum, count]
    target_of: torch.Tensor | None = None  # the current batch's target object per frame

    def add(name: str, values: torch.Tensor, mask: torch.Tensor) -> None:
        v = values[mask]
        sums[name] = sums.get(name, 0.0) + float(v.sum())
        counts[name] = counts.get(name, 0) + int(mask.sum())
        if target_of is None or not name.startswith("TAR"):
            return
        for t in torch.unique(target_of[mask]).tolist():
            sel = mask & (target_of == t)
            obj = names[t] if 0 <= t < len(names) else str(t)
            acc = by_target.setdefault(obj, {}).setdefault(name, [0.0, 0])
            acc[0] += float(values[sel].sum())
            acc[1] += int(sel.sum())

    dl = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    from modattn_train.losses import uv_to_patch

    for raw in tqdm(dl, desc="evaluate", leave=False):
        labels = {k: v for k, v in raw.items() if k.startswith("label.")}
        for key in dataset.meta.camera_keys:  # as lerobot-train does before its preprocessor
            if key in raw and raw[key].dtype == torch.uint8:
                raw[key] = raw[key].to(torch.float32) / 255.0
        b = raw["index"].shape[0]
        if "label.target_index" in labels:
            target_of = labels["label.target_index"].reshape(b).long()
        if rename is not None:
            if target_of is None:
                raise DatasetError("--synonyms needs label.target_index: label the dataset with `modattn-data label`")
            raw["task"] = rename(list(raw["task"]), raw["episode_index"].reshape(b), target_of)
        batch = pre({k: v for k, v in raw.items() if not k.startswith("label.")})
        out = policy._encode(batch)
        mods = policy.module_outputs(out)
        valid = labels["label.valid"].reshape(b) > 0.5 if "label.valid" in labels else torch.ones(b, dtype=torch.bool)
        for m in policy.spec.modules:
            if m.target in cfg.class_targets:
                tgt = labels[m.target].reshape(b)
                scored = class_target_mask(valid, tgt)
                add(f"{m.name}_acc", (mods[m.name]["index"] == tgt).float(), scored)
                prob = mods[m.name]["probs"].gather(1, tgt.long().clamp(min=0).reshape(b, 1)).reshape(b)
                add(f"{m.name}_p", prob, scored)
            elif m.target and m.target != "action":
                err = (mods[m.name]["value"] - labels[m.target].reshape(b, -1)).norm(dim=-1)
                pt = m.target[len("label."):-len("_uv")] if m.target.endswith("_uv") else None
                mask = valid & (labels[f"label.{pt}_visible"].reshape(b) > 0.5) if pt else valid
                add(f"{m.name}_err_{'uv' if pt else 'm'}", torch.nan_to_num(err, nan=0.0), mask)
            for inp in m.inputs:
                if inp.startswith(IMAGE_PREFIX):
                    pt = inp[len(IMAGE_PREFIX):]
                    key, inside = uv_to_patch(labels[f"label.{pt}_uv"].reshape(b, 2), g, g)
                    mask = valid & inside & (labels[f"label.{pt}_visible"].reshape(b) > 0.5)
                    peak = mods[m.name]["attention_image"].flatten(1).argmax(1)
                    add(f"{m.name}_attn_peak_acc", (peak == key).float(), mask)
        ctrl = [m.name for m in policy.spec.modules if m.target == "action"]
        if ctrl:
            chunk = post(out["outputs"][ctrl[0]].view(b, cfg.chunk_size, -1))
            err = (chunk[:, 0, :3] - raw["action"][:, 0, :3]).norm(dim=-1)
            add(f"{ctrl[0]}_goal_err_m", err, torch.ones(b, dtype=torch.bool))
    result = {k: sums[k] / counts[k] if counts[k] else math.nan for k in sums}
    result["frames"] = len(dataset)
    if by_target:  # the target modules' figures per object (which objects are hard to find)
        result["per_target"] = {
            obj: {k: (v[0] / v[1] if v[1] else math.nan) for k, v in sorted(m.items())} | {"frames": max(v[1] for v in m.values())}
            for obj, m in sorted(by_target.items())
        }
    return result


def check_state_size(config, features: dict, root: Path) -> None:
    """Refuse a dataset whose observation.state has another size than the policy's (another robot)."""
    want = config.input_features["observation.state"].shape[0]
    have = features["observation.state"]["shape"][0]
    if want != have:
        raise ConfigError(f"the policy expects a {want}-long observation.state, but {root} has {have} (joints + "
                          "gripper): it was trained on another robot; fine-tune it on this robot's data first")


def normaliser_stats(pre) -> dict:
    """The stats of the normaliser step of a policy's preprocessor (those it was trained with)."""
    from lerobot.processor import NormalizerProcessorStep

    for step in getattr(pre, "steps", []):
        if isinstance(step, NormalizerProcessorStep):
            return step.stats
    raise ConfigError("the policy's preprocessor has no normaliser step: its stats are unknown")


def module_errors(cfg: ModuleErrorsConfig) -> dict:
    """Evaluate `cfg.policy` on `cfg.episodes` of `cfg.root`; writes `cfg.json` when given."""
    cfg.validate()
    policy, pre, post = load_policy_and_processors(cfg.policy)
    ds = episode_frames(cfg.root, cfg.episodes, chunk=policy.config.chunk_size, repo_id=cfg.repo_id)
    check_state_size(policy.config, ds.meta.features, cfg.root)
    if getattr(policy.config, "state_history", None):
        # the past states of the held-out frames, normalised as the checkpoint's preprocessor does
        policy.attach_past_states(cfg.root, normaliser_stats(pre))
    rename, extra = None, {}
    if cfg.synonyms is not None:
        from modattn_data.eval.language import file_record, read_synonyms_file

        synonyms = read_synonyms_file(str(cfg.synonyms))
        rename = synonym_renamer(synonyms, list(policy.config.target_names or []))
        extra["synonyms"] = file_record(str(cfg.synonyms), sum(map(len, synonyms.values())))
    result = {"policy": str(cfg.policy), "dataset": str(cfg.root), "episodes": cfg.episodes, **extra,
              **evaluate(policy, pre, post, ds, cfg.batch_size, rename)}
    if cfg.json:
        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json).write_text(json.dumps(result, indent=2) + "\n")
    return result


PROG = "python -m modattn_data.eval.module_errors"


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(ModuleErrorsConfig, argv, prog=PROG)
    echo(json.dumps(module_errors(cfg), indent=2))
    return 0


if __name__ == "__main__":
    import sys

    from modattn_data.cli import run_command

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(run_command(PROG, main))
