"""`modattn-data render`: a video of an episode with the policy's module outputs overlaid (the paper's
runtime figure): TAR2D's attention over the image (yellow), the object LANG picked (text), TAR3D
(blue) and EE3D (red) projected into the image with the dataset's camera calibration (when the
dataset has none, TAR2D's / EE2D's image-space outputs are drawn instead), and |DISP| in cm.

    modattn-data render --policy CKPT --root DATASET --episode 0 --out episode0.mp4 [--jsonl FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch

from modattn_data.cli import echo
from modattn_data.errors import ConfigError

logger = logging.getLogger(__name__)

YELLOW, BLUE, RED, WHITE = (0, 230, 255), (255, 80, 0), (0, 0, 255), (255, 255, 255)  # BGR


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="modattn-data render", description=__doc__.split("\n")[0])
    p.add_argument("--policy", type=Path, required=True, help="checkpoint folder (…/pretrained_model)")
    p.add_argument("--root", type=Path, required=True, help="LeRobot dataset with the episode")
    p.add_argument("--repo-id", help="repo id of the dataset (default: local/<root name>)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="output video (.mp4)")
    p.add_argument("--size", type=int, default=448, help="rendered frame size in pixels")
    p.add_argument("--attention-module", default="TAR2D", help="module whose image attention is drawn")
    p.add_argument("--jsonl", type=Path, help="also write every frame's module outputs here")
    p.add_argument("--instruction", help="replace the episode's instruction (free-form text works)")
    return p


def _projector(root: Path):
    path = root / "meta" / "modattn_calibration.json"
    if not path.exists():
        return None
    from modattn_data.label.calibration import CameraCalibration

    calib = CameraCalibration.load(path)

    def project(points: np.ndarray) -> list[tuple[float, float] | None]:
        uv_px, in_front = calib.project(points.reshape(-1, 3))
        uv = calib.normalize_uv(uv_px)
        return [tuple(p) if ok else None for p, ok in zip(uv, in_front, strict=True)]

    return project


def draw_frame(img: np.ndarray, mods: dict, i: int, size: int, attention_module: str, project) -> np.ndarray:
    """img: (H, W, 3) uint8 RGB; mods: module outputs of a batch; i: row in that batch."""
    import cv2

    frame = cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), (size, size), interpolation=cv2.INTER_NEAREST)
    if attention_module in mods:
        att = mods[attention_module]["attention_image"][i].numpy()
        att = cv2.resize(att / max(float(att.max()), 1e-8), (size, size), interpolation=cv2.INTER_NEAREST)
        overlay = np.zeros_like(frame)
        overlay[:] = YELLOW
        alpha = (0.55 * att)[..., None]
        frame = (frame * (1 - alpha) + overlay * alpha).astype(np.uint8)

    def dot(uv, colour, label):
        if uv is None or not np.all(np.isfinite(uv)):
            return
        x, y = int(uv[0] * size), int(uv[1] * size)
        cv2.circle(frame, (x, y), max(4, size // 80), colour, -1)
        cv2.putText(frame, label, (x + 6, y - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)

    for name, uv_module, colour in (("TAR3D", "TAR2D", BLUE), ("EE3D", "EE2D", RED)):
        uv = None
        if project is not None and name in mods and "value" in mods[name]:
            uv = project(mods[name]["value"][i].numpy())[0]
        elif uv_module in mods and "value" in mods[uv_module]:
            uv = mods[uv_module]["value"][i].numpy()
        dot(uv, colour, name)
    lines = []
    if "LANG" in mods and "names" in mods["LANG"]:
        lines.append(f"object: {mods['LANG']['names'][i]} ({float(mods['LANG']['probs'][i].max()):.2f})")
    if "DISP" in mods and "value" in mods["DISP"]:
        lines.append(f"|disp| = {100 * float(mods['DISP']['value'][i].norm()):.1f} cm")
    for k, text in enumerate(lines):
        cv2.putText(frame, text, (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, WHITE, 1, cv2.LINE_AA)
    return frame


def _jsonable(mods: dict, i: int) -> dict:
    out = {}
    for m, entry in mods.items():
        e = {}
        if "value" in entry:
            e["value"] = [round(float(x), 5) for x in entry["value"][i]]
        if "names" in entry:
            e["object"] = entry["names"][i]
        att = entry["attention_image"][i]
        r, c = divmod(int(att.flatten().argmax()), att.shape[1])
        e["attention_peak_patch"] = [r, c]
        out[m] = e
    return out


def render(policy_path: Path, root: Path, episode: int, out: Path, size: int = 448,
           attention_module: str = "TAR2D", jsonl: Path | None = None, instruction: str | None = None,
           repo_id: str | None = None) -> Path:
    import cv2

    from modattn_data.eval.module_errors import EvalError, episode_frames, load_policy_and_processors

    try:
        policy, pre, post = load_policy_and_processors(policy_path)
        ds = episode_frames(root, [episode], chunk=policy.config.chunk_size, repo_id=repo_id)
    except (EvalError, FileNotFoundError) as e:
        raise ConfigError(str(e)) from None
    if attention_module not in policy.spec.module_names:
        raise ConfigError(f"--attention-module {attention_module} is not a module; modules: {policy.spec.module_names}")
    project = _projector(root)
    cam = policy.config.camera_key
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(ds.meta.fps), (size, size))
    if not writer.isOpened():
        raise ConfigError(f"cannot write a video to {out} (OpenCV has no mp4v writer here)")
    records = []
    dl = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=False)
    with torch.no_grad():
        for raw in dl:
            raw = {k: v for k, v in raw.items() if not k.startswith("label.")}
            if raw[cam].dtype == torch.uint8:
                raw[cam] = raw[cam].float() / 255.0
            images = (raw[cam].permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255).astype(np.uint8)
            if instruction:
                raw["task"] = [instruction] * len(raw["task"])
            policy.predict_action_chunk(pre(raw))
            mods = policy.last_module_outputs
            for i in range(images.shape[0]):
                writer.write(draw_frame(images[i], mods, i, size, attention_module, project))
                records.append({"frame_index": int(raw["frame_index"][i]), "task": raw["task"][i], **_jsonable(mods, i)})
    writer.release()
    if jsonl:
        jsonl.write_text("".join(json.dumps(r) + "\n" for r in records))
    logger.info("wrote %s (%d frames)", out, len(records))
    return out


def main(argv: list[str]) -> int:
    ns = _parser().parse_args(argv)
    if not ns.policy.is_dir():
        raise ConfigError(f"--policy {ns.policy} is not a folder; pass <output_dir>/checkpoints/last/pretrained_model")
    if ns.size < 64:
        raise ConfigError("--size must be at least 64 pixels")
    path = render(ns.policy, ns.root, ns.episode, ns.out, ns.size, ns.attention_module, ns.jsonl,
                  ns.instruction, ns.repo_id)
    echo(f"wrote {path}")
    return 0
