"""Success rate of the scripted experts: N seeded episodes per robot and task, no rendering.

    python benchmarks/expert_success.py --robots panda ur5e kinova3 --tasks pick push putdown --episodes 50 \
        --json docs/expert_success.json
    python benchmarks/expert_success.py --robots panda --episodes 50 --noise dart --json docs/expert_success_dart.json

`--noise` runs the experts under `record --noise`'s perturbations (DART): how often they still
succeed is how many attempts a noisy recording discards.

The experts are reactive (`modattn_data.sim.experts`): every goal is decided from the simulator
state of that step by a phase machine, not replayed from a plan made at the start. The table gives,
per robot and task, the success rate, the mean episode length in control steps, and the episodes
that ended because the expert had no sound action left (`expert.failure`, e.g. the target fell off
the table). The JSON has a `_meta` entry with the command, the expert kind and the run time.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import sys
import time

import numpy as np

from modattn_data.sim.episode import run_expert_episode
from modattn_data.sim.noise import NoiseSpec
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.scene import make_env
from modattn_data.sim.tasks import TASK_NAMES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", nargs="+", default=["panda", "ur5e", "kinova3"])
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", default="none", help="noise injection as `record --noise` takes it (none, dart, key=value,...)")
    p.add_argument("--json", help="also write the table as JSON here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    noise = NoiseSpec.parse(args.noise)
    table: dict = {}
    t_start = time.time()
    for robot in args.robots:
        env = make_env(robot, cameras=())
        for task in args.tasks:
            t0 = time.time()
            ok, fails, frames, no_action = 0, [], 0, {}
            for ep in range(args.episodes):
                seed = args.seed * 100_000 + ep
                rng = np.random.default_rng(seed)
                target = OBJECT_NAMES[int(rng.integers(len(OBJECT_NAMES)))]
                result = run_expert_episode(env, task, target, seed, noise=noise)
                ok += result.success
                frames += result.num_frames
                reason = result.plan_info.get("failure")
                if reason:
                    no_action[reason] = no_action.get(reason, 0) + 1
                if not result.success:
                    state = {k: round(float(v), 3) for k, v in result.final_state.items()}
                    fails.append((seed, target, state, reason or "step cap"))
            rate = ok / args.episodes
            table[f"{robot}/{task}"] = {
                "success": rate, "episodes": args.episodes, "mean_steps": round(frames / args.episodes, 1),
                "no_sound_action": no_action, "failures": fails,
            }
            print(f"{robot:8s} {task:8s} {100 * rate:5.1f}%  ({ok}/{args.episodes}, "
                  f"{frames / args.episodes:.0f} steps/episode, {time.time() - t0:.0f}s)", flush=True)
            for f in fails[:6]:
                print("    fail", f, flush=True)
        env.close()
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=False).stdout.strip()
        commit += "+uncommitted changes" if dirty else ""
    except OSError:
        commit = ""
    table["_meta"] = {
        "command": "python benchmarks/expert_success.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "noise": noise.to_dict() if noise else None,
        "experts": "reactive: each goal decided from the current simulator state (phase machine, modattn_data.sim.experts)",
        "commit": commit, "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "seconds": round(time.time() - t_start),
    }
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(table, fh, indent=1)
    print()
    print("Reactive experts (goals decided from the simulator state at every step).")
    print("| robot | " + " | ".join(args.tasks) + " |")
    print("| --- |" + " --- |" * len(args.tasks))
    for robot in args.robots:
        cells = []
        for t in args.tasks:
            row = table[f"{robot}/{t}"]
            cells.append(f"{100 * row['success']:.0f}% ({round(row['success'] * args.episodes)}/{args.episodes}), "
                         f"{row['mean_steps']:.0f} steps")
        print(f"| {robot} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
