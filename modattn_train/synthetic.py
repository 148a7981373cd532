"""A tiny synthetic *labelled* LeRobot dataset (data contract of docs/data_contract.md), for tests and
benchmarks when no recorded data is at hand.

The scene is drawn, not simulated: coloured squares (objects) on a grey table and a white dot (the
end-effector) that moves to the instructed object. The labels are exact by construction: the 3-D
positions are a fixed affine map of the image coordinates, so a policy can learn every module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from modattn_data.contract import (
    ACTION,
    ACTION_NAMES,
    GRIPPER_STATE_NAME,
    LABEL_DISPLACEMENT,
    LABEL_EE_POS,
    LABEL_FEATURES,
    LABEL_TARGET_INDEX,
    LABEL_TARGET_POS,
    LABEL_VALID,
    STATE,
    image_key,
    uv_key,
    visible_key,
    with_feature_meta,
)
from modattn_data.hierarchy import HierarchySpec, default_hierarchy

# What `modattn-data label` records about how labels were made, for the drawn scene.
SYNTHETIC_LABELING = {"target_rule": "synthetic", "camera": "workspace", "neighbours": False}

COLOURS = {"red": (220, 30, 30), "blue": (30, 60, 220), "green": (30, 180, 60)}
NAMES = ("cube", "pepsi", "bottle")  # colour i <-> object i
VERBS = ("pick up the {c} {o}", "grab the {c} {o}", "push the {c} {o}")


def uv_to_pos(uv: np.ndarray, z: float) -> np.ndarray:
    return np.array([0.3 + 0.4 * uv[1], -0.3 + 0.6 * uv[0], z], dtype=np.float32)


def make_synthetic_dataset(
    root: str | Path,
    episodes: int = 4,
    frames: int = 12,
    image_size: int = 64,
    state_dim: int = 8,
    fps: int = 20,
    use_videos: bool = True,
    seed: int = 0,
    spec: HierarchySpec | None = None,
    repo_id: str = "local/modattn_synthetic",
):
    """Write the dataset to `root` and return it (a `LeRobotDataset`). It carries its object names
    (``recording``), `SYNTHETIC_LABELING` and the hierarchy spec (`spec`, default: the paper's) where
    `modattn-data record` and `modattn-data label` put them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    hw = image_size
    cam = image_key(SYNTHETIC_LABELING["camera"])
    features = {
        cam: {
            "dtype": "video" if use_videos else "image", "shape": (hw, hw, 3),
            "names": ["height", "width", "channels"],
        },
        STATE: {"dtype": "float32", "shape": (state_dim,),
                "names": [f"joint_{i}" for i in range(state_dim - 1)] + [GRIPPER_STATE_NAME]},
        ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        **LABEL_FEATURES,
    }
    features = with_feature_meta(
        features,
        recording={"robot": "synthetic", "cameras": [SYNTHETIC_LABELING["camera"]], "objects": list(NAMES)},
        labeling=dict(SYNTHETIC_LABELING),
        hierarchy=(spec or default_hierarchy()).to_dict(),
    )
    ds = LeRobotDataset.create(repo_id, fps=fps, features=features, root=root, robot_type="synthetic",
                               use_videos=use_videos, video_backend="pyav")
    joint_map = rng.normal(size=(state_dim - 1, 3)).astype(np.float32)
    half = max(2, hw // 16)
    for ep in range(episodes):
        obj_uv = rng.uniform(0.15, 0.85, size=(len(NAMES), 2)).astype(np.float32)
        target = int(rng.integers(len(NAMES)))
        colour = list(COLOURS)[target]
        task = VERBS[ep % len(VERBS)].format(c=colour, o=NAMES[target])
        ee_uv = rng.uniform(0.1, 0.9, size=2).astype(np.float32)
        ee_z = 0.25
        for t in range(frames):
            img = np.full((hw, hw, 3), 110, dtype=np.uint8)
            for i, (u, v) in enumerate(obj_uv):
                cx, cy = int(u * hw), int(v * hw)
                img[max(cy - half, 0):cy + half, max(cx - half, 0):cx + half] = COLOURS[list(COLOURS)[i]]
            ex, ey = int(ee_uv[0] * hw), int(ee_uv[1] * hw)
            img[max(ey - 1, 0):ey + 2, max(ex - 1, 0):ex + 2] = 255
            ee_pos = uv_to_pos(ee_uv, ee_z)
            tgt_pos = uv_to_pos(obj_uv[target], 0.02)
            nxt_uv = ee_uv + 0.25 * (obj_uv[target] - ee_uv)
            nxt_z = ee_z + 0.25 * (0.02 - ee_z)
            goal = np.concatenate([uv_to_pos(nxt_uv, nxt_z), [np.pi, 0.0, 0.0],
                                   [1.0 if t > frames * 0.7 else -1.0]]).astype(np.float32)
            state = np.concatenate([joint_map @ ee_pos, [1.0 if t <= frames * 0.7 else 0.0]]).astype(np.float32)
            ds.add_frame({
                cam: img,
                STATE: state,
                ACTION: goal,
                LABEL_EE_POS: ee_pos,
                LABEL_TARGET_POS: tgt_pos,
                LABEL_DISPLACEMENT: (tgt_pos - ee_pos).astype(np.float32),
                uv_key("ee"): ee_uv.copy(),
                uv_key("target"): obj_uv[target].copy(),
                visible_key("ee"): np.ones(1, np.float32),
                visible_key("target"): np.ones(1, np.float32),
                LABEL_VALID: np.ones(1, np.float32),
                LABEL_TARGET_INDEX: np.array([target], dtype=np.int64),
                "task": task,
            })
            ee_uv, ee_z = nxt_uv.astype(np.float32), nxt_z
        ds.save_episode()
    ds.finalize()
    return ds
