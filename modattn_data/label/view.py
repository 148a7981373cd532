"""`modattn-data view`: an episode of a labelled dataset as an mp4 with the label points drawn.

    modattn-data view --root LABELLED_DIR --episode 0 --out ep0.mp4 [--camera NAME] [--grid 28x28] [--neighbours]

Every frame of the episode, upscaled as the previews are (``preview.render_preview``: EE red,
target green, their patches of ``--grid``), with the frame index and "no target" / "invalid" where
``label.valid`` is 0, encoded with PyAV (H.264). A person checks a whole episode this way, not a
few preview frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import IMAGE_PREFIX_KEY, LABEL_VALID, feature_meta, uv_key
from modattn_data.errors import ConfigError, DatasetError

logger = logging.getLogger(__name__)


@dataclass
class ViewConfig:
    """Write an episode of a labelled dataset as an mp4 with the label points drawn."""

    # Labelled LeRobot dataset (modattn-data label).
    root: Path | None = None
    # Episode index.
    episode: int = 0
    # Output .mp4 file.
    out: Path | None = None
    # Camera (observation.images.<camera>); default: the one the labels were made for.
    camera: str | None = None
    # Patch grid drawn, HxW or N.
    grid: str = "28x28"
    # Draw the 8 neighbouring patches too.
    neighbours: bool = False

    def validate(self) -> None:
        from modattn_data.label.labeler import parse_grid

        if self.root is None or self.out is None:
            raise ConfigError("--root DIR and --out FILE.mp4 are required")
        self.root, self.out = Path(self.root), Path(self.out)
        if not (self.root / "meta" / "info.json").is_file():
            raise ConfigError(f"{self.root} is not a LeRobot dataset (no meta/info.json)")
        if self.out.suffix.lower() != ".mp4":
            raise ConfigError(f"--out {self.out}: the video is an .mp4 file")
        parse_grid(self.grid)


def write_episode_video(cfg: ViewConfig) -> Path:
    """Write ``cfg.out`` and return it."""
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from modattn_data.label.labeler import parse_grid
    from modattn_data.label.preview import render_preview

    cfg.validate()
    ds = LeRobotDataset(repo_id=f"local/{cfg.root.name}", root=cfg.root, video_backend="pyav")
    if uv_key("ee") not in ds.meta.features:
        raise DatasetError(f"{cfg.root} has no labels: run `modattn-data label --root {cfg.root}` first")
    made = feature_meta(ds.meta.features, "labeling") or {}
    camera = cfg.camera or made.get("camera")
    cam_key = f"{IMAGE_PREFIX_KEY}{camera}"
    if cam_key not in ds.meta.features:
        cams = [k for k in ds.meta.features if k.startswith(IMAGE_PREFIX_KEY)]
        raise ConfigError(f"{cfg.root} has no {cam_key}; cameras: {cams}")
    if not 0 <= cfg.episode < ds.meta.total_episodes:
        raise ConfigError(f"--episode {cfg.episode}: the dataset has episodes 0..{ds.meta.total_episodes - 1}")
    ep = ds.meta.episodes[cfg.episode]
    start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
    grid = parse_grid(cfg.grid)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    container = av.open(str(cfg.out), mode="w")
    stream = None
    try:
        for idx in range(start, stop):
            item = ds[idx]
            rgb = (np.clip(item[cam_key].numpy().transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8)
            labels = {k: item[k].numpy() for k in (uv_key("ee"), uv_key("target"))}
            img = render_preview(rgb, labels, grid, 1 if cfg.neighbours else 0)
            text = f"ep {cfg.episode} frame {int(item['frame_index'])}"
            if float(item[LABEL_VALID].reshape(-1)[0]) <= 0:
                text += " (label.valid 0)"
            cv2.putText(img, text, (6, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            if stream is None:
                stream = container.add_stream("libx264", rate=int(ds.meta.fps))
                stream.width, stream.height = img.shape[1] - img.shape[1] % 2, img.shape[0] - img.shape[0] % 2
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": "18", "preset": "ultrafast"}
            frame = av.VideoFrame.from_ndarray(
                np.ascontiguousarray(img[: stream.height, : stream.width, ::-1]), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    finally:
        container.close()
    logger.info("wrote %d frames of episode %d to %s", stop - start, cfg.episode, cfg.out)
    return cfg.out


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(ViewConfig, argv, prog="modattn-data view")
    out = write_episode_video(cfg)
    echo(f"wrote {out}")
    return 0
