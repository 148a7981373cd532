"""Label-consistent augmentation (modattn_train/augment.py) and the refusal of LeRobot image transforms
that move the image but not its attention labels.

On the synthetic dataset (modattn_train.synthetic: coloured squares at known uv, a white end-effector
dot), stored as lossless images so that the colour of a pixel says which object it belongs to.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.transforms.transforms import ImageTransformConfig, ImageTransforms, ImageTransformsConfig

from modattn_data.contract import uv_key, visible_key
from modattn_data.errors import ConfigError
from modattn_data.lerobot_compat import tracking_off
from modattn_train.augment import (
    colour_jitter,
    crop_images,
    crop_uv,
    geometric_transforms_of,
    geometric_transforms_of_config,
)
from modattn_train.configuration_modattn import ModAttnConfig
from modattn_train.synthetic import COLOURS, make_synthetic_dataset

REPO = "local/modattn_synthetic"
CHUNK = 10
CAM = "observation.images.workspace"
COLOUR_ONLY = {
    "brightness": ImageTransformConfig(type="ColorJitter", kwargs={"brightness": (0.8, 1.2)}),
    "hue": ImageTransformConfig(type="ColorJitter", kwargs={"hue": (-0.05, 0.05)}),
    "sharpness": ImageTransformConfig(type="SharpnessJitter", kwargs={"sharpness": (0.5, 1.5)}),
}


def _load(root, image_transforms=None):
    return LeRobotDataset(REPO, root=root, video_backend="pyav", image_transforms=image_transforms,
                          delta_timestamps={"action": [i / 20 for i in range(CHUNK)]})


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn_aug") / "ds"
    make_synthetic_dataset(root, episodes=3, frames=6, image_size=64, state_dim=8, use_videos=False)
    return root


@pytest.fixture(scope="module")
def ds(root):
    return _load(root)


def _setup(ds, **kw):
    cfg = ModAttnConfig(device="cpu", **kw)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=len(ds), shuffle=False))))
    return policy, batch


def _pixels(ds, img):
    """Normalised (B, 3, H, W) -> pixel values in [0, 1] with the dataset's stats (the test's own
    inverse of LeRobot's mean/std normaliser)."""
    st = ds.meta.stats[CAM]
    mean = torch.as_tensor(st["mean"], dtype=torch.float32).reshape(1, 3, 1, 1)
    std = torch.as_tensor(st["std"], dtype=torch.float32).reshape(1, 3, 1, 1)
    return img * std + mean


def _at(x, uv):
    """Pixel (B, 3) of images (B, 3, S, S) at uv (B, 2): the pixel that holds the point."""
    s = x.shape[-1]
    col = (uv[:, 0] * s).floor().long().clamp(0, s - 1)
    row = (uv[:, 1] * s).floor().long().clamp(0, s - 1)
    return x[torch.arange(x.shape[0]), :, row, col]


def _target_rgb(labels):
    names = list(COLOURS)
    return torch.tensor([COLOURS[names[int(i)]] for i in labels["label.target_index"].reshape(-1)],
                        dtype=torch.float32) / 255


def test_shift_and_crop_keep_the_uv_labels_on_the_objects(ds):
    policy, batch = _setup(ds, augment_shift=0.25, augment_crop_scale=0.6)
    img = policy._image(batch)
    labels = policy._labels(batch, img.device)
    target = _target_rgb(labels)
    # un-augmented: the labelled pixels are the target's colour and the end-effector's white
    x0 = _pixels(ds, img)
    assert torch.allclose(_at(x0, labels[uv_key("target")]), target, atol=2 / 255)
    assert (_at(x0, labels[uv_key("ee")]) > 0.95).all()
    torch.manual_seed(0)
    kept = left = 0
    for _ in range(60):
        aug, lab = policy.augment(img, labels)
        assert aug.shape == img.shape
        x = _pixels(ds, aug)
        for pt in ("target", "ee"):
            uv, vis = lab[uv_key(pt)], lab[visible_key(pt)].reshape(-1) > 0.5
            inside = ((uv >= 0) & (uv < 1)).all(1)
            assert torch.equal(vis, inside)  # visible exactly where the point is in the view
            kept += int(vis.sum())
            left += int((~vis).sum())
            got = _at(x, uv)[vis]
            if pt == "target":
                assert torch.allclose(got, target[vis], atol=3 / 255), "the target's uv left the target"
            else:
                assert (got > 0.9).all(), "the end-effector's uv left the white dot"
    assert kept > 500 and left > 20  # both cases drawn many times


def test_shift_and_crop_keep_the_uv_labels_on_the_scenes_segmentation(ds):
    """A rendered frame of the scene: each object's projected uv (through the simulator's exact
    calibration), moved by the augmentation, still falls on that object's segmentation mask, warped
    together with the image (as a fourth channel)."""
    from modattn_data.label.calibrate import calibration_from_sim
    from modattn_data.sim.objects import OBJECT_NAMES
    from modattn_data.sim.scene import make_env

    size = 128
    env = make_env("panda", camera_size=size, cameras=("workspace",), camera_segmentations="element")
    try:
        obs = env.reset()
        env.sim.forward()
        seg = obs["workspace_segmentation_element"][..., 0]  # geom id per pixel, upright image
        rgb = torch.as_tensor(obs["workspace_image"].copy()).permute(2, 0, 1).float() / 255
        m = env.sim.model
        calib = calibration_from_sim(env.sim, "workspace", size, size, "panda")
        px, front = calib.project(env.world_to_base(env.object_pos_world()))
        uv = torch.as_tensor(calib.normalize_uv(px), dtype=torch.float32)
        masks = torch.stack([torch.as_tensor(m.geom_bodyid[seg] == m.body_name2id(env.objects[n].root_body))
                             for n in OBJECT_NAMES]).float()
    finally:
        env.close()
    assert front.all()
    policy, _ = _setup(ds, augment_shift=0.25, augment_crop_scale=0.6)
    assert policy.config.image_size == size
    n = len(OBJECT_NAMES)
    img = torch.cat([rgb.expand(n, 3, size, size), masks[:, None]], dim=1)  # (objects, RGB + own mask, H, W)
    ones = torch.ones(n, 1)
    labels = {uv_key("target"): uv, visible_key("target"): ones, uv_key("ee"): uv.clone(), visible_key("ee"): ones}
    assert (_at(img, uv)[:, 3] == 1).all()  # un-augmented: every object's uv is on its own mask
    torch.manual_seed(2)
    kept = left = 0
    for _ in range(100):
        aug, lab = policy.augment(img, labels)
        vis = lab[visible_key("target")].reshape(-1) > 0.5
        assert torch.equal(vis, ((lab[uv_key("target")] >= 0) & (lab[uv_key("target")] < 1)).all(1))
        on_mask = _at(aug, lab[uv_key("target")])[:, 3] > 0.5
        assert on_mask[vis].all(), [OBJECT_NAMES[i] for i in torch.nonzero(vis & ~on_mask).flatten()]
        kept += int(vis.sum())
        left += int((~vis).sum())
    assert kept > 300 and left > 10


def test_pure_shifts_copy_pixels_exactly():
    img = torch.rand(5, 3, 16, 16)
    scale = torch.ones(5)
    x0 = torch.tensor([0, 1, -2, 3, 0]) / 16
    y0 = torch.tensor([0, -1, 2, 0, 4]) / 16
    out = crop_images(img, scale, x0, y0)
    for i in range(5):
        dx, dy = int(x0[i] * 16), int(y0[i] * 16)
        # output (r, c) shows input (r + dy, c + dx) where that is inside; the border repeats elsewhere
        r, c = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
        src = img[i][:, (r + dy).clamp(0, 15), (c + dx).clamp(0, 15)]
        assert torch.allclose(out[i], src, atol=1e-5)
    uv = torch.tensor([[0.5, 0.5]] * 5)
    new, vis = crop_uv(uv, torch.ones(5, 1), scale, x0, y0)
    assert torch.allclose(new, uv - torch.stack([x0, y0], 1)) and vis.all()
    # a point that was not visible stays invisible
    _, vis = crop_uv(uv, torch.zeros(5, 1), scale, x0, y0)
    assert not vis.any()


def test_colour_jitter_is_torchvisions_brightness_contrast_saturation():
    from torchvision.transforms.v2 import functional as TF  # noqa: N812

    x = 0.3 + 0.4 * torch.rand(4, 3, 8, 8)  # no clamping at strength 0.2
    torch.manual_seed(5)
    got = colour_jitter(x, 0.2)
    torch.manual_seed(5)
    b, c, s = (1 + 0.2 * (2 * torch.rand(4) - 1) for _ in range(3))
    for i in range(4):
        ref = TF.adjust_saturation(TF.adjust_contrast(TF.adjust_brightness(x[i], b[i].item()), c[i].item()), s[i].item())
        assert torch.allclose(got[i], ref, atol=1e-5)
    # the same jitter on normalised images (pixels = z * scale + offset) gives the same pixels
    scale, offset = torch.tensor([0.2, 0.25, 0.3]), torch.tensor([0.4, 0.5, 0.45])
    z = (x - offset.view(1, 3, 1, 1)) / scale.view(1, 3, 1, 1)
    torch.manual_seed(5)
    got_z = colour_jitter(z, 0.2, scale, offset)
    assert torch.allclose(got_z * scale.view(1, 3, 1, 1) + offset.view(1, 3, 1, 1), got, atol=1e-5)


def test_colour_jitter_moves_nothing_and_keeps_object_colours(ds):
    policy, batch = _setup(ds, augment_colour=0.4)
    img = policy._image(batch)
    labels = policy._labels(batch, img.device)
    target = _target_rgb(labels)
    torch.manual_seed(1)
    for _ in range(10):
        aug, lab = policy.augment(img, labels)
        assert all(torch.equal(lab[k], labels[k]) for k in labels)
        x = _pixels(ds, aug)
        assert x.min() > -1e-4 and x.max() < 1 + 1e-4
        assert not torch.allclose(aug, img)
        # brightness, contrast and saturation keep the order of a pixel's channels: red stays red
        assert torch.equal(_at(x, lab[uv_key("target")]).argmax(1), target.argmax(1))


def test_training_uses_the_augmented_labels_and_inference_never_augments(ds, monkeypatch):
    policy, batch = _setup(ds, augment_shift=0.2, augment_crop_scale=0.7, augment_colour=0.2)
    seen = {}
    real = policy.compute_losses

    def spy(b, out, labels=None):
        seen["labels"] = labels
        return real(b, out, labels)

    monkeypatch.setattr(policy, "compute_losses", spy)
    policy.train()
    torch.manual_seed(3)
    loss, _ = policy.forward(batch)
    loss.backward()
    torch.manual_seed(3)
    img = policy._image(batch)
    _, expected = policy.augment(img, policy._labels(batch, img.device))
    for k in expected:
        assert torch.equal(seen["labels"][k], expected[k])
    assert not torch.equal(expected[uv_key("target")], policy._labels(batch, img.device)[uv_key("target")])

    def refuse(*a, **k):
        raise AssertionError("augmented outside training")

    monkeypatch.setattr(policy, "augment", refuse)
    policy.eval()
    with torch.no_grad():
        policy.forward(batch)
    policy.predict_action_chunk(batch)
    policy.reset()
    policy.select_action(batch)


def test_transform_classification():
    assert geometric_transforms_of(None) == []
    moving = geometric_transforms_of(ImageTransforms(ImageTransformsConfig(enable=True)))
    assert moving in (["RandomAffine"], ["BatchedRandomAffine"])  # LeRobot 0.6 / 0.7
    assert geometric_transforms_of(ImageTransforms(ImageTransformsConfig(enable=False))) == []
    assert geometric_transforms_of(ImageTransforms(ImageTransformsConfig(enable=True, tfs=dict(COLOUR_ONLY)))) == []
    from torchvision.transforms import v2

    assert geometric_transforms_of(v2.Compose([v2.ColorJitter(0.2), v2.RandomResizedCrop(64)])) == ["RandomResizedCrop"]
    assert geometric_transforms_of(lambda x: x) == ["function"]  # unknown: counted as moving pixels
    assert geometric_transforms_of_config(ImageTransformsConfig(enable=True)) == ["affine (RandomAffine)"]
    off = ImageTransformsConfig(enable=True, tfs={**COLOUR_ONLY, "affine": ImageTransformConfig(weight=0.0, type="RandomAffine")})
    assert geometric_transforms_of_config(off) == []


def test_refuses_a_dataset_whose_transforms_move_the_image(root):
    moving = _load(root, ImageTransforms(ImageTransformsConfig(enable=True)))
    with pytest.raises(ConfigError, match=r"RandomAffine.*label\.target_uv.*--policy\.augment_shift"):
        make_policy(ModAttnConfig(device="cpu"), ds_meta=moving.meta)
    del moving
    colour = _load(root, ImageTransforms(ImageTransformsConfig(enable=True, tfs=dict(COLOUR_ONLY))))
    make_policy(ModAttnConfig(device="cpu", augment_shift=0.05), ds_meta=colour.meta)


def test_refuses_the_training_configs_transforms(ds):
    cfg = ModAttnConfig(device="cpu")
    train_cfg = TrainPipelineConfig(  # noqa: F841  (found by the policy among its callers' variables)
        dataset=DatasetConfig(repo_id=REPO, image_transforms=ImageTransformsConfig(enable=True)), policy=cfg)
    with pytest.raises(ConfigError, match=r"--dataset\.image_transforms: affine \(RandomAffine\)"):
        make_policy(cfg, ds_meta=ds.meta)


def test_refuses_transforms_set_after_the_policy_was_built(root):
    late = _load(root)
    policy, batch = _setup(late)
    late.set_image_transforms(ImageTransforms(ImageTransformsConfig(enable=True)))
    policy.train()
    with pytest.raises(ConfigError, match="augment_shift"):
        policy.forward(batch)


# -- through lerobot-train -----------------------------------------------------------------------
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}


def _lerobot_train(root, out, *args):
    cmd = [str(BIN / "lerobot-train"), "--policy.type=modattn", f"--dataset.repo_id={REPO}",
           f"--dataset.root={root}", "--dataset.video_backend=pyav", "--policy.device=cpu", tracking_off(),
           "--policy.push_to_hub=false", "--num_workers=0", "--batch_size=4", "--log_freq=1",
           f"--output_dir={out}", *args]
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_lerobot_train_refuses_affine_and_trains_with_the_policys_augmentation(root, tmp_path):
    proc = _lerobot_train(root, tmp_path / "refused", "--steps=2", "--dataset.image_transforms.enable=true")
    log = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "--policy.augment_shift" in log and "affine (RandomAffine)" in log, log[-3000:]

    colour_only = json.dumps({
        "brightness": {"type": "ColorJitter", "kwargs": {"brightness": [0.8, 1.2]}},
        "hue": {"type": "ColorJitter", "kwargs": {"hue": [-0.05, 0.05]}},
    })
    out = tmp_path / "ok"
    proc = _lerobot_train(
        root, out, "--steps=3", "--save_freq=3", "--dataset.image_transforms.enable=true",
        f"--dataset.image_transforms.tfs={colour_only}", "--policy.augment_shift=0.06",
        "--policy.augment_crop_scale=0.9", "--policy.augment_colour=0.2",
        "--policy.temporal_ensemble_coeff=0.01", "--policy.n_action_steps=1",
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    saved = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["augment_shift"] == 0.06 and saved["augment_crop_scale"] == 0.9 and saved["augment_colour"] == 0.2
    assert saved["temporal_ensemble_coeff"] == 0.01 and saved["n_action_steps"] == 1
