"""`modattn-data render`: a video of an episode with the policy's module outputs overlaid (the paper's
runtime figure): TAR2D's attention over the image (yellow), the object LANG picked (text), TAR3D
(blue) and EE3D (red) projected into the image with the camera calibration the dataset was labelled
with (when it has none, TAR2D's / EE2D's image-space outputs are drawn instead), and |DISP| in cm.

    modattn-data render --policy CKPT --root DATASET --episode 0 --out episode0.mp4 [--jsonl FILE]

`modattn-data eval --video` draws the same overlay (`draw_frame`) live on its rollouts, projecting
with the simulated camera's exact calibration (`calibration_projector`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.errors import ConfigError

logger = logging.getLogger(__name__)

YELLOW, BLUE, RED, WHITE = (0, 230, 255), (255, 80, 0), (0, 0, 255), (255, 255, 255)  # BGR


@dataclass
class RenderConfig:
    """Render an episode with the policy's module outputs overlaid."""

    # Checkpoint folder (<output_dir>/checkpoints/last/pretrained_model).
    policy: Path | None = None
    # LeRobot dataset with the episode.
    root: Path | None = None
    # Repo id of the dataset (default: local/<root name>).
    repo_id: str | None = None
    episode: int = 0
    # Output video (.mp4).
    out: Path | None = None
    # Rendered frame size in pixels.
    size: int = 448
    # Module whose image attention is drawn.
    attention_module: str = "TAR2D"
    # Also write every frame's module outputs here (JSON lines).
    jsonl: Path | None = None
    # Replace the episode's instruction (free-form text works).
    instruction: str | None = None

    def validate(self) -> None:
        if self.policy is None:
            raise ConfigError("--policy is required: a checkpoint folder (<output_dir>/checkpoints/last/pretrained_model)")
        self.policy = Path(self.policy)
        if not self.policy.is_dir():
            raise ConfigError(f"--policy {self.policy} is not a folder; pass <output_dir>/checkpoints/last/pretrained_model")
        if self.root is None:
            raise ConfigError("--root is required: the LeRobot dataset that holds the episode")
        self.root = Path(self.root)
        if not (self.root / "meta" / "info.json").is_file():
            raise ConfigError(f"--root {self.root} is not a LeRobot dataset (no meta/info.json); pass the dataset's root folder")
        if self.out is None:
            raise ConfigError("--out FILE.mp4 is required: where to write the video")
        self.out = Path(self.out)
        if self.out.suffix.lower() != ".mp4":
            raise ConfigError(f"--out {self.out}: the video is an mp4 file; use a .mp4 name")
        if self.episode < 0:
            raise ConfigError(f"--episode must be >= 0, got {self.episode}")
        if self.size < 64:
            raise ConfigError(f"--size must be at least 64 pixels, got {self.size}")
        if self.jsonl is not None:
            self.jsonl = Path(self.jsonl)


def calibration_projector(calib):
    """project(points (N, 3) in the robot base frame) -> [(u, v) in [0, 1] or None behind the
    camera] for a `CameraCalibration` (what `draw_frame` takes as `project`)."""

    def project(points: np.ndarray) -> list[tuple[float, float] | None]:
        uv_px, in_front = calib.project(np.asarray(points).reshape(-1, 3))
        uv = calib.normalize_uv(uv_px)
        return [tuple(p) if ok else None for p, ok in zip(uv, in_front, strict=True)]

    return project


def _projector(root: Path):
    from modattn_data.contract import feature_meta
    from modattn_data.label.calibration import CameraCalibration

    features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
    data = (feature_meta(features, "labeling") or {}).get("calibration")  # the labels' calibration
    if data is None:
        return None
    return calibration_projector(CameraCalibration.from_dict(data))


def draw_frame(img: np.ndarray, mods: dict, i: int, size: int, attention_module: str, project) -> np.ndarray:
    """The overlay on one frame, as a (size, size, 3) uint8 BGR image. img: (H, W, 3) uint8 RGB;
    mods: module outputs of a batch (`ModAttnPolicy.module_outputs`; {} draws the plain frame);
    i: row in that batch; project: `calibration_projector(...)` or None (image-space outputs)."""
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


def render(cfg: RenderConfig) -> Path:
    """Write `cfg.out` (and `cfg.jsonl`): the episode with the module outputs drawn on every frame."""
    import cv2

    from modattn_data.eval.module_errors import episode_frames, load_policy_and_processors

    cfg.validate()
    policy, pre, post = load_policy_and_processors(cfg.policy)
    ds = episode_frames(cfg.root, [cfg.episode], chunk=policy.config.chunk_size, repo_id=cfg.repo_id)
    if cfg.attention_module not in policy.spec.module_names:
        raise ConfigError(f"--attention-module {cfg.attention_module} is not a module; modules: {', '.join(policy.spec.module_names)}")
    project = _projector(cfg.root)
    cam = policy.config.camera_key
    size, out = cfg.size, cfg.out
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
            if cfg.instruction:
                raw["task"] = [cfg.instruction] * len(raw["task"])
            policy.predict_action_chunk(pre(raw))
            mods = policy.last_module_outputs
            for i in range(images.shape[0]):
                writer.write(draw_frame(images[i], mods, i, size, cfg.attention_module, project))
                records.append({"frame_index": int(raw["frame_index"][i]), "task": raw["task"][i], **_jsonable(mods, i)})
    writer.release()
    if cfg.jsonl:
        cfg.jsonl.write_text("".join(json.dumps(r) + "\n" for r in records))
    logger.info("wrote %s (%d frames)", out, len(records))
    return out


def main(argv: list[str] | None = None) -> int:
    path = render(parse_config(RenderConfig, argv, prog="modattn-data render"))
    echo(f"wrote {path}")
    return 0
