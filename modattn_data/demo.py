"""`make demo`: the whole path on the built-in simulated scene, small enough for 2 CPU cores.

record (Panda, all three tasks) -> label (with the calibration the recording carries) -> lerobot-train
(ModAttn, small preset) -> evaluate in the scene, each through the real command a user would type;
their output goes to <out>/logs/. Ends with a summary a person can read, also written to
<out>/summary.md. Re-running continues where it stopped (each step is skipped when its result is
already there); `make clean-demo` starts over.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modattn_data.cli import echo, run_command
from modattn_data.config import parse_config
from modattn_data.errors import ConfigError
from modattn_data.runner import Step, bin_path

logger = logging.getLogger("modattn.demo")

ROBOT = "panda"
REPO_ID = "modattn/demo_panda"
# The policy the repository ships (experiments/cpu_scale.py trained it, experiments/state_history.py
# fine-tuned it; its README.md says how); the demo evaluates it on the
# same episodes as its own tiny policy.
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "checkpoints" / "panda_small"


@dataclass
class DemoConfig:
    """Record, label, train and evaluate on the simulated scene (the `make demo` path)."""

    # Folder for everything the demo writes.
    out: str = "demo_out"
    episodes: int = 24
    camera_size: int = 128
    # lerobot-train steps.
    steps: int = 800
    batch_size: int = 32
    eval_episodes: int = 6
    workers: int = 2

    def validate(self) -> None:
        for name in ("episodes", "steps", "batch_size", "eval_episodes", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 16 <= self.camera_size <= 2048:
            raise ConfigError(f"--camera-size must be between 16 and 2048 pixels, got {self.camera_size}")


def label_check(labeled: Path) -> dict:
    """How far the labels are from the simulator's truth (the labeler never reads sim.*)."""
    import pandas as pd

    df = pd.concat(pd.read_parquet(p) for p in sorted((labeled / "data").rglob("*.parquet")))
    ee = np.stack(df["label.ee_pos"]) - np.stack(df["sim.ee_pos"])
    vis = np.stack(df["label.target_visible"]).reshape(-1)
    return {
        "frames": int(len(df)),
        "fk_err_max_mm": float(1000 * np.abs(np.linalg.norm(ee, axis=1)).max()),
        "target_visible": float(vis.mean()),
    }


def weights_digest(policy_dir: Path) -> str:
    """The first 12 hex digits of the SHA-256 of a checkpoint's weights (model.safetensors)."""
    import hashlib

    return hashlib.sha256((policy_dir / "model.safetensors").read_bytes()).hexdigest()[:12]


def training_curve(train_dir: Path) -> dict:
    """First and last logged training loss, from lerobot-train's log."""
    import re

    text = (train_dir.parent / "logs" / "train.log").read_text() if (train_dir.parent / "logs" / "train.log").exists() else ""
    losses = [float(m) for m in re.findall(r"\bloss:([0-9.]+)", text)]
    return {"first_loss": losses[0] if losses else None, "last_loss": losses[-1] if losses else None, "logged": len(losses)}


def main(argv: list[str] | None = None) -> int:
    from modattn_data.lerobot_compat import tracking_off

    args = parse_config(DemoConfig, argv, prog="python -m modattn_data.demo")
    args.validate()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    step = Step(out)
    data = out / "data" / f"{ROBOT}_all"
    labeled = out / "data" / f"{ROBOT}_all_labeled"
    train = out / "train"
    ckpt = train / "checkpoints" / "last" / "pretrained_model"
    t_start = time.time()
    mdata = bin_path("modattn-data")

    step.run("record", [mdata, "record", "--robot", ROBOT, "--task", "all", "--episodes", str(args.episodes),
                        "--root", str(data), "--repo-id", REPO_ID, "--camera-size", str(args.camera_size),
                        "--workers", str(args.workers), "--quiet"], done=data / "meta" / "info.json")
    # the recording carries its camera's calibration: label needs no --calib
    step.run("label", [mdata, "label", "--root", str(data), "--out", str(labeled), "--preview", "4"],
             done=labeled / "meta" / "info.json")
    step.run("train", [bin_path("lerobot-train"), "--policy.type=modattn", "--policy.preset=small",
                       f"--dataset.repo_id={REPO_ID}", f"--dataset.root={labeled}",
                       "--dataset.video_backend=pyav", f"--output_dir={train}", f"--steps={args.steps}",
                       f"--batch_size={args.batch_size}", f"--save_freq={args.steps}", f"--log_freq={max(1, args.steps // 16)}",
                       "--num_workers=1", "--policy.device=cpu", tracking_off(),
                       "--policy.push_to_hub=false", f"--job_name=demo_{ROBOT}"], done=ckpt / "config.json")
    step.run("eval", [mdata, "eval", "--policy", str(ckpt), "--robot", ROBOT, "--episodes", str(args.eval_episodes),
                      "--workers", str(args.workers), "--out", str(out / "eval"), "--quiet"], done=out / "eval" / "results.json")
    shipped = None
    if (SHIPPED_POLICY / "config.json").exists():
        # one folder per version of the shipped weights: an updated checkout evaluates the new ones
        shipped_out = out / f"eval_shipped_{weights_digest(SHIPPED_POLICY)}"
        step.run("eval_shipped", [mdata, "eval", "--policy", str(SHIPPED_POLICY), "--robot", ROBOT,
                                  "--episodes", str(args.eval_episodes), "--workers", str(args.workers),
                                  "--out", str(shipped_out), "--quiet"],
                 done=shipped_out / "results.json")
        shipped = json.loads((shipped_out / "results.json").read_text())["summary"]
    else:
        logger.warning("no shipped policy at %s: only the demo's own policy is evaluated", SHIPPED_POLICY)

    info = json.loads((data / "meta" / "info.json").read_text())
    checks = label_check(labeled)
    curve = training_curve(train)
    ev = json.loads((out / "eval" / "results.json").read_text())["summary"]
    fmt = lambda v, unit="": "n/a" if v is None else f"{v:.2f}{unit}"  # noqa: E731
    lines = [
        "# modattn demo summary",
        "",
        f"- recorded: {info['total_episodes']} Panda episodes (pick, push, putdown), {info['total_frames']} frames "
        f"at {args.camera_size}x{args.camera_size}, in {data}",
        f"- labelled: {checks['frames']} frames; FK end-effector vs simulator truth: max error "
        f"{checks['fk_err_max_mm']:.2g} mm; target visible in {100 * checks['target_visible']:.0f}% of frames; "
        f"previews in {labeled / 'previews'}",
        f"- trained: ModAttn small preset, {args.steps} steps of batch {args.batch_size} on the CPU; "
        f"loss {fmt(curve['first_loss'])} -> {fmt(curve['last_loss'])}; checkpoint {ckpt}",
        f"- evaluated on {ev['episodes']} new layouts with held-out instruction phrasings: success "
        f"{100 * ev['success_rate']:.0f}% (95% interval {100 * ev['success_ci95'][0]:.0f}-{100 * ev['success_ci95'][1]:.0f}%); module errors TAR3D {fmt(ev.get('TAR3D_cm'), ' cm')}, "
        f"EE3D {fmt(ev.get('EE3D_cm'), ' cm')}, DISP {fmt(ev.get('DISP_cm'), ' cm')}",
    ]
    if shipped is not None:
        lo, hi = shipped["success_ci95"]
        lines.append(
            f"- shipped policy ({SHIPPED_POLICY.relative_to(SHIPPED_POLICY.parents[1])}; its README.md says how it was trained) on the same "
            f"{shipped['episodes']} episodes: success {100 * shipped['success_rate']:.0f}% (95% interval "
            f"{100 * lo:.0f}-{100 * hi:.0f}%); module errors TAR3D {fmt(shipped.get('TAR3D_cm'), ' cm')}, "
            f"EE3D {fmt(shipped.get('EE3D_cm'), ' cm')}, DISP {fmt(shipped.get('DISP_cm'), ' cm')}"
        )
    lines += [
        "",
        "A demo this small (a few dozen demonstrations, minutes of CPU training) shows the path working end to",
        "end; it is not expected to succeed at the tasks. The shipped policy shows what the full recipe gives",
        "(docs/results/state_history/state_history.md; a few episodes give a wide interval).",
        "",
        "step times: " + ", ".join(f"{k} {v:.0f}s" for k, v in step.times.items()) + f"; total {time.time() - t_start:.0f}s",
    ]
    summary = "\n".join(lines)
    (out / "summary.md").write_text(summary + "\n")
    echo("\n" + summary)
    return 0


if __name__ == "__main__":
    sys.exit(run_command("python -m modattn_data.demo", main))
