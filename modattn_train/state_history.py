"""Proprioceptive history: what a policy needs to remember and the current frame does not show.

A memoryless policy sees one image and the current joints. Some tasks depend on where the arm was:
the put-down turns the target a quarter turn from its start yaw, and once the target is in the air
neither the image nor the joints say how much of that turn is done (a cube turned 90 deg looks as
it did at the start; the grasp yaw was chosen from the start pose). The joints of a few frames
back do: with ``--policy.state_history="[5, 15, 30, 60]"`` the policy also reads the joint vector
5, 15, 30 and 60 frames (0.25-3 s at 20 Hz) before the current one, within the episode (before the
episode's first frame it reads the first frame), as differences to the current state:

    history (B, H * P) = [s_t - s_{t-k_1}, ..., s_t - s_{t-k_H}]     s: normalised observation.state

* Training: the past states are read from the dataset the policy was built with, by the batch's
  frame ``index`` (`PastStates`; the batch itself carries only the current frame), and normalised with the same affine map as ``observation.state`` (LeRobot's own
  normaliser step with the dataset's stats, `state_units`).
* Inference: the policy keeps the normalised states it was given since `reset()` (`StateBuffer`).

Only differences of states enter, so the affine map's offset cancels and a difference is a joint
displacement over the normaliser's scale, identical in both paths.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

MAX_HISTORY = 200  # frames: 10 s at 20 Hz


def validate_offsets(offsets: list[int]) -> None:
    """Offsets: strictly increasing positive frame counts, at most `MAX_HISTORY`."""
    if any(not isinstance(k, int) or isinstance(k, bool) for k in offsets):
        raise ValueError(f"state_history takes frame offsets (integers); got {offsets}")
    if offsets and (offsets[0] < 1 or offsets[-1] > MAX_HISTORY or any(b <= a for a, b in zip(offsets, offsets[1:]))):
        raise ValueError(
            f"state_history must be strictly increasing frame offsets in [1, {MAX_HISTORY}] "
            f"(e.g. [5, 15, 30, 60]); got {offsets}"
        )


def state_units(state_key: str, feature: Any, norm_map: dict, stats: dict | None, device) -> Tensor:
    """(P,) ``scale`` with normalised = (raw - offset) / scale for `state_key`
    (`augment.normaliser_affine`: LeRobot's own unnormaliser step built with the dataset's `stats`
    and the policy's `norm_map`). Raises ValueError without stats or for a normalisation that is
    not affine per dimension."""
    from .augment import normaliser_affine

    if not stats or state_key not in stats:
        raise ValueError(
            f"state_history needs the dataset's stats of {state_key} to normalise the past states; "
            "train with a LeRobot dataset (its meta/stats.json)"
        )
    affine = normaliser_affine(state_key, feature, norm_map, {state_key: stats[state_key]}, device,
                               (1, int(feature.shape[0])))
    if affine is None:
        raise ValueError(f"the normalisation of {state_key} is not affine per dimension: state_history cannot use it")
    return affine[0]


class PastStates:
    """The raw ``observation.state`` of every frame of a dataset, by global frame ``index``
    (`supervision.LabelTable`), and the past states of a batch's frames."""

    def __init__(self, root: str | Path, state_key: str, offsets: list[int]):
        from .supervision import LabelTable

        self.state_key = state_key
        self.offsets = torch.as_tensor(offsets, dtype=torch.long)
        tables = LabelTable(root, [state_key, "frame_index"]).tables
        self.table = tables[state_key]  # (N, P)
        self.frame_index = tables["frame_index"].reshape(-1).long()  # (N,) position within the episode

    def __call__(self, index: Tensor) -> Tensor:
        """(B, H, P) raw states at index - min(k, frame_index) for each offset k of the frames
        `index` (B,) (clamped to the episode's first frame, ``frame_index`` frames before)."""
        index = index.reshape(-1, 1).long().cpu()
        back = torch.minimum(self.offsets.reshape(1, -1), self.frame_index[index])
        past = self.table[index - back]  # (B, H, P)
        if torch.isnan(past).any():
            raise ValueError("a past frame of the batch is missing from the dataset's table of observation.state")
        return past


class StateBuffer:
    """The normalised states a policy was given since its last `reset`, for the past states at run
    time; before the first frame of the episode it answers the first frame."""

    def __init__(self, offsets: list[int]):
        self.offsets = list(offsets)
        self.frames: deque[Tensor] = deque(maxlen=max(self.offsets) + 1)

    def reset(self) -> None:
        self.frames.clear()

    def push(self, state: Tensor) -> None:
        """Append the current (B, P) normalised state."""
        if self.frames and self.frames[-1].shape != state.shape:
            raise ValueError(f"state shape changed within an episode: {tuple(self.frames[-1].shape)} -> "
                             f"{tuple(state.shape)}; call reset() between episodes")
        self.frames.append(state.detach().clone())

    def past(self) -> Tensor:
        """(B, H, P) normalised past states for the last pushed state."""
        if not self.frames:
            raise RuntimeError("no state pushed since reset()")
        n = len(self.frames)
        return torch.stack([self.frames[max(0, n - 1 - k)] for k in self.offsets], 1)


def history_features(state: Tensor, past: Tensor) -> Tensor:
    """(B, H * P) differences ``state - past`` of the normalised (B, P) state and (B, H, P) past states."""
    return (state[:, None, :] - past).flatten(1)
