"""Supervised attention (paper Eq. 2) and the masked task losses."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def uv_to_patch(uv: Tensor, grid_h: int, grid_w: int) -> tuple[Tensor, Tensor]:
    """Normalised image coordinates (u = x/W, v = y/H) -> (row, col) of a Gh x Gw grid (data contract).

    Returns the flat patch index ``row * Gw + col`` (clamped into the grid) and a mask that is False for
    points outside the image or NaN.
    """
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1) & torch.isfinite(u) & torch.isfinite(v)
    row = torch.floor(torch.nan_to_num(v, nan=0.0) * grid_h).long().clamp(0, grid_h - 1)
    col = torch.floor(torch.nan_to_num(u, nan=0.0) * grid_w).long().clamp(0, grid_w - 1)
    return row * grid_w + col, inside


def pair_heads(n_pairs: int, n_heads: int, mode: str = "split") -> list[list[int]]:
    """Heads whose (averaged) map supervises each of a module's supervision pairs.

    "split": the heads are dealt out round-robin, so every pair owns its own heads and each can reach
    M_ij = 1 (with one shared map, n pairs compete: at best M = 1/n each, and the easiest key — a fixed
    token — wins while an image patch starves). "mean": every pair uses the mean of all heads.
    """
    if mode == "mean" or n_pairs <= 1:
        return [list(range(n_heads)) for _ in range(n_pairs)]
    if n_pairs >= n_heads:
        return [[p % n_heads] for p in range(n_pairs)]
    return [[h for h in range(n_heads) if h % n_pairs == p] for p in range(n_pairs)]


def attention_on(
    attn: Tensor, key: Tensor, *, image_grid: tuple[int, int] | None = None, neighbors: int = 0
) -> Tensor:
    """Attention mass M_ij of each row's query on its supervised key.

    attn: (B, H, N) per-head softmax maps or (B, N); averaged over heads. key: (B,) key indices.
    For an image key with ``neighbors = r > 0`` the mass of the (2r+1)^2 patch block around the key
    (clipped to the grid) is returned; image tokens must be the first Gh*Gw keys.
    """
    m = attn.mean(1) if attn.dim() == 3 else attn
    if image_grid is None or neighbors == 0:
        return m.gather(1, key.view(-1, 1)).squeeze(1)
    gh, gw = image_grid
    img = m[:, : gh * gw].reshape(-1, gh, gw)
    row, col = key // gw, key % gw
    rows = torch.arange(gh, device=m.device).view(1, gh, 1)
    cols = torch.arange(gw, device=m.device).view(1, 1, gw)
    block = ((rows - row.view(-1, 1, 1)).abs() <= neighbors) & ((cols - col.view(-1, 1, 1)).abs() <= neighbors)
    return (img * block).flatten(1).sum(1)


def supervised_attention_loss(mass: Tensor, mask: Tensor | None = None, kind: str = "mse") -> Tensor:
    """Mean over frames of (M_ij - 1)^2 ("mse", paper Eq. 2) or -log M_ij ("ce"); masked frames are skipped."""
    per = (mass - 1.0) ** 2 if kind == "mse" else -torch.log(mass.clamp_min(1e-8))
    return masked_mean(per, mask)


def masked_mean(per: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return per.mean()
    mask = mask.to(per.dtype)
    while mask.dim() < per.dim():
        mask = mask.unsqueeze(-1)
    mask = mask.expand_as(per)
    per = torch.where(mask > 0, per, torch.zeros_like(per))  # NaN labels of masked frames do not leak
    return per.sum() / mask.sum().clamp_min(1.0)


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    return masked_mean((pred - torch.nan_to_num(target)) ** 2, mask)


def masked_cross_entropy(logits: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    per = F.cross_entropy(logits, target.long().reshape(-1).clamp_min(0), reduction="none")
    return masked_mean(per, mask)
