"""Which way the put-down expert turns the target, and whether a policy can tell from what it sees.

    python benchmarks/putdown_turns.py --root runs/cpu_scale/data/panda_all --out benchmarks/results/putdown_turns

Put-down turns the held target a quarter turn; the expert chooses the sense (`PutDownExpert.turn_left`)
from the target's start yaw and the wrist's. A policy sees neither once the target is lifted: of the
state it has, the wrist's yaw is what bears on the sense. This script reads a recording's put-down
episodes (the `action` goals, no video) and measures, over the turning steps (gripper closed, the yaw
goal moving by more than `--min-rate` rad per step), the sense of the turn against the wrist's yaw
goal relative to its value at the episode's first step (the arm's home), in bins of `--bin` rad: the
share of turning steps in bins where both senses occur, and how often the majority sense of a step's
bin is its own sense — the best any predictor of the sense from the wrist's yaw alone can do (50%:
no better than a coin). Writes `<out>.json` and `<out>.md` with the command, commit and machine.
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
from modattn_data.contract import SIM_TASK_INDEX  # noqa: E402
from modattn_data.sim.tasks import TASK_NAMES  # noqa: E402

YAW = 5  # action: [x, y, z, roll, pitch, yaw, gripper]
GRIPPER = 6


def turning_steps(root: Path, min_rate: float) -> tuple[pd.DataFrame, int]:
    """One row per turning step of the put-down episodes: episode, wrist yaw offset from home (rad),
    sense (+1 / -1); and the number of put-down episodes."""
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/*/*.parquet (not a LeRobot dataset?)")
    df = pd.concat([pd.read_parquet(f, columns=["episode_index", "action", SIM_TASK_INDEX]) for f in files])
    putdown = TASK_NAMES.index("putdown")
    rows, episodes = [], 0
    for ep, g in df.groupby("episode_index"):
        if int(np.asarray(g[SIM_TASK_INDEX].iloc[0]).ravel()[0]) != putdown:
            continue
        episodes += 1
        a = np.stack(g["action"].to_numpy())
        yaw = np.unwrap(a[:, YAW].astype(np.float64))
        rate = np.diff(yaw, append=yaw[-1])
        for i in np.where((a[:, GRIPPER] > 0) & (np.abs(rate) > min_rate))[0]:
            rows.append((int(ep), float(yaw[i] - yaw[0]), int(np.sign(rate[i]))))
    return pd.DataFrame(rows, columns=["episode", "wrist_offset", "sense"]), episodes


def measure(steps: pd.DataFrame, bin_size: float) -> dict:
    bins = np.floor(steps["wrist_offset"] / bin_size).astype(int)
    both, majority_right = 0, 0
    table = []
    for b, g in steps.groupby(bins):
        pos, neg = int((g["sense"] > 0).sum()), int((g["sense"] < 0).sum())
        if pos and neg:
            both += pos + neg
        majority_right += max(pos, neg)
        table.append({"wrist_offset_rad": [round(b * bin_size, 3), round((b + 1) * bin_size, 3)], "positive": pos,
                      "negative": neg})
    n = len(steps)
    return {"turning_steps": n, "episodes_turning": int(steps["episode"].nunique()),
            "positive_steps": int((steps["sense"] > 0).sum()), "negative_steps": int((steps["sense"] < 0).sum()),
            "share_in_bins_with_both_senses": both / n if n else None,
            "best_sense_from_wrist_yaw": majority_right / n if n else None, "bins": table}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, help="a recording (modattn-data record)")
    ap.add_argument("--bin", type=float, default=0.2, help="wrist-yaw bin, rad")
    ap.add_argument("--min-rate", type=float, default=0.05, help="yaw-goal change per step that counts as turning, rad")
    ap.add_argument("--out", default="benchmarks/results/putdown_turns")
    args = ap.parse_args()
    root = Path(args.root)
    steps, episodes = turning_steps(root, args.min_rate)
    res = {"root": str(root), "putdown_episodes": episodes, **measure(steps, args.bin)}
    meta = {"command": "python benchmarks/putdown_turns.py " + " ".join(sys.argv[1:]), "commit": git_commit(),
            "machine": machine(), "python": platform.python_version()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"_meta": meta, **res}, indent=2) + "\n")
    lines = [f"# Put-down: the sense of the turn against the wrist's yaw ({root.name})", "",
             f"`{meta['command']}` (commit {meta['commit']}, {meta['machine']})", "",
             f"{res['putdown_episodes']} put-down episodes, {res['episodes_turning']} with turning steps; "
             f"{res['turning_steps']} turning steps: {res['positive_steps']} turning positive (counter-clockwise), "
             f"{res['negative_steps']} negative. {100 * res['share_in_bins_with_both_senses']:.1f}% of them are in "
             f"{args.bin} rad wrist-yaw bins where both senses occur; the best guess of the sense from the wrist's yaw "
             f"alone (each bin's majority) is right for {100 * res['best_sense_from_wrist_yaw']:.1f}% of the steps.", "",
             "| wrist yaw goal − home (rad) | turning + | turning − |", "| --- | --- | --- |"]
    lines += [f"| {b['wrist_offset_rad'][0]:+.1f} … {b['wrist_offset_rad'][1]:+.1f} | {b['positive']} | {b['negative']} |"
              for b in res["bins"]]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
