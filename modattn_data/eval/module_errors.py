"""Held-out module errors of a trained ModAttn checkpoint on a labelled dataset.

    python -m modattn_data.eval.module_errors --policy CKPT --root DATASET [--episodes 36 37 ...]
        [--last-fraction 0.1] [--json OUT]

Per frame (frames with ``label.valid``; 2-D metrics only where the point is visible):
TAR3D / EE3D / DISP error (Euclidean, metres), LANG accuracy, TAR2D / EE2D attention peak on the
labelled patch (argmax of the head-averaged image attention == the label's patch), and the
controller's error of the first goal position of the chunk (metres). The target modules' figures are
also given per target object (``per_target``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from modattn_data.cli import echo
from modattn_data.errors import ModAttnError
from modattn_data.hierarchy import IMAGE_PREFIX

logger = logging.getLogger(__name__)


class EvalError(ModAttnError, ValueError):
    """Bad user input for the evaluation (printed as one line)."""


def load_policy_and_processors(path: str | Path, device: str = "cpu"):
    from modattn_data.eval.closed_loop import load_policy
    from modattn_train.modeling_modattn import ModAttnPolicy

    path = Path(path)
    if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
        raise EvalError(
            f"{path} is not a policy checkpoint (config.json + model.safetensors); use "
            "<output_dir>/checkpoints/last/pretrained_model"
        )
    policy, pre, post = load_policy(str(path), device)
    if not isinstance(policy, ModAttnPolicy):
        raise EvalError(f"{path} holds a {policy.config.type!r} policy; module errors need a ModAttn checkpoint")
    return policy, pre, post


def episode_frames(root: Path, episodes: list[int], fps: int | None = None, chunk: int = 10, repo_id: str | None = None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)
    fps = fps or meta.fps
    bad = [e for e in episodes if not 0 <= e < meta.total_episodes]
    if bad:
        raise EvalError(f"episodes {bad} not in the dataset (it has {meta.total_episodes})")
    return LeRobotDataset(meta.repo_id, root=root, episodes=episodes, video_backend="pyav",
                          delta_timestamps={"action": [i / fps for i in range(chunk)]})


@torch.no_grad()
def evaluate(policy, pre, post, dataset, batch_size: int = 32) -> dict:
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
        batch = pre({k: v for k, v in raw.items() if not k.startswith("label.")})
        out = policy._encode(batch)
        mods = policy.module_outputs(out)
        b = raw["index"].shape[0]
        valid = labels["label.valid"].reshape(b) > 0.5 if "label.valid" in labels else torch.ones(b, dtype=torch.bool)
        if "label.target_index" in labels:
            target_of = labels["label.target_index"].reshape(b).long()
        for m in policy.spec.modules:
            if m.target in cfg.class_targets:
                tgt = labels[m.target].reshape(b)
                add(f"{m.name}_acc", (mods[m.name]["index"] == tgt).float(), valid)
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m modattn_data.eval.module_errors", description=__doc__.split("\n")[0])
    p.add_argument("--policy", type=Path, required=True, help="checkpoint folder (…/pretrained_model)")
    p.add_argument("--root", type=Path, required=True, help="labelled LeRobot dataset")
    p.add_argument("--repo-id", help="repo id of the dataset (default: local/<root name>)")
    p.add_argument("--episodes", type=int, nargs="*", help="episodes to evaluate (default: --last-fraction)")
    p.add_argument("--last-fraction", type=float, default=0.1,
                   help="without --episodes: the last fraction of the episodes (held out from training)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--json", type=Path, help="write the result here")
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if not (ns.root / "meta" / "info.json").exists():
            raise EvalError(f"{ns.root} is not a LeRobot dataset (no meta/info.json)")
        info = json.loads((ns.root / "meta" / "info.json").read_text())
        if "label.valid" not in info["features"]:
            raise EvalError(f"{ns.root} is not labelled: run `modattn-data label` first")
        n = int(info["total_episodes"])
        episodes = ns.episodes or list(range(n - max(1, round(n * ns.last_fraction)), n))
        policy, pre, post = load_policy_and_processors(ns.policy)
        ds = episode_frames(ns.root, episodes, chunk=policy.config.chunk_size, repo_id=ns.repo_id)
        result = {"policy": str(ns.policy), "dataset": str(ns.root), "episodes": episodes,
                  **evaluate(policy, pre, post, ds, ns.batch_size)}
    except EvalError as e:
        logging.getLogger(__name__).error("module errors: %s", e)
        return 2
    echo(json.dumps(result, indent=2))
    if ns.json:
        ns.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
