"""Preview PNGs of a labelled dataset: the camera frame with the EE and target points and patches."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from modattn_data.contract import LABEL_VALID, uv_key, visible_key
from modattn_data.label.compute import neighbour_patches, patch_index

logger = logging.getLogger(__name__)

EE_COLOUR = (0, 0, 255)  # BGR red
TARGET_COLOUR = (0, 200, 0)  # BGR green
MIN_PREVIEW_SIDE = 448


def _draw_point(img: np.ndarray, uv: np.ndarray, grid_hw, colour, neighbours: int, label: str) -> None:
    h, w = img.shape[:2]
    gh, gw = grid_hw
    if not np.isfinite(uv).all():
        return
    rc = patch_index(uv[None], grid_hw)
    for r, c in neighbour_patches(rc, grid_hw, neighbours)[0]:
        if r < 0:
            continue
        x0, y0 = int(round(c * w / gw)), int(round(r * h / gh))
        x1, y1 = int(round((c + 1) * w / gw)), int(round((r + 1) * h / gh))
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), colour, 1 if (r, c) != tuple(rc[0]) else 2)
    x, y = float(uv[0]) * w, float(uv[1]) * h
    if 0 <= x < w and 0 <= y < h:
        cv2.circle(img, (int(x), int(y)), 4, colour, -1, lineType=cv2.LINE_AA)
        cv2.putText(img, label, (int(x) + 6, int(y) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def render_preview(rgb: np.ndarray, labels: dict[str, np.ndarray], grid_hw, neighbours: int = 0) -> np.ndarray:
    """BGR image (upscaled to >= MIN_PREVIEW_SIDE) with the labelled points and patches drawn."""
    img = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    scale = max(1, int(np.ceil(MIN_PREVIEW_SIDE / max(img.shape[:2]))))
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    _draw_point(img, labels[uv_key("ee")], grid_hw, EE_COLOUR, neighbours, "EE")
    _draw_point(img, labels[uv_key("target")], grid_hw, TARGET_COLOUR, neighbours, "target")
    return img


def write_previews(root: Path, cam_key: str, n: int, grid_hw=(28, 28), neighbours: int = 0) -> list[Path]:
    """Write ``n`` PNGs of evenly spaced frames to ``<root>/previews/``: frames where both points are
    visible, else where the EE is, else any frame with EE labels (a frame without labels shows nothing)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root, video_backend="pyav")
    hf = ds.hf_dataset.with_format("numpy")
    ok = np.asarray(hf[LABEL_VALID]).reshape(-1) > 0
    ee_vis = np.asarray(hf[visible_key("ee")]).reshape(-1) > 0
    tg_vis = np.asarray(hf[visible_key("target")]).reshape(-1) > 0
    valid = np.array([], dtype=np.int64)
    for pick in (ok & ee_vis & tg_vis, ee_vis & tg_vis, ee_vis, ok):
        valid = np.flatnonzero(pick)
        if valid.size >= min(n, 1):
            break
    if valid.size == 0:
        logger.warning("no frame with a visible labelled point to preview")
        return []
    picks = valid[np.unique(np.linspace(0, valid.size - 1, num=min(n, valid.size)).round().astype(int))]
    out_dir = root / "previews"
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for idx in picks:
        item = ds[int(idx)]
        frame = item[cam_key].numpy()  # (C, H, W) float in [0, 1]
        rgb = (np.clip(frame.transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8)
        labels = {k: item[k].numpy() for k in (uv_key("ee"), uv_key("target"))}
        img = render_preview(rgb, labels, grid_hw, neighbours)
        path = out_dir / f"episode{int(item['episode_index']):04d}_frame{int(item['frame_index']):05d}.png"
        cv2.imwrite(str(path), img)
        written.append(path)
    (out_dir / "previews.json").write_text(
        json.dumps({"grid_hw": list(grid_hw), "neighbours": neighbours, "frames": [int(i) for i in picks]}, indent=2)
        + "\n"
    )
    logger.info("wrote %d previews to %s", len(written), out_dir)
    return written
