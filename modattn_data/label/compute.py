"""Attention-supervision labels from joint values and a camera calibration (batched numpy).

Input: per-frame arrays read from a LeRobot dataset (``observation.state``, ``action``, optional
``sim.target_pos``/``sim.object_pos``/``sim.target_index``), an :class:`ArmKinematics` and a camera
calibration (``CameraCalibration``: ``width``, ``height``, ``project(points) -> (uv_px, in_front)``).
Output: the ``label.*`` columns of ``docs/data_contract.md``.

Target position rule (``docs/labeling.md``):

1. ``sim.target_pos`` when the dataset has it (simulated data), else ``sim.object_pos`` sliced at
   the episode's target index;
2. otherwise (real data, the paper's rule) the tool-centre-point position (``label.ee_pos``) at the
   first frame of the episode where the gripper closes (:func:`first_close_hysteresis` on the
   robot description's gripper value, the action's entry first, else the state's; the recorder's
   gripper without a description: action −1 open … +1 closed, state opening 1 … 0), constant over
   the episode; a per-episode target file (:func:`read_target_file`) gives the targets of the
   episodes it lists. Frames without a target keep their EE labels and get NaN targets and
   ``label.valid = 0``.

Checks against silently wrong labels (``compute_labels(check=True)``): joint values outside the
model's limits in most frames (:func:`check_joint_units`) and an EE that projects outside the
image in most frames (:func:`check_projection`) raise ``DatasetError`` with the likely cause.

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
from modattn_data.errors import DatasetError
from modattn_data.label.kinematics import ArmKinematics
from modattn_data.label.robot_description import (
    GripperMap,
    RobotDescription,
    TargetRule,
)

logger = logging.getLogger(__name__)

STATE_CLOSE_DROP = 0.1  # normalised gripper opening: a drop this large below the running max = closing
LIMIT_MARGIN_RAD = np.deg2rad(5.0)  # joint values this far outside the model's limits count as outside
MOST = 0.5  # "most frames": more than this fraction
# What a dataset without a description is read as: model joint names in observation.state, radians,
# the recorder's gripper (state: opening 1 open .. 0 closed; action: -1 open .. +1 closed).
DEFAULT_GRIPPER = GripperMap(state="gripper", open=1.0, closed=0.0, action="gripper", action_open=-1.0, action_closed=1.0)
DEFAULT_TARGET_RULE = TargetRule(close_at=0.5, open_at=0.5)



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
    frame_index: np.ndarray | None = None  # (N,) frame index within the episode (target file: tcp_at_frame)


@dataclass
class LabelReport:
    n_frames: int
    n_invalid_joints: int = 0
    n_no_target: int = 0
    target_rule: str = ""
    episodes_without_grasp: list[int] = field(default_factory=list)
    ee_visible_fraction: float = 0.0
    target_visible_fraction: float = 0.0
    no_target_reason: str = ""  # why frames have no target (empty: every episode has one)
    episodes_from_file: list[int] = field(default_factory=list)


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


def first_close_hysteresis(closedness: np.ndarray, close_at: float, open_at: float) -> int:
    """First open -> closed transition of a gripper, with hysteresis; -1 if none.

    ``closedness``: 0 open .. 1 closed. The gripper is closed once the value rises above ``close_at``
    and open again once it falls to ``open_at`` or below (``open_at <= close_at``); it starts open
    unless its first value is above ``close_at`` (then it must open first). NaN frames keep the state.
    """
    c = np.asarray(closedness, dtype=np.float64)
    closed = bool(np.isfinite(c[0]) and c[0] > close_at) if c.size else False
    for t in range(c.size):
        v = c[t]
        if not np.isfinite(v):
            continue
        if v > close_at:
            if not closed:
                return t
            closed = True
        elif v <= open_at:
            closed = False
    return -1


def _closedness(values: np.ndarray, open_v: float, closed_v: float) -> np.ndarray:
    return (np.asarray(values, dtype=np.float64) - open_v) / (closed_v - open_v)


def gripper_signal(inputs: LabelInputs, gripper: GripperMap | None) -> tuple[np.ndarray | None, str, str]:
    """(closedness per frame or None, source name, reason when None).

    The gripper command (``action``) first, as it closes fully even when an object stops the fingers;
    else the gripper's ``observation.state`` entry."""
    if gripper is None:
        return None, "", "the robot description has no gripper (gripper: null)"
    names = inputs.action_names or []
    if inputs.action is not None and gripper.action is not None:
        col = names.index(gripper.action) if gripper.action in names else None
        if col is None and not names and inputs.action.shape[1] == 7 and gripper.action == "gripper":
            col = 6  # the recorder's 7-d action without names
        if col is not None:
            a_open = gripper.open if gripper.action_open is None else gripper.action_open
            a_closed = gripper.closed if gripper.action_closed is None else gripper.action_closed
            return _closedness(inputs.action[:, col], a_open, a_closed), "action", ""
    if gripper.state is not None and gripper.state in inputs.state_names:
        col = inputs.state_names.index(gripper.state)
        return _closedness(inputs.state[:, col], gripper.open, gripper.closed), "observation.state", ""
    wanted = [n for n in (gripper.action, gripper.state) if n]
    return None, "", (f"no gripper entry {' / '.join(repr(n) for n in wanted)} in action ({names}) or "
                      f"observation.state ({list(inputs.state_names)}); set gripper.state / gripper.action "
                      "in the robot description")


def grasp_targets(
    ee_pos: np.ndarray, inputs: LabelInputs, gripper: GripperMap | None = DEFAULT_GRIPPER,
    rule: TargetRule | None = DEFAULT_TARGET_RULE,
) -> tuple[np.ndarray, str, list[int], str]:
    """The real-data target rule: TCP at the first gripper close, per episode (see module doc).

    Returns (targets (N, 3), rule name, episodes without a close, reason when there is no rule)."""
    target = np.full_like(ee_pos, np.nan)
    if rule is None:
        return target, "none", [], "the robot description has no target rule (target: null)"
    signal, source, reason = gripper_signal(inputs, gripper)
    if signal is None:
        return target, "none", [], reason
    missing = []
    for ep, s, e in _episode_slices(inputs.episode_index):
        t = first_close_hysteresis(signal[s:e], rule.close_at, rule.open_at)
        if t < 0 or not np.isfinite(ee_pos[s + t]).all():
            missing.append(ep)
            continue
        target[s:e] = ee_pos[s + t]
    return target, f"first-grasp:{source}", missing, ""


# -- per-episode target file -----------------------------------------------------------------------
def read_target_file(path) -> dict[int, dict]:
    """``{"episodes": {"<episode>": {"point": [x, y, z]} | {"pixel": [u, v], "depth": d} |
    {"tcp_at_frame": f}}}``: per-episode targets (base frame, metres; pixels in the calibration's
    image, OpenCV convention; depth along the camera's optical axis, metres; a frame index within the
    episode whose TCP is the target)."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot read the target file {path}: {e}") from None
    eps = data.get("episodes") if isinstance(data, dict) else None
    if not isinstance(eps, dict):
        raise DatasetError(f"{path}: expected {{\"episodes\": {{\"<episode index>\": {{...}}}}}}")
    out = {}
    for k, v in eps.items():
        where = f"{path}: episodes[{k!r}]"
        try:
            ep = int(k)
        except ValueError:
            raise DatasetError(f"{where}: the key must be an episode index") from None
        kinds = [n for n in ("point", "pixel", "tcp_at_frame") if isinstance(v, dict) and n in v]
        if len(kinds) != 1:
            raise DatasetError(f"{where}: give exactly one of point [x, y, z], pixel [u, v] + depth, tcp_at_frame")
        if kinds[0] == "pixel" and not isinstance(v.get("depth"), (int, float)):
            raise DatasetError(f"{where}: pixel needs depth (metres along the camera's optical axis)")
        out[ep] = dict(v)
    return out


def unproject(calib, pixel, depth: float) -> np.ndarray:
    """Base-frame point of image pixel (u, v) (OpenCV convention) at ``depth`` along the optical axis."""
    u, v = float(pixel[0]), float(pixel[1])
    dist = list(getattr(calib, "distortion", []) or [])
    if dist:
        import cv2

        K = np.array([[calib.fx, 0, calib.cx], [0, calib.fy, calib.cy], [0, 0, 1]], dtype=np.float64)
        x, y = cv2.undistortPoints(np.array([[[u, v]]], np.float64), K, np.asarray(dist, np.float64))[0, 0]
    else:
        x, y = (u - calib.cx) / calib.fx, (v - calib.cy) / calib.fy
    p_cam = np.array([x * depth, y * depth, depth, 1.0])
    return (np.asarray(calib.T_base_cam, dtype=np.float64) @ p_cam)[:3]


def file_targets(ee_pos: np.ndarray, inputs: LabelInputs, entries: dict[int, dict], calib) -> tuple[np.ndarray, list[int]]:
    """Targets (N, 3) from a target file (NaN for the episodes it does not list)."""
    target = np.full_like(ee_pos, np.nan)
    used = []
    slices = {ep: (s, e) for ep, s, e in _episode_slices(inputs.episode_index)}
    unknown = sorted(set(entries) - set(slices))
    if unknown:
        raise DatasetError(f"the target file names episode(s) {unknown} the dataset does not have")
    for ep, entry in entries.items():
        s, e = slices[ep]
        if "point" in entry:
            p = np.asarray(entry["point"], dtype=np.float64).reshape(3)
        elif "pixel" in entry:
            p = unproject(calib, entry["pixel"], float(entry["depth"]))
        else:
            f = int(entry["tcp_at_frame"])
            fi = inputs.frame_index[s:e] if inputs.frame_index is not None else np.arange(e - s)
            hit = np.flatnonzero(np.asarray(fi).reshape(-1) == f)
            if hit.size == 0 or not np.isfinite(ee_pos[s + hit[0]]).all():
                raise DatasetError(f"target file: episode {ep} has no frame {f} with valid joint values")
            p = ee_pos[s + hit[0]]
        target[s:e] = p
        used.append(ep)
    return target, sorted(used)


# -- checks against silently wrong labels --------------------------------------------------------------
def check_joint_units(raw: np.ndarray, q: np.ndarray, arm: ArmKinematics, description: RobotDescription | None) -> None:
    """Refuse joint values outside the model's limits in most frames, saying which unit they look like.

    ``raw``: the state columns (N, n) as recorded; ``q``: the same in radians as the description reads them."""
    limits = arm.joint_limits
    lo, hi = limits[:, 0] - LIMIT_MARGIN_RAD, limits[:, 1] + LIMIT_MARGIN_RAD
    finite = np.isfinite(q).all(axis=1)
    if not finite.any():
        return
    out = ((q < lo) | (q > hi))[finite]
    frac = out.any(axis=1).mean()
    if frac <= MOST:
        return
    maps = description.joint_maps(arm.joint_names) if description is not None and description.joints is not None else None
    bad = [k for k in range(q.shape[1]) if out[:, k].mean() > MOST]
    r = raw[finite]
    details = []
    as_deg_ok, as_norm_ok = True, True
    for k in bad:
        name = arm.joint_names[k]
        unit = maps[k].unit if maps else "rad"
        sign = maps[k].sign if maps else 1.0
        off = maps[k].offset if maps else 0.0
        details.append(f"{name}: {100 * out[:, k].mean():.0f}% of frames, values {np.nanmin(r[:, k]):.3g}..{np.nanmax(r[:, k]):.3g} "
                       f"read as {unit}, limits {np.rad2deg(limits[k, 0]):.0f}..{np.rad2deg(limits[k, 1]):.0f} deg")
        qd = sign * np.deg2rad(r[:, k]) + off
        as_deg_ok &= bool(((qd >= lo[k]) & (qd <= hi[k])).mean() > 1 - MOST)
        as_norm_ok &= bool(np.nanmax(np.abs(r[:, k])) <= 100.0 + 1e-6)
    where = (f"in the robot description ({description.source})" if maps
             else "in a robot description (`modattn-data describe-robot --model M --dataset D --out FILE` writes one, "
                  "then --description FILE)")
    units = {maps[k].unit for k in bad} if maps else {"rad"}
    if units == {"rad"} and as_deg_ok and as_norm_ok:
        hint = ("they look like degrees (or LeRobot's normalised -100..100 range): set joints[].unit to \"deg\" "
                "(or \"normalized\" with joints[].range) " + where)
    elif units == {"rad"} and as_deg_ok:
        hint = f"they look like degrees: set joints[].unit to \"deg\" {where}"
    elif as_norm_ok:
        hint = ("they look like LeRobot's normalised -100..100 range: set joints[].unit to \"normalized\" with "
                f"joints[].range (the joint's angles in degrees at -100 and +100) {where}")
    else:
        hint = f"check joints[].unit, joints[].sign, joints[].offset and joints[].state {where}"
    raise DatasetError(
        f"joint values are outside the robot model's limits in {100 * frac:.0f}% of frames, so the labels would be "
        f"wrong ({'; '.join(details)}): {hint}"
    )


def check_projection(ee: np.ndarray, calib: Projector) -> None:
    """Refuse when the EE projects outside the image or behind the camera in most frames."""
    finite = np.isfinite(ee).all(axis=1)
    if not finite.any():
        return
    _, vis = project_normalised(calib, ee[finite])
    if vis.mean() >= 1 - MOST:
        return
    _, in_front = calib.project(ee[finite])
    behind = 1.0 - float(np.asarray(in_front, dtype=bool).mean())
    cause = ("check the base frame (the description's base_frame must be the frame the calibration's T_base_cam is "
             "in), the calibration's T_base_cam (the camera's pose in the base frame, p_base = T_base_cam · p_cam) "
             "and the joint units")
    T = getattr(calib, "T_base_cam", None)
    if T is not None:
        import dataclasses

        try:
            inv = dataclasses.replace(calib, T_base_cam=np.linalg.inv(np.asarray(T, dtype=np.float64)))
            if project_normalised(inv, ee[finite])[1].mean() >= 1 - MOST:
                cause = ("with the inverse of the calibration's T_base_cam they would be: it looks inverted (it must be "
                         "the camera's pose in the robot base frame, p_base = T_base_cam · p_cam)")
        except (TypeError, ValueError, np.linalg.LinAlgError):
            pass
    raise DatasetError(
        f"the end effector projects outside the image or behind the camera in {100 * (1 - vis.mean()):.0f}% of frames "
        f"({100 * behind:.0f}% behind the camera): {cause}; if this camera really does not see the end effector, "
        "pass --allow-offscreen"
    )


def target_indices(inputs: LabelInputs) -> np.ndarray:
    """``label.target_index``: ``sim.target_index`` (the object's index in ``contract.OBJECT_NAMES``)
    where the dataset has it, else -1 (unknown: the LANG module's loss skips those frames)."""
    n = inputs.state.shape[0]
    if inputs.sim_target_index is not None:
        return np.asarray(inputs.sim_target_index, dtype=np.int64).reshape(n)
    return np.full(n, -1, dtype=np.int64)


# -- all labels ----------------------------------------------------------------------------------
def compute_labels(
    inputs: LabelInputs, arm: ArmKinematics, calib: Projector, description: RobotDescription | None = None,
    target_entries: dict[int, dict] | None = None, check: bool = False, allow_offscreen: bool = False,
) -> tuple[dict[str, np.ndarray], LabelReport]:
    """All ``label.*`` columns as arrays (N, dim) in the dtypes of :data:`LABEL_FEATURES`.

    ``description`` says how ``observation.state`` drives the model and where the gripper is (None:
    the state names are the model's joint names in radians, the recorder's gripper). ``target_entries``
    (:func:`read_target_file`) give the target of the episodes they list. ``check``: refuse joint
    values outside the model's limits in most frames (:func:`check_joint_units`) and, unless
    ``allow_offscreen``, an EE that projects outside the image in most frames (:func:`check_projection`).

    Frames without a target keep their EE labels (``label.ee_*``); their target labels are NaN and
    ``label.valid`` is 0 (the reason is ``report.no_target_reason``)."""
    n = inputs.state.shape[0]
    report = LabelReport(n_frames=n)
    if description is not None:
        cols = description.state_columns(arm.joint_names, list(inputs.state_names))
        raw = np.asarray(inputs.state, dtype=np.float64)[:, cols]
        q = description.to_radians(raw, arm.joint_names)
    else:
        cols = arm.state_columns(list(inputs.state_names))
        raw = q = np.asarray(inputs.state, dtype=np.float64)[:, cols]
    raw = np.asarray(raw, dtype=np.float64)
    joints_ok = np.isfinite(q).all(axis=1)
    report.n_invalid_joints = int((~joints_ok).sum())
    if check:
        check_joint_units(raw, q, arm, description)
    ee = arm.fk(q)
    if check and not allow_offscreen:
        check_projection(ee, calib)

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
        gripper = description.gripper if description is not None else DEFAULT_GRIPPER
        rule = description.target if description is not None else DEFAULT_TARGET_RULE
        target, report.target_rule, report.episodes_without_grasp, report.no_target_reason = grasp_targets(
            ee, inputs, gripper, rule)
        if target_entries:
            from_file, report.episodes_from_file = file_targets(ee, inputs, target_entries, calib)
            listed = np.isin(np.asarray(inputs.episode_index).reshape(-1), report.episodes_from_file)
            target[listed] = from_file[listed]
            report.episodes_without_grasp = [e for e in report.episodes_without_grasp if e not in report.episodes_from_file]
            report.target_rule = ("targets-file" if report.target_rule == "none"
                                  else f"{report.target_rule}+targets-file")
        if report.episodes_without_grasp and not report.no_target_reason:
            report.no_target_reason = (f"the gripper never closes in episode(s) {report.episodes_without_grasp} "
                                       "(give their targets in a target file, --targets FILE)")
        elif report.no_target_reason and target_entries:
            report.no_target_reason += "; episodes the target file does not list have no target"
    target_ok = np.isfinite(target).all(axis=1)
    report.n_no_target = int((~target_ok).sum())

    valid = joints_ok & target_ok
    ee[~joints_ok] = np.nan
    target[~valid] = np.nan
    ee_uv, ee_vis = project_normalised(calib, ee)
    tg_uv, tg_vis = project_normalised(calib, target)
    report.ee_visible_fraction = float(ee_vis[joints_ok].mean()) if joints_ok.any() else 0.0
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
