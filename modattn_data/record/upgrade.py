"""`modattn-data upgrade`: bring a recording made by an earlier version of `record` to the current
data contract, as a new dataset (the source is never altered).

Three things changed in the contract since the first recordings:

* the per-frame features `sim.driver` (who drove each step) and `sim.episode_success` (the task was
  done) were added for policy-in-the-loop recordings (`record --policy`). A recording without them
  was made by the scripted expert alone and kept only the episodes the expert completed, so the
  upgrade writes `DRIVER_EXPERT` and 1 on every frame;
* the run parameters (seed, tasks, instruction split, noise) moved from the feature info to
  `meta/modattn_runs.json` (`contract.RUNS_FILE`), so that recordings with different seeds, noise or
  drivers have equal features and merge with `lerobot-edit-dataset --operation.type=merge`;
* the action's yaw was an Euler yaw in (-pi, pi], which jumps by 2pi where the fingers turn through
  +-pi (a put-down's quarter turn often does: `benchmarks/yaw_jumps.py`). It is now continuous: in the arm's
  `action_yaw_range` (within pi of its home yaw), stored in the recording metadata
  (`contract.ACTION_YAW_RANGE`). The upgrade re-wraps the yaw into that range — the same rotation,
  so the arm's motion is unchanged — and recomputes the action statistics (per episode and overall).

The frames are copied with LeRobot's `dataset_tools.add_features` (the videos are copied, not
re-encoded); then the run parameters move from the feature info to the runs file.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modattn_data.contract import (
    ACTION,
    ACTION_NAMES,
    ACTION_YAW_RANGE,
    DRIVER_EXPERT,
    RUNS_FILE,
    SIM_DRIVER,
    SIM_EPISODE_SUCCESS,
    feature_meta,
    with_feature_meta,
)
from modattn_data.errors import ConfigError
from modattn_data.record.recorder import ACTION_DEFINITION, LEGACY_RUN_KEYS, WRAPPED_YAW_ACTION_DEFINITION

logger = logging.getLogger(__name__)


@dataclass
class UpgradeConfig:
    """Copy a recording of an earlier `record` into the current data contract."""

    # The recording to upgrade (a LeRobot dataset folder written by `modattn-data record`).
    root: str = ""
    # Where to write the upgraded dataset (must not exist, unless --overwrite).
    out: str = ""
    # Replace --out when it exists.
    overwrite: bool = False

    def validate(self) -> None:
        if not self.root or not self.out:
            raise ConfigError("--root (the old recording) and --out (a new folder) are required")
        root, out = Path(self.root).resolve(), Path(self.out).resolve()
        if not (root / "meta" / "info.json").is_file():
            raise ConfigError(f"{root} is not a LeRobot dataset (no meta/info.json); --root names the recording folder")
        if root == out or root in out.parents:
            raise ConfigError(f"--out ({out}) must be outside --root ({root}): the source is never altered")
        if out.exists() and not self.overwrite:
            raise ConfigError(f"{out} exists; choose another --out or add --overwrite")


def needs_upgrade(features: dict) -> list[str]:
    """What a recording's features lack of the current contract (empty when it is current)."""
    recording = feature_meta(features, "recording")
    if recording is None:
        return []
    missing = [f"the per-frame feature {k!r}" for k in (SIM_DRIVER, SIM_EPISODE_SUCCESS) if k not in features]
    legacy = [k for k in LEGACY_RUN_KEYS if k in recording]
    if legacy:
        missing.append(f"run parameters ({', '.join(legacy)}) in the feature info instead of {RUNS_FILE}")
    if wrapped_yaw(recording):
        missing.append(f"a continuous action yaw (it wraps at +-pi; re-wrapped into {ACTION_YAW_RANGE})")
    return missing


def wrapped_yaw(recording: dict) -> bool:
    """Whether a recording's action yaw is the Euler yaw in (-pi, pi] of `record` before the yaw was
    made continuous."""
    return recording.get("action") == WRAPPED_YAW_ACTION_DEFINITION and ACTION_YAW_RANGE not in recording


def rewrap_action_yaw(root: Path, low: float) -> None:
    """Re-wrap the action yaw of the dataset at `root` (in place) into [low, low + 2pi), then
    recompute the action's statistics: per episode (meta/episodes) and overall (meta/stats.json)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.io_utils import load_stats, write_stats

    col = ACTION_NAMES.index("yaw")
    feature = {ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}}
    per_episode: dict[int, dict] = {}
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        i = table.schema.get_field_index(ACTION)
        actions = np.stack(table.column(ACTION).to_numpy(zero_copy_only=False)).astype(np.float32)
        actions[:, col] = np.mod(actions[:, col] - low, 2 * np.pi) + low
        column = pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), actions.shape[1])
        pq.write_table(table.set_column(i, table.schema.field(i), column.cast(table.schema.field(i).type)), path,
                       compression="snappy")
        # an episode's frames are contiguous in a data file
        episodes, starts = np.unique(table.column("episode_index").to_numpy(), return_index=True)
        order = np.argsort(starts)
        for e, chunk in zip(episodes[order], np.split(actions, starts[order][1:])):
            per_episode[int(e)] = compute_episode_stats({ACTION: chunk}, feature)[ACTION]
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        rows = table.column("episode_index").to_pylist()
        for stat in per_episode[rows[0]]:
            j = table.schema.get_field_index(f"stats/{ACTION}/{stat}")
            if j >= 0:
                values = [np.asarray(per_episode[r][stat]).reshape(-1).tolist() for r in rows]
                table = table.set_column(j, table.schema.field(j), pa.array(values, type=table.schema.field(j).type))
        pq.write_table(table, path, compression="snappy")
    stats = load_stats(root) or {}
    stats[ACTION] = aggregate_stats([{ACTION: per_episode[e]} for e in sorted(per_episode)])[ACTION]
    write_stats(stats, root)


def upgrade_recording(root: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Write the recording at `root`, upgraded to the current contract, to `out`; returns `out`.
    Raises ConfigError when `root` is not a modattn recording or is current already."""
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, out = Path(root).resolve(), Path(out).resolve()
    info = json.loads((root / "meta" / "info.json").read_text())
    features = info["features"]
    recording = feature_meta(features, "recording")
    if recording is None:
        raise ConfigError(f"{root} is not a modattn recording (no recording metadata in meta/info.json)")
    todo = needs_upgrade(features)
    if not todo:
        raise ConfigError(f"{root} follows the current data contract already; nothing to upgrade")
    logger.info("upgrading %s: adding %s", root, "; ".join(todo))
    if out.exists() and overwrite:
        shutil.rmtree(out)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)

    dataset = LeRobotDataset(info.get("repo_id") or "modattn/upgrade", root=root, video_backend="pyav")
    n = dataset.meta.total_frames
    new = {}
    if SIM_DRIVER not in features:
        new[SIM_DRIVER] = (np.full((n, 1), DRIVER_EXPERT, dtype=np.int64),
                           {"dtype": "int64", "shape": (1,), "names": ["driver"]})
    if SIM_EPISODE_SUCCESS not in features:
        new[SIM_EPISODE_SUCCESS] = (np.ones((n, 1), dtype=np.int64),
                                    {"dtype": "int64", "shape": (1,), "names": ["episode_success"]})
    if new:
        add_features(dataset, new, output_dir=tmp, repo_id=dataset.repo_id)
    else:
        shutil.copytree(root, tmp)

    info_file = tmp / "meta" / "info.json"
    new_info = json.loads(info_file.read_text())
    params = {k: recording.get(k) for k in LEGACY_RUN_KEYS}
    current = {k: v for k, v in recording.items() if k not in LEGACY_RUN_KEYS}
    if wrapped_yaw(recording):
        from modattn_data.sim.experts import robot_action_yaw_range, yaw_range_meta

        yaw_range = yaw_range_meta(robot_action_yaw_range(recording["robot"]))
        rewrap_action_yaw(tmp, yaw_range[0])
        current.update({"action": ACTION_DEFINITION, ACTION_YAW_RANGE: yaw_range})
    new_info["features"] = with_feature_meta(new_info["features"], recording=current)
    info_file.write_text(json.dumps(new_info, indent=4) + "\n")
    runs_file = root / RUNS_FILE
    if runs_file.is_file():
        shutil.copy2(runs_file, tmp / RUNS_FILE)
    else:
        run = {"params": {**params, "policy": None, "beta": None, "max_steps": None}, "episode_from": 0,
               "episode_to": dataset.meta.total_episodes, "counts": None, "upgraded_from": str(root)}
        (tmp / RUNS_FILE).write_text(json.dumps({"format_version": 1, "runs": [run]}, indent=2) + "\n")
    tmp.rename(out)
    return out


def main(argv: list[str] | None = None) -> int:
    from modattn_data.cli import echo
    from modattn_data.config import parse_config

    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_config(UpgradeConfig, argv, prog="modattn-data upgrade")
    cfg.validate()
    out = upgrade_recording(cfg.root, cfg.out, cfg.overwrite)
    echo(f"upgraded {cfg.root} -> {out}")
    return 0


if __name__ == "__main__":
    from modattn_data.cli import run_command

    sys.exit(run_command("modattn-data upgrade", main))
