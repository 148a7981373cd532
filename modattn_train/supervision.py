"""Per-frame attention-supervision labels: which ``label.*`` keys a hierarchy needs, their
normalisation (dataset stats, stored as buffers) and a frame-index lookup table.

Why a lookup table: LeRobot's policy preprocessor (``batch_to_transition``) keeps only
``observation.*``, ``action``, ``*_is_pad`` and a fixed set of metadata keys (``index``, ``task``, ...);
``label.*`` columns do not survive it. So when the batch that reaches the policy has no labels, the
policy reads them by the frame's global ``index`` from the labelled dataset's parquet files (loaded
once at construction). Batches that carry ``label.*`` themselves (direct use, tests) are used as is.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from modattn_data.contract import ACTION, LABEL_PREFIX, uv_key, visible_key
from modattn_data.contract import LABEL_VALID as VALID_KEY
from modattn_data.hierarchy import IMAGE_PREFIX, HierarchySpec

logger = logging.getLogger(__name__)

def point_of_uv_target(target: str) -> str | None:
    """'label.ee_uv' -> 'ee' (a 2-D target is masked by that point's visibility)."""
    if target.startswith(LABEL_PREFIX) and target.endswith("_uv"):
        return target[len(LABEL_PREFIX):-len("_uv")]
    return None


def required_label_keys(spec: HierarchySpec) -> list[str]:
    """Every dataset key the losses of `spec` read (targets, uv and visibility of image points)."""
    keys: list[str] = []
    for m in spec.modules:
        if m.target and m.target != ACTION:
            keys.append(m.target)
            pt = point_of_uv_target(m.target)
            if pt:
                keys.append(visible_key(pt))
        for inp in m.inputs:
            if inp.startswith(IMAGE_PREFIX):
                pt = inp[len(IMAGE_PREFIX):]
                keys += [uv_key(pt), visible_key(pt)]
    return list(dict.fromkeys(keys))


def _key_name(key: str) -> str:
    return key.replace(".", "__")


class LabelNormalizer(nn.Module):
    """Mean/std normalisation of regression targets with the dataset's stats (saved with the policy)."""

    def __init__(self, label_dims: dict[str, int], stats: dict | None):
        super().__init__()
        self.keys = list(label_dims)
        for key, dim in label_dims.items():
            mean, std = torch.zeros(dim), torch.ones(dim)
            st = (stats or {}).get(key)
            if st is not None and "mean" in st and "std" in st:
                mean = torch.as_tensor(st["mean"], dtype=torch.float32).reshape(dim)
                std = torch.as_tensor(st["std"], dtype=torch.float32).reshape(dim)
            elif stats is not None:
                logger.warning("no dataset stats for %s: its loss is computed unnormalised", key)
            self.register_buffer(f"mean__{_key_name(key)}", mean)
            self.register_buffer(f"std__{_key_name(key)}", std.clamp_min(1e-6))

    def _ms(self, key: str) -> tuple[Tensor, Tensor]:
        return getattr(self, f"mean__{_key_name(key)}"), getattr(self, f"std__{_key_name(key)}")

    def normalize(self, key: str, x: Tensor) -> Tensor:
        mean, std = self._ms(key)
        return (x - mean) / std

    def unnormalize(self, key: str, x: Tensor) -> Tensor:
        mean, std = self._ms(key)
        return x * std + mean


class LabelTable:
    """label.* values of every frame of a dataset, addressed by the frame's global ``index``.

    The ``index`` column is what LeRobot's items carry; LeRobot's dataset tools rewrite it (and the
    data files) together when they delete, split or merge episodes, so a table read from the same
    root always lines up with that dataset's items.
    """

    def __init__(self, root: str | Path, keys: list[str]):
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        files = sorted((Path(root) / "data").glob("**/*.parquet"))
        if not files:
            raise FileNotFoundError(f"no parquet files under {Path(root) / 'data'}")
        cols: dict[str, list] = {k: [] for k in keys}
        index_parts = []
        for f in files:
            schema = pq.read_schema(f)
            missing = [k for k in keys if k not in schema.names]
            if missing:
                raise KeyError(
                    f"{f} has no column(s) {missing}: label the dataset first with `modattn-data label`"
                )
            table = pq.read_table(f, columns=["index", *keys])
            index_parts.append(torch.as_tensor(np.array(table.column("index").to_numpy()), dtype=torch.long))
            for k in keys:
                col = table.column(k)
                if hasattr(col.type, "value_type"):  # fixed/variable size list column
                    col = pc.list_flatten(col)
                cols[k].append(torch.as_tensor(np.array(col.to_numpy(zero_copy_only=False))).reshape(table.num_rows, -1))
        index = torch.cat(index_parts)
        size = int(index.max()) + 1
        self.keys = keys
        self.tables: dict[str, Tensor] = {}
        for k in keys:
            values = torch.cat(cols[k])
            t = torch.full((size, values.shape[1]), float("nan"), dtype=torch.float32)
            if not values.is_floating_point():
                t = torch.zeros((size, values.shape[1]), dtype=values.dtype)
            t[index] = values.to(t.dtype)
            self.tables[k] = t
        self.num_frames = len(index)

    def stats(self, key: str) -> dict[str, Tensor] | None:
        """Mean / std of a float label over the frames with finite values (and ``label.valid`` when
        the table has it); None when no frame qualifies. For datasets whose stats lack the label
        (LeRobot's delete / split / merge recompute stats.json from per-episode stats, which labels added
        to an existing dataset do not have)."""
        values = self.tables[key]
        if not values.is_floating_point():
            return None
        ok = torch.isfinite(values).all(1)
        if VALID_KEY in self.tables:
            ok &= self.tables[VALID_KEY].reshape(-1) > 0.5
        if not ok.any():
            return None
        v = values[ok].double()
        return {"mean": v.mean(0).float(), "std": v.std(0, unbiased=False).float()}

    def lookup(self, index: Tensor) -> dict[str, Tensor]:
        idx = index.reshape(-1).long().cpu()
        return {k: t[idx] for k, t in self.tables.items()}
