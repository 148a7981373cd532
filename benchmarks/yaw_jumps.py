"""Where a recording's action yaw jumps by 2pi: the same rotation, two targets far apart in the loss.

    python benchmarks/yaw_jumps.py --root runs/cpu_scale/data/train_round_7 --out benchmarks/results/yaw_jumps_round_7

The action's yaw is an angle: an Euler yaw in (-pi, pi] (what `record` wrote before the yaw was made
continuous) jumps by 2pi between two steps where the fingers turn through +-pi, although the grip
site barely moves. A policy regressing the yaw then sees, for nearly the same state, targets 2pi
apart. `modattn-data upgrade` re-wraps such a recording into the arm's `action_yaw_range`. This
script reads a recording's actions (no video) and counts, per task, the steps where the yaw goal
changes by more than pi from the step before (within an episode) and the episodes that have one;
and the yaw's mean and standard deviation (the normaliser's spread). Writes `<out>.json` and
`<out>.md` with the command, commit and machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.common import git_commit, machine  # noqa: E402
from modattn_data.contract import ACTION, ACTION_NAMES, ACTION_YAW_RANGE, SIM_TASK_INDEX, TASK_NAMES, feature_meta  # noqa: E402

YAW = ACTION_NAMES.index("yaw")


def yaw_jumps(root: Path) -> dict:
    """Per task (and "all"): episodes, steps, yaw jumps > pi, episodes with one, the yaw's mean and std."""
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/*/*.parquet (not a LeRobot dataset?)")
    df = pd.concat([pd.read_parquet(f, columns=["episode_index", ACTION, SIM_TASK_INDEX]) for f in files])
    df = df.sort_values(["episode_index"], kind="stable")
    yaw = np.stack(df[ACTION].to_numpy())[:, YAW].astype(np.float64)
    episode = df["episode_index"].to_numpy()
    task = np.array([int(np.asarray(t).ravel()[0]) for t in df[SIM_TASK_INDEX]])
    jump = np.zeros(len(yaw), dtype=bool)
    jump[1:] = (np.abs(np.diff(yaw)) > np.pi) & (episode[1:] == episode[:-1])
    out = {}
    for name, sel in [*((n, task == i) for i, n in enumerate(TASK_NAMES)), ("all", np.ones(len(yaw), dtype=bool))]:
        if not sel.any():
            continue
        out[name] = {"episodes": int(np.unique(episode[sel]).size), "steps": int(sel.sum()),
                     "jumps": int(jump[sel].sum()), "episodes_with_jumps": int(np.unique(episode[sel & jump]).size),
                     "yaw_mean": float(yaw[sel].mean()), "yaw_std": float(yaw[sel].std()),
                     "yaw_min": float(yaw[sel].min()), "yaw_max": float(yaw[sel].max())}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, help="a recording (modattn-data record), labelled or not")
    ap.add_argument("--out", default="benchmarks/results/yaw_jumps")
    args = ap.parse_args()
    root = Path(args.root)
    info = json.loads((root / "meta" / "info.json").read_text())
    yaw_range = (feature_meta(info["features"], "recording") or {}).get(ACTION_YAW_RANGE)
    res = {"root": str(root), "action_yaw_range": yaw_range, "tasks": yaw_jumps(root)}
    meta = {"command": "python benchmarks/yaw_jumps.py " + " ".join(sys.argv[1:]), "commit": git_commit(),
            "machine": machine(), "python": platform.python_version()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"_meta": meta, **res}, indent=2) + "\n")
    where = (f"in the arm's `{ACTION_YAW_RANGE}` [{yaw_range[0]:.3f}, {yaw_range[1]:.3f})" if yaw_range
             else "an Euler yaw in (-pi, pi] (no `action_yaw_range` in its metadata)")
    lines = [f"# Jumps of the action yaw by more than pi ({root.name})", "",
             f"`{meta['command']}` (commit {meta['commit']}, {meta['machine']})", "",
             f"The recording's yaw is {where}.", "",
             "| task | episodes | steps | jumps | episodes with a jump | yaw mean (rad) | yaw std (rad) | yaw min … max (rad) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {name} | {r['episodes']} | {r['steps']} | {r['jumps']} | {r['episodes_with_jumps']} | {r['yaw_mean']:.2f} "
              f"| {r['yaw_std']:.2f} | {r['yaw_min']:.2f} … {r['yaw_max']:.2f} |" for name, r in res["tasks"].items()]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
