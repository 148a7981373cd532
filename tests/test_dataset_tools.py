"""Labelled datasets through LeRobot's own dataset tools (what `lerobot-edit-dataset` runs):
`delete_episodes`, `split_dataset` and `merge_datasets` keep the labels and the project's metadata
(recording, labeling, hierarchy), the policy's label lookup by `index` lines up after the tools
re-index the frames, and training and the module-error evaluation run on the results.

The labelled dataset is made by `modattn-data label` from a tiny panda dataset (black video, no
simulator) that carries its camera calibration as a recording does.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from lerobot.datasets.dataset_tools import (
    delete_episodes,
    merge_datasets,
    split_dataset,
)
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import (
    make_policy,
    make_policy_config,
    make_pre_post_processors,
)

from modattn_data.contract import (
    ACTION,
    ACTION_NAMES,
    LABEL_EE_POS,
    LABEL_FEATURES,
    LABEL_PREFIX,
    LABEL_TARGET_INDEX,
    LABEL_TARGET_POS,
    LABEL_VALID,
    SIM_TARGET_INDEX,
    SIM_TARGET_POS,
    STATE,
    feature_meta,
    image_key,
    with_feature_meta,
)
from modattn_data.hierarchy import HierarchySpec, default_hierarchy
from modattn_data.lerobot_compat import tracking_off

SIZE = 64
EPISODES, FRAMES = 5, 8
CAMERA = image_key("workspace")
CHUNK = 10
# A camera 1.5 m above the table looking straight down (OpenCV axes: x right, y down, z forward).
CALIBRATION = {
    "format_version": 1, "width": SIZE, "height": SIZE, "fx": 48.0, "fy": 48.0, "cx": 31.5, "cy": 31.5,
    "T_base_cam": [[0, -1, 0, 0.5], [-1, 0, 0, 0.0], [0, 0, -1, 1.5], [0, 0, 0, 1]],
    "robot": "panda", "camera": "workspace", "source": "sim",
}
PANDA_JOINTS = [f"robot0_joint{i}" for i in range(1, 8)]


def _raw_dataset(root: Path) -> Path:
    """5 episodes of a panda with a per-episode target (sim.target_pos / sim.target_index)."""
    from modattn_data.label.kinematics import ArmKinematics

    arm = ArmKinematics.for_robosuite("Panda")
    names = arm.joint_names + ["gripper"]
    features = {
        CAMERA: {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]},
        STATE: {"dtype": "float32", "shape": (len(names),), "names": names},
        ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        SIM_TARGET_POS: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        SIM_TARGET_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
    }
    features = with_feature_meta(features, recording={"robot": "panda", "cameras": ["workspace"]},
                                 camera_calibration={"workspace": CALIBRATION})
    ds = LeRobotDataset.create("local/raw", fps=20, features=features, root=root, robot_type="panda")
    rng = np.random.default_rng(0)
    home = np.array([0, 0.2, 0, -2.0, 0, 2.2, 0.78])
    for ep in range(EPISODES):
        target = np.array([0.45 + 0.05 * ep, -0.1 + 0.05 * ep, 0.02], np.float32)  # differs per episode
        for f in range(FRAMES):
            ds.add_frame({
                CAMERA: np.full((SIZE, SIZE, 3), 20 * ep, np.uint8),
                STATE: np.r_[home + rng.normal(0, 0.05, 7), 1.0].astype(np.float32),
                ACTION: np.r_[target + 0.1, 0, 0, 0, -1.0 if f < FRAMES // 2 else 1.0].astype(np.float32),
                SIM_TARGET_POS: target,
                SIM_TARGET_INDEX: np.array([ep % 3], np.int64),
                "task": f"pick up object {ep % 3}",
            })
        ds.save_episode()
    ds.finalize()
    return root


def _table(root: Path) -> pd.DataFrame:
    files = sorted((root / "data").glob("*/*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def _features(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())["features"]


@pytest.fixture(scope="module")
def labelled(tmp_path_factory) -> Path:
    from modattn_data.label.labeler import LabelConfig, label_dataset

    d = tmp_path_factory.mktemp("tools")
    raw = _raw_dataset(d / "raw")
    return label_dataset(LabelConfig(root=raw, out=d / "labelled"))  # no --calib: the recording's


@pytest.fixture(scope="module")
def edited(labelled, tmp_path_factory) -> dict[str, Path]:
    """What lerobot-edit-dataset's delete_episodes / split / merge operations produce."""
    d = tmp_path_factory.mktemp("edited")
    src = LeRobotDataset("local/labelled", root=labelled, video_backend="pyav")
    deleted = delete_episodes(src, [0, 2], output_dir=d / "deleted", repo_id="local/deleted")
    splits = split_dataset(src, {"train": [0, 1, 2], "val": [3, 4]}, output_dir=d / "split")
    merged = merge_datasets([splits["val"], splits["train"]], output_repo_id="local/merged", output_dir=d / "merged")
    return {"deleted": Path(deleted.root), "train": Path(splits["train"].root), "val": Path(splits["val"].root),
            "merged": Path(merged.root)}


# source episode of each episode of the results
SOURCE_EPISODES = {"deleted": [1, 3, 4], "train": [0, 1, 2], "val": [3, 4], "merged": [3, 4, 0, 1, 2]}


@pytest.mark.parametrize("name", list(SOURCE_EPISODES))
def test_label_metadata_survives_the_tools(labelled, edited, name):
    src, out = _features(labelled), _features(edited[name])
    assert set(LABEL_FEATURES) <= set(out)
    for kind in ("recording", "camera_calibration", "labeling", "hierarchy"):
        assert feature_meta(out, kind) is not None and feature_meta(out, kind) == feature_meta(src, kind), kind
    used = feature_meta(out, "labeling")["calibration"]
    assert {k: used[k] for k in CALIBRATION} == CALIBRATION
    assert HierarchySpec.load(edited[name]).to_dict() == default_hierarchy().to_dict()
    info = json.loads((edited[name] / "meta" / "info.json").read_text())
    assert info["total_episodes"] == len(SOURCE_EPISODES[name])


@pytest.mark.parametrize("name", ["deleted", "merged"])
def test_labels_line_up_after_reindexing(labelled, edited, name):
    """The tools rewrite `index` (0..N-1 in the new order); the policy's LabelTable, read from the
    result, gives each frame the labels the source had for that frame."""
    from modattn_train.supervision import LabelTable

    src, out = _table(labelled), _table(edited[name])
    assert out["index"].tolist() == list(range(len(out)))
    keys = [LABEL_TARGET_POS, LABEL_EE_POS, LABEL_TARGET_INDEX, LABEL_VALID]
    table = LabelTable(edited[name], keys)
    looked_up = table.lookup(torch.as_tensor(out["index"].to_numpy()))
    by_frame = src.set_index(["episode_index", "frame_index"])
    old_ep = np.asarray(SOURCE_EPISODES[name])[out["episode_index"].to_numpy()]
    for key in keys:
        mine = np.stack(out[key].to_numpy()).reshape(len(out), -1)
        theirs = np.stack([by_frame.loc[(e, f), key] for e, f in zip(old_ep, out["frame_index"])]).reshape(len(out), -1)
        np.testing.assert_array_equal(mine, theirs, err_msg=key)
        np.testing.assert_array_equal(looked_up[key].numpy(), mine.astype(looked_up[key].numpy().dtype), err_msg=key)


def _loader(root: Path, episodes=None):
    ds = LeRobotDataset(f"local/{root.name}", root=root, episodes=episodes, video_backend="pyav",
                        delta_timestamps={ACTION: [i / 20 for i in range(CHUNK)]})
    return ds, torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("name", ["deleted", "merged"])
def test_training_and_module_errors_on_edited_datasets(edited, name, tmp_path):
    """LeRobot's make_policy from the result's metadata (config defaults), a few optimiser steps on
    batches as lerobot-train makes them (the preprocessor drops label.*: the policy looks them up
    by index), then the module-error evaluation on the result."""
    from modattn_data.eval.module_errors import main as module_errors

    root = edited[name]
    ds, dl = _loader(root)
    cfg = make_policy_config("modattn", device="cpu", hierarchical=False, optimizer_lr=1e-3)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    assert policy.spec.to_dict() == default_hierarchy().to_dict()
    # positions are normalised with the labels' statistics, also where the tool's stats.json lacks them
    valid = _table(root)[LABEL_VALID].map(lambda v: float(np.ravel(v)[0]) > 0.5).to_numpy()
    ee = np.stack(_table(root)[LABEL_EE_POS].to_numpy())[valid]
    np.testing.assert_allclose(policy.label_norm.mean__label__ee_pos.numpy(), ee.mean(0), atol=1e-5)
    opt = torch.optim.AdamW(policy.get_optim_params(), cfg.optimizer_lr)
    policy.train()
    for step, raw in enumerate(dl):
        batch = pre(raw)
        assert not any(k.startswith(LABEL_PREFIX) for k in batch)
        labels = policy._labels(batch, "cpu")
        for key in (LABEL_TARGET_POS, LABEL_TARGET_INDEX):
            np.testing.assert_array_equal(labels[key].numpy(), raw[key].reshape(labels[key].shape).numpy())
        loss, _ = policy.forward(batch)
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        if step == 2:
            break
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    report = tmp_path / "modules.json"
    assert module_errors(["--policy", str(ckpt), "--root", str(root), "--repo-id", f"local/{root.name}",
                          "--episodes", "0", "1", "--json", str(report)]) == 0
    res = json.loads(report.read_text())
    assert res["frames"] == 2 * FRAMES
    for key in ("TAR3D_err_m", "EE3D_err_m", "LANG_acc", "CTRL_goal_err_m"):
        assert math.isfinite(res[key]), (key, res[key])
    assert 0.0 < res["LANG_p"] <= 1.0  # LANG's softmax probability of the labelled object


@pytest.mark.slow
def test_lerobot_edit_dataset_then_lerobot_train(labelled, tmp_path):
    """As a user would: `lerobot-edit-dataset ... delete_episodes` on a labelled dataset, then the real
    `lerobot-train --policy.type=modattn` entry point on the result."""
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    root = tmp_path / "cli_deleted"

    def run(*args: str) -> None:
        proc = subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True, timeout=600, check=False)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]

    run(bin_dir / "lerobot-edit-dataset", "--repo_id=local/labelled", f"--root={labelled}",
        "--new_repo_id=local/cli_deleted", f"--new_root={root}", "--operation.type=delete_episodes",
        "--operation.episode_indices=[0, 2]")
    assert feature_meta(_features(root), "hierarchy") == default_hierarchy().to_dict()
    run(bin_dir / "lerobot-train", "--policy.type=modattn", "--dataset.repo_id=local/cli_deleted",
        f"--dataset.root={root}", "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(),
        "--policy.push_to_hub=false", "--num_workers=0", "--steps=2", "--batch_size=4", "--save_freq=2",
        "--log_freq=1", f"--output_dir={tmp_path / 'train'}")
    ckpt = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((ckpt / "config.json").read_text())
    assert json.loads(saved["hierarchy_json"]) == default_hierarchy().to_dict()


def test_separately_labelled_datasets_merge(labelled, tmp_path):
    """Two label runs of recordings made alike carry equal metadata (no counts, paths or time
    stamps), which merge_datasets requires of every non-video feature."""
    from modattn_data.label.labeler import LabelConfig, label_dataset

    again = label_dataset(LabelConfig(root=labelled.parent / "raw", out=tmp_path / "again"))
    assert _features(again) == _features(labelled)
    merged = merge_datasets([LeRobotDataset("local/labelled", root=labelled, video_backend="pyav"),
                             LeRobotDataset("local/again", root=again, video_backend="pyav")],
                            output_repo_id="local/both", output_dir=tmp_path / "both")
    assert merged.meta.total_episodes == 2 * EPISODES
    assert feature_meta(merged.meta.features, "labeling") == feature_meta(_features(labelled), "labeling")
