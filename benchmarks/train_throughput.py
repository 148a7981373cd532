"""Training throughput of ModAttn against LeRobot's ACT on the same dataset, device and image size.

    python benchmarks/train_throughput.py --root DATASET [--policies modattn act] [--preset small]
        [--image-size 96] [--batch-size 16] [--steps 10] [--num-workers 0] [--json OUT]

Reports, in one run:
* data only: samples/s of the LeRobot data pipeline (video decode + collate + preprocessor), no model;
* per policy, model only (batches pre-loaded in memory: forward + backward + optimizer step) and end
  to end (data pipeline + model, as in lerobot-train);
* ModAttn `select_action` latency (batch 1, a network call every step: n_action_steps = 1).

Both policies see images resized to --image-size (ModAttn resizes inside the policy; for ACT the
benchmark resizes the batch), so the comparison is at equal resolution. ACT is built without
pretrained backbone weights (offline).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

logger = logging.getLogger("train_throughput")


def _dataset(root: Path, repo_id: str | None, chunk: int):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)
    return LeRobotDataset(meta.repo_id, root=root, video_backend="pyav",
                          delta_timestamps={"action": [i / meta.fps for i in range(chunk)]})


def _to_float(batch: dict, camera_keys) -> dict:
    for k in camera_keys:
        if k in batch and batch[k].dtype == torch.uint8:
            batch[k] = batch[k].float() / 255.0
    return batch


def _make(kind: str, ds, args):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    if kind == "modattn":
        import modattn_train  # noqa: F401  (registers the config)
        from modattn_train.configuration_modattn import ModAttnConfig

        cfg = ModAttnConfig(device=args.device, preset=args.preset, image_size=args.image_size,
                            chunk_size=args.chunk, n_action_steps=args.chunk)
    elif kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        cfg = ACTConfig(device=args.device, chunk_size=args.chunk, n_action_steps=args.chunk,
                        pretrained_backbone_weights=None)
    else:
        raise SystemExit(f"unknown policy {kind!r}; valid: modattn, act")
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre


def _resize(batch: dict, keys, size: int | None) -> dict:
    if size is None:
        return batch
    out = dict(batch)
    for k in keys:
        if k in out and out[k].shape[-1] != size:
            out[k] = F.interpolate(out[k], size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return out


def bench_data(ds, pre, args) -> float:
    dl = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=args.num_workers,
                                     drop_last=True)
    it = iter(dl)
    n, t0 = 0, None
    for step in range(args.warmup + args.steps):
        if step == args.warmup:
            t0, n = time.perf_counter(), 0
        batch = pre(_to_float(next(it), ds.meta.camera_keys))
        n += batch["action"].shape[0]
    return n / (time.perf_counter() - t0)


def bench_train(kind: str, ds, args) -> dict:
    policy, pre = _make(kind, ds, args)
    policy.train()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    resize = args.image_size if kind == "act" else None
    dl = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=args.num_workers,
                                     drop_last=True)

    def step(batch):
        loss, _ = policy.forward(_resize(batch, ds.meta.camera_keys, resize))
        loss.backward()
        opt.step()
        opt.zero_grad()
        if hasattr(policy, "update"):
            policy.update()

    it = iter(dl)
    cached = [pre(_to_float(next(it), ds.meta.camera_keys)) for _ in range(min(args.steps, 4))]
    for i in range(args.warmup):
        step(cached[i % len(cached)])
    t0 = time.perf_counter()
    for i in range(args.steps):
        step(cached[i % len(cached)])
    model_only = args.steps * args.batch_size / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step(pre(_to_float(next(it), ds.meta.camera_keys)))
    end_to_end = args.steps * args.batch_size / (time.perf_counter() - t0)
    params = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    return {"model_only_samples_per_s": model_only, "end_to_end_samples_per_s": end_to_end,
            "trainable_params": params}


def bench_latency(ds, args) -> dict:
    args_1 = argparse.Namespace(**{**vars(args), "chunk": args.chunk})
    policy, pre = _make("modattn", ds, args_1)
    policy.config.n_action_steps = 1
    policy.reset()
    policy.eval()
    sample = ds[0]
    obs = {k: v.unsqueeze(0) for k, v in sample.items() if k.startswith("observation.")}
    obs = pre(_to_float({**obs, "task": [sample["task"]]}, ds.meta.camera_keys))
    times = []
    for i in range(args.latency_calls + 3):
        t0 = time.perf_counter()
        policy.select_action(obs)
        if i >= 3:
            times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    return {"select_action_ms_p50": statistics.median(times), "select_action_ms_p90": times[int(0.9 * (len(times) - 1))],
            "calls": len(times)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--root", type=Path, required=True, help="labelled LeRobot dataset")
    p.add_argument("--repo-id")
    p.add_argument("--policies", nargs="+", default=["modattn", "act"])
    p.add_argument("--preset", default="small", help="ModAttn preset (small, paper)")
    p.add_argument("--image-size", type=int, default=None, help="image size for both policies (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--chunk", type=int, default=10)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--latency-calls", type=int, default=30)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if not (args.root / "meta" / "info.json").exists():
        print(f"train_throughput: error: {args.root} is not a LeRobot dataset (no meta/info.json)", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.image_size is None:
        from modattn_train.configuration_modattn import PRESETS

        args.image_size = PRESETS[args.preset]["image_size"]
    torch.manual_seed(0)
    ds = _dataset(args.root, args.repo_id, args.chunk)
    _, pre = _make(args.policies[0], ds, args)
    result = {
        "dataset": str(args.root), "frames": ds.num_frames, "device": args.device,
        "torch_threads": torch.get_num_threads(), "batch_size": args.batch_size, "steps": args.steps,
        "image_size": args.image_size, "dataset_image_shape": list(ds.meta.features[ds.meta.camera_keys[0]]["shape"]),
        "modattn_preset": args.preset, "num_workers": args.num_workers,
        "data_only_samples_per_s": bench_data(ds, pre, args),
    }
    for kind in args.policies:
        result[kind] = bench_train(kind, ds, args)
    if "modattn" in args.policies:
        result["modattn"].update(bench_latency(ds, args))
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
