"""Attention-supervision labels from joint values and a camera calibration (batched numpy).

Input: per-frame arrays read from a LeRobot dataset (``observation.state``, ``action``, optional
``sim.target_pos``/``sim.object_pos``/``sim.target_index``), an :class:`ArmKinematics` and a camera
calibration (``CameraCalibration``: ``width``, ``height``, ``project(points) -> (uv_px, in_front)``).
Output: the ``label.*`` columns of ``docs/data_contract.md``.

Target position rule (``docs/labeling.md``):

1. ``sim.target_pos`` when the dataset has it (simulated data), else ``sim.object_pos`` sliced at
   the episode's target index;
2. otherwise (real data, the paper's rule) the tool-centre-point position (``label.ee_pos``) at the
   first frame of the episode where the gripper closes: the gripper command ``action[..., gripper]``
   (−1 open … +1 closed) crosses 0 upwards; without a gripper action, the ``gripper`` opening in
   ``observation.state`` drops by ``STATE_CLOSE_DROP`` below its running maximum. The position is
   constant over the episode. Episodes where the gripper never closes get NaN targets and
   ``label.valid = 0``.

Patches are not stored: the trainer turns ``label.*_uv`` into patch indices for its own grid with
:func:`patch_index` / :func:`patch_mask` (optionally with the 8 neighbouring patches, the paper's
real-data labels, :func:`neighbour_patches`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from modattn_data.contract import (
    LABEL_DISPLACEMENT,
    LABEL_EE_POS,
    LABEL_TARGET_INDEX,
    LABEL_TARGET_POS,
    LABEL_VALID,
    SIM_OBJECT_POS,
    SIM_TARGET_POS,
    uv_key,
    visible_key,
)
from modattn_data.label.kinematics import ArmKinematics

logger = logging.getLogger(__name__)

STATE_CLOSE_DROP = 0.1  # normalised gripper opening: a drop this large below the running max = closing



class Projector(Protocol):
    width: int
    height: int

    def project(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class LabelInputs:
    """Per-frame arrays in dataset order (all of length N)."""

    state: np.ndarray  # (N, S) observation.state
    state_names: list[str]
    episode_index: np.ndarray  # (N,)
    action: np.ndarray | None = None  # (N, A)
    action_names: list[str] | None = None
    sim_target_pos: np.ndarray | None = None  # (N, 3)
    sim_object_pos: np.ndarray | None = None  # (N, 3 * n_objects)
    sim_target_index: np.ndarray | None = None  # (N,)


@dataclass
class LabelReport:
    n_frames: int
    n_invalid_joints: int = 0
    n_no_target: int = 0
    target_rule: str = ""
    episodes_without_grasp: list[int] = field(default_factory=list)
    ee_visible_fraction: float = 0.0
    target_visible_fraction: float = 0.0


# -- projection and patches ----------------------------------------------------------------------
def project_normalised(calib: Projector, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project base-frame points to normalised image coordinates in [0, 1) inside the image.

    With ``CameraCalibration`` (OpenCV pixel centres at integers) this is ``((u + 0.5) / W,
    (v + 0.5) / H)`` (``calib.normalize_uv``), i.e. ``x_px / W`` with ``x_px`` measured from the
    image's left edge, as in docs/data_contract.md.

    Returns ``uv`` (N, 2) float64 and ``visible`` (N,) bool: in front of the camera and inside the
    image. uv is never clipped; rows with non-finite points give NaN uv and ``visible = False``.
    """
    points = np.asarray(points, dtype=np.float64)
    finite = np.isfinite(points).all(axis=1)
    uv = np.full((len(points), 2), np.nan)
    visible = np.zeros(len(points), dtype=bool)
    if finite.any():
        uv_px, in_front = calib.project(points[finite])
        uv_px = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        in_front = np.asarray(in_front, dtype=bool).reshape(-1)
        if hasattr(calib, "normalize_uv"):  # the calibration owns its pixel-centre convention
            uv_f = np.asarray(calib.normalize_uv(uv_px), dtype=np.float64)
        else:
            uv_f = uv_px / np.array([calib.width, calib.height], dtype=np.float64)
        uv[finite] = uv_f
        inside = (uv_f[:, 0] >= 0) & (uv_f[:, 0] < 1) & (uv_f[:, 1] >= 0) & (uv_f[:, 1] < 1)
        visible[finite] = in_front & inside & np.isfinite(uv_f).all(axis=1)
    return uv, visible


def patch_index(uv: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """Patch (row, col) of a G_h x G_w grid for normalised uv (..., 2): ``(floor(v·G_h), floor(u·G_w))``.

    Points outside the image (or NaN) give (-1, -1).
    """
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    if gh <= 0 or gw <= 0:
        raise ValueError(f"grid must be positive, got {grid_hw}")
    uv = np.asarray(uv, dtype=np.float64)
    u, v = uv[..., 0], uv[..., 1]
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    with np.errstate(invalid="ignore"):
        row = np.where(inside, np.floor(np.nan_to_num(v) * gh), -1).astype(np.int64)
        col = np.where(inside, np.floor(np.nan_to_num(u) * gw), -1).astype(np.int64)
    row = np.where(inside, np.minimum(row, gh - 1), -1)
    col = np.where(inside, np.minimum(col, gw - 1), -1)
    return np.stack([row, col], axis=-1)


def neighbour_patches(rc: np.ndarray, grid_hw: tuple[int, int], radius: int = 1) -> np.ndarray:
    """The patch and its neighbours within ``radius`` (Chebyshev) for patch indices rc (..., 2).

    Returns (..., (2r+1)², 2); entries outside the grid, or for rc = (-1, -1), are (-1, -1).
    """
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    rc = np.asarray(rc, dtype=np.int64)
    d = np.arange(-radius, radius + 1)
    offs = np.stack(np.meshgrid(d, d, indexing="ij"), axis=-1).reshape(-1, 2)  # centre is included
    nb = rc[..., None, :] + offs  # (..., K, 2)
    ok = (rc[..., None, 0] >= 0) & (nb[..., 0] >= 0) & (nb[..., 0] < gh) & (nb[..., 1] >= 0) & (nb[..., 1] < gw)
    return np.where(ok[..., None], nb, -1)


def patch_mask(uv: np.ndarray, grid_hw: tuple[int, int], neighbours: int = 0) -> np.ndarray:
    """Binary attention targets (N, G_h·G_w), row-major: 1 on the point's patch (and neighbours)."""
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    rc = patch_index(np.asarray(uv).reshape(-1, 2), grid_hw)
    nb = neighbour_patches(rc, grid_hw, neighbours)  # (N, K, 2)
    mask = np.zeros((rc.shape[0], gh * gw), dtype=np.float32)
    n_idx, k_idx = np.nonzero(nb[..., 0] >= 0)
    flat = nb[n_idx, k_idx, 0] * gw + nb[n_idx, k_idx, 1]
    mask[n_idx, flat] = 1.0
    return mask


# -- target rule ---------------------------------------------------------------------------------
def _episode_slices(episode_index: np.ndarray) -> list[tuple[int, int, int]]:
    """(episode, start, stop) for contiguous runs of episode_index."""
    ep = np.asarray(episode_index).reshape(-1)
    if ep.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(ep) != 0) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [ep.size]])
    return [(int(ep[s]), int(s), int(e)) for s, e in zip(starts, stops)]


def first_close_from_action(gripper_cmd: np.ndarray) -> int:
    """First frame where the gripper command goes from open (<= 0) to closed (> 0); -1 if none."""
    g = np.asarray(gripper_cmd, dtype=np.float64)
    hits = np.flatnonzero((g[1:] > 0) & (g[:-1] <= 0))
    return int(hits[0] + 1) if hits.size else -1


def first_close_from_state(opening: np.ndarray, drop: float = STATE_CLOSE_DROP) -> int:
    """First frame where the normalised opening falls ``drop`` below its running maximum; -1 if none."""
    g = np.asarray(opening, dtype=np.float64)
    g = np.where(np.isfinite(g), g, -np.inf)
    runmax = np.maximum.accumulate(g)
    hits = np.flatnonzero(np.isfinite(g) & (g <= runmax - drop))
    return int(hits[0]) if hits.size else -1


def _gripper_action_column(action: np.ndarray | None, names: list[str] | None) -> int | None:
    if action is None:
        return None
    if names and "gripper" in names:
        return names.index("gripper")
    if action.shape[1] == 7:
        return 6
    return None


def grasp_targets(
    ee_pos: np.ndarray, inputs: LabelInputs
) -> tuple[np.ndarray, str, list[int]]:
    """The real-data target rule: TCP at the first gripper close, per episode (see module doc)."""
    col = _gripper_action_column(inputs.action, inputs.action_names)
    state_col = inputs.state_names.index("gripper") if "gripper" in inputs.state_names else None
    if col is not None:
        rule = "first-grasp:action"
    elif state_col is not None:
        rule = "first-grasp:observation.state"
    else:
        raise ValueError(
            "cannot locate the target: the dataset has no sim.target_pos, no gripper action "
            "(action[..., 'gripper']) and no 'gripper' entry in observation.state"
        )
    target = np.full_like(ee_pos, np.nan)
    missing = []
    for ep, s, e in _episode_slices(inputs.episode_index):
        if col is not None:
            t = first_close_from_action(inputs.action[s:e, col])
        else:
            t = first_close_from_state(inputs.state[s:e, state_col])
        if t < 0 or not np.isfinite(ee_pos[s + t]).all():
            missing.append(ep)
            continue
        target[s:e] = ee_pos[s + t]
    return target, rule, missing


def target_indices(inputs: LabelInputs) -> np.ndarray:
    """``label.target_index``: ``sim.target_index`` (the object's index in ``contract.OBJECT_NAMES``)
    where the dataset has it, else -1 (unknown: the LANG module's loss skips those frames)."""
    n = inputs.state.shape[0]
    if inputs.sim_target_index is not None:
        return np.asarray(inputs.sim_target_index, dtype=np.int64).reshape(n)
    return np.full(n, -1, dtype=np.int64)


# -- all labels ----------------------------------------------------------------------------------
def compute_labels(
    inputs: LabelInputs, arm: ArmKinematics, calib: Projector
) -> tuple[dict[str, np.ndarray], LabelReport]:
    """All ``label.*`` columns as arrays (N, dim) in the dtypes of :data:`LABEL_FEATURES`."""
    n = inputs.state.shape[0]
    report = LabelReport(n_frames=n)
    cols = arm.state_columns(list(inputs.state_names))
    q = np.asarray(inputs.state, dtype=np.float64)[:, cols]
    joints_ok = np.isfinite(q).all(axis=1)
    report.n_invalid_joints = int((~joints_ok).sum())
    ee = arm.fk(q)

    tidx = target_indices(inputs)
    if inputs.sim_target_pos is not None:
        target = np.asarray(inputs.sim_target_pos, dtype=np.float64).reshape(n, 3).copy()
        report.target_rule = SIM_TARGET_POS
    elif inputs.sim_object_pos is not None and (tidx >= 0).all():
        obj = np.asarray(inputs.sim_object_pos, dtype=np.float64).reshape(n, -1, 3)
        if (tidx >= obj.shape[1]).any():
            raise ValueError(f"target index {int(tidx.max())} outside sim.object_pos ({obj.shape[1]} objects)")
        target = obj[np.arange(n), tidx]
        report.target_rule = f"{SIM_OBJECT_POS}[target_index]"
    else:
        target, report.target_rule, report.episodes_without_grasp = grasp_targets(ee, inputs)
    target_ok = np.isfinite(target).all(axis=1)
    report.n_no_target = int((~target_ok).sum())

    valid = joints_ok & target_ok
    ee[~valid] = np.nan
    target[~valid] = np.nan
    ee_uv, ee_vis = project_normalised(calib, ee)
    tg_uv, tg_vis = project_normalised(calib, target)
    report.ee_visible_fraction = float(ee_vis[valid].mean()) if valid.any() else 0.0
    report.target_visible_fraction = float(tg_vis[valid].mean()) if valid.any() else 0.0

    labels = {
        LABEL_EE_POS: ee.astype(np.float32),
        LABEL_TARGET_POS: target.astype(np.float32),
        LABEL_DISPLACEMENT: (target - ee).astype(np.float32),
        uv_key("ee"): ee_uv.astype(np.float32),
        uv_key("target"): tg_uv.astype(np.float32),
        visible_key("ee"): ee_vis.astype(np.float32)[:, None],
        visible_key("target"): tg_vis.astype(np.float32)[:, None],
        LABEL_TARGET_INDEX: tidx[:, None],
        LABEL_VALID: valid.astype(np.float32)[:, None],
    }
    return labels, report
