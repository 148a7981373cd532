"""Label-consistent image augmentation for training, and the refusal of image transforms that would
move the image but not its attention labels.

The ``label.<point>_uv`` labels are normalised image coordinates (u right, v down, the image spans
[0, 1) in both), so a shift or a crop of the image maps them by the same affine map. Here a training
sample's view is a square box of the (already resized) image, side ``scale`` (a fraction of the image
side) and top-left corner ``(x0, y0)`` (fractions, possibly outside the image, where the border pixels
are repeated, as DrQ's pad-and-crop does); the view is resampled to the full image size, and a point at
``(u, v)`` lands at ``((u - x0) / scale, (v - y0) / scale)``. Points that leave the view get visibility 0
for that sample, so their attention and 2-D terms are skipped. Offsets are whole input pixels, so a pure
shift (``scale = 1``) copies pixels exactly.

Colour jitter (brightness, contrast, saturation, each a factor in [1 - s, 1 + s] per sample) does not
move anything; it is applied to the image in pixel units, which the policy recovers from its
normalised input with LeRobot's own (un)normaliser steps and the dataset's stats.

LeRobot's ``--dataset.image_transforms`` are applied to the image alone (in the data loader, or on the
device in LeRobot 0.7's ``gpu`` backend), never to ``label.*`` (which the policy looks up by frame
index): a geometric transform there would misalign every attention label. `geometric_transforms` lists
the transforms of a LeRobot transform config or a transform object that move pixels; everything not
known to be colour-only counts as moving.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

# Transforms that change pixel values but never where things are (torchvision.transforms.v2 and
# lerobot.transforms class names). Anything else found in an image transform counts as geometric.
COLOUR_ONLY_TRANSFORMS = frozenset({
    "Identity", "ColorJitter", "Grayscale", "RandomGrayscale", "RandomAdjustSharpness",
    "RandomAutocontrast", "RandomEqualize", "RandomInvert", "RandomPosterize", "RandomSolarize",
    "RandomPhotometricDistort", "RandomChannelPermutation", "GaussianBlur", "GaussianNoise",
    "RandomErasing", "Normalize", "ToDtype", "ConvertImageDtype",
    # lerobot.transforms' own
    "SharpnessJitter", "MotionBlur", "JPEGCompression", "GaussianPatchBrightness", "RandomShadow",
    "CoarseDropout", "GammaCorrection", "PlanckianJitter",
})

# Containers whose members are the transforms that run.
_CONTAINERS = frozenset({
    "Compose", "RandomApply", "RandomChoice", "RandomOrder", "RandomSubsetApply", "ImageTransforms",
    "BatchedRandomSubsetApply", "BatchedImageTransforms",
})


def sample_views(b: int, size: int, shift: float, min_scale: float, device=None) -> tuple[Tensor, Tensor, Tensor]:
    """Random square views for `b` samples of a `size` px image: ``scale`` (B,) uniform in
    [min_scale, 1], and the top-left corner ``x0``, ``y0`` (B,) in whole pixels (as fractions of the
    image side), uniform over the positions that keep the view within `shift` of the image."""
    scale = min_scale + (1.0 - min_scale) * torch.rand(b, device=device)
    pad = round(shift * size)
    hi = torch.floor((1.0 - scale) * size).long() + pad  # (B,) largest corner offset, pixels
    x0 = (torch.rand(b, device=device) * (hi + pad + 1)).floor().long() - pad
    y0 = (torch.rand(b, device=device) * (hi + pad + 1)).floor().long() - pad
    return scale, x0.float() / size, y0.float() / size


def crop_images(img: Tensor, scale: Tensor, x0: Tensor, y0: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, C, H, W): each sample's view box (`scale`, `x0`, `y0` (B,), fractions of
    the image side) resampled to the full image; outside the image the border pixels repeat."""
    b, _, h, w = img.shape
    if bool((scale == 1).all()) and h == w:  # whole-pixel shifts: copy from the border-padded image
        dx, dy = (x0 * w).round().long(), (y0 * h).round().long()
        pad = int(max(dx.abs().max(), dy.abs().max()))
        padded = F.pad(img, (pad, pad, pad, pad), mode="replicate") if pad else img
        return torch.stack([padded[i, :, pad + dy[i]:pad + dy[i] + h, pad + dx[i]:pad + dx[i] + w] for i in range(b)])
    theta = torch.zeros(b, 2, 3, dtype=img.dtype, device=img.device)
    # grid coordinates (align_corners=False): output x_b in [-1, 1] samples the input at
    # 2 * (x0 + scale * (x_b + 1) / 2) - 1 = scale * x_b + (2 * x0 + scale - 1)
    theta[:, 0, 0] = scale
    theta[:, 1, 1] = scale
    theta[:, 0, 2] = 2 * x0 + scale - 1
    theta[:, 1, 2] = 2 * y0 + scale - 1
    grid = F.affine_grid(theta, list(img.shape), align_corners=False)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)


def crop_uv(uv: Tensor, visible: Tensor, scale: Tensor, x0: Tensor, y0: Tensor) -> tuple[Tensor, Tensor]:
    """Move uv labels (B, 2) with the views of `crop_images`; visibility (B, 1) drops to 0 where the
    point leaves the view (or was not visible). uv values are never clipped."""
    u = (uv[:, 0] - x0) / scale
    v = (uv[:, 1] - y0) / scale
    inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    vis = visible.reshape(-1) > 0.5
    new_vis = (vis & inside).to(visible.dtype).reshape(visible.shape)
    return torch.stack([u, v], dim=1).to(uv.dtype), new_vis


# ITU-R 601 luma, as torchvision's rgb_to_grayscale.
_LUMA = (0.299, 0.587, 0.114)


def colour_jitter(img: Tensor, strength: float, scale: Tensor | None = None, offset: Tensor | None = None) -> Tensor:
    """Colour jitter of (B, 3, H, W) images whose pixel values (in [0, 1]) are ``img * scale + offset``
    (per channel, (3,) each; default: `img` is in pixel units); returns the jittered images in the
    units of `img`, their pixel values clamped to [0, 1].

    Per sample a brightness factor b, a contrast factor c and a saturation factor s, each uniform in
    [1 - strength, 1 + strength], with torchvision's definitions (brightness scales; contrast blends
    with the mean grey level m; saturation blends with the grey image), applied as the one affine map
    they compose to, ``x' = c b (s I + (1 - s) 1 w^T) x + (1 - c) m`` (w: the luma weights), clamped
    once at the end."""
    n = img.shape[0]
    kw = {"dtype": img.dtype, "device": img.device}
    scale = torch.ones(3, **kw) if scale is None else scale.to(**kw).reshape(3)
    offset = torch.zeros(3, **kw) if offset is None else offset.to(**kw).reshape(3)

    def factor() -> Tensor:
        return 1.0 + strength * (2 * torch.rand(n, **kw) - 1)

    bright, contrast, sat = factor(), factor(), factor()
    w = torch.tensor(_LUMA, **kw)
    mean_px = img.mean(dim=(2, 3)) * scale + offset  # (B, 3)
    grey_mean = bright * (mean_px @ w)  # (B,): m after brightness
    eye = torch.eye(3, **kw)
    mix = sat.view(-1, 1, 1) * eye + (1 - sat).view(-1, 1, 1) * w.view(1, 1, 3)  # (B, 3, 3)
    a = (contrast * bright).view(-1, 1, 1) * mix  # pixels -> jittered pixels
    t = (1 - contrast) * grey_mean  # (B,), the same for every channel (the rows of `mix` sum to 1)
    a_in = a * scale.view(1, 1, 3)  # input units -> jittered pixels
    t_in = a @ offset + t.view(-1, 1)  # (B, 3)
    px = torch.baddbmm(t_in.unsqueeze(-1), a_in, img.reshape(n, 3, -1)).clamp_(0, 1)  # (B, 3, H*W)
    return px.sub_(offset.view(1, 3, 1)).div_(scale.view(1, 3, 1)).view(img.shape)


def normaliser_affine(key: str, feature: Any, norm_map: dict, stats: dict, device,
                      shape: tuple[int, ...]) -> tuple[Tensor, Tensor] | None:
    """``scale`` and ``offset`` with raw = normalised * scale + offset for feature `key`, read off
    LeRobot's own unnormaliser step built with the dataset's `stats` ({key: {...}}) and the policy's
    `norm_map` by probing it with constant tensors of `shape` (the feature's with a batch of one,
    flattened to the per-channel entries that vary); None when the map is not affine (every LeRobot
    normalisation mode is)."""
    from lerobot.processor import TransitionKey, UnnormalizerProcessorStep, create_transition

    step = UnnormalizerProcessorStep(features={key: feature}, norm_map=norm_map, stats=stats, device=device)

    def unnorm(v: float) -> Tensor:
        z = torch.full(shape, v, dtype=torch.float32, device=device)
        return step(create_transition(observation={key: z}))[TransitionKey.OBSERVATION][key].reshape(-1)

    p0, p1, p2 = unnorm(0.0), unnorm(1.0), unnorm(2.0)
    if not torch.allclose(p2 - p1, p1 - p0, rtol=1e-4, atol=1e-6):
        return None
    return p1 - p0, p0


def pixel_units(camera_key: str, feature: Any, norm_map: dict, stats: dict, device) -> tuple[Tensor, Tensor]:
    """Per-channel (3,) ``scale`` and ``offset`` with pixels = input * scale + offset for the
    normalised camera image `camera_key` (`normaliser_affine`). Raises ValueError when it is not affine."""
    affine = normaliser_affine(camera_key, feature, norm_map, stats, device, (1, 3, 1, 1))
    if affine is None:
        raise ValueError(f"the normalisation of {camera_key} is not affine per channel: colour jitter cannot work "
                         "in pixel units; set --policy.augment_colour=0")
    return affine


# -- LeRobot's image transforms ---------------------------------------------------------------------
def geometric_transforms_of_config(tcfg: Any) -> list[str]:
    """``name (Type)`` of each enabled transform of a LeRobot ``ImageTransformsConfig`` that is not
    colour-only (none when ``enable`` is false)."""
    if tcfg is None or not getattr(tcfg, "enable", False):
        return []
    out = []
    for name, tf in (getattr(tcfg, "tfs", None) or {}).items():
        if getattr(tf, "weight", 1.0) > 0 and getattr(tf, "type", None) not in COLOUR_ONLY_TRANSFORMS:
            out.append(f"{name} ({getattr(tf, 'type', '?')})")
    return out


def geometric_transforms_of(obj: Any) -> list[str]:
    """Class names of the transforms inside a transform object (torchvision v2 containers, LeRobot's
    ``ImageTransforms`` of 0.6 and 0.7) that are not colour-only. None / identity: []."""
    if obj is None:
        return []
    name = type(obj).__name__
    # LeRobot 0.7's batched equivalents (BatchedColorJitter, ...) behave as their torchvision namesakes
    base = name[len("Batched"):] if name.startswith("Batched") and len(name) > len("Batched") else name
    if base in COLOUR_ONLY_TRANSFORMS:
        return []
    if base in ("ImageTransforms", "BatchedImageTransforms") and hasattr(obj, "tf"):
        return geometric_transforms_of(obj.tf)
    if name == "PerSampleTransform" and hasattr(obj, "per_sample"):  # LeRobot 0.7: a torchvision transform
        return geometric_transforms_of(obj.per_sample)
    if name in _CONTAINERS or hasattr(obj, "transforms"):
        members = getattr(obj, "transforms", None)
        if isinstance(members, dict):
            members = list(members.values())
        if members is not None:
            return [n for m in members for n in geometric_transforms_of(m)]
    return [name]


def calling_objects() -> Iterator[Any]:
    """The local variables of the caller and of every frame that called it (innermost first): where
    lerobot-train's training config and dataset are while it builds and trains the policy."""
    frame = inspect.currentframe()
    f = frame.f_back if frame is not None else None
    del frame
    while f is not None:
        yield from list(f.f_locals.values())
        f = f.f_back
