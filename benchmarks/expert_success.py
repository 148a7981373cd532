"""Success rate of the scripted experts: N seeded episodes per robot and task, no rendering.

    python benchmarks/expert_success.py --robots panda ur5e kinova3 --tasks pick push putdown --episodes 50
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np

from modattn_data.sim.episode import run_expert_episode
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.scene import make_env
from modattn_data.sim.tasks import TASK_NAMES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", nargs="+", default=["panda", "ur5e", "kinova3"])
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the table as JSON here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    table = {}
    for robot in args.robots:
        env = make_env(robot, cameras=())
        for task in args.tasks:
            t0 = time.time()
            ok, fails = 0, []
            for ep in range(args.episodes):
                seed = args.seed * 100_000 + ep
                rng = np.random.default_rng(seed)
                target = OBJECT_NAMES[int(rng.integers(len(OBJECT_NAMES)))]
                result = run_expert_episode(env, task, target, seed)
                ok += result.success
                if not result.success:
                    fails.append((seed, target, {k: round(float(v), 3) for k, v in result.final_state.items()}))
            rate = ok / args.episodes
            table[f"{robot}/{task}"] = {"success": rate, "episodes": args.episodes, "failures": fails}
            print(f"{robot:8s} {task:8s} {100 * rate:5.1f}%  ({ok}/{args.episodes}, {time.time() - t0:.0f}s)", flush=True)
            for f in fails[:6]:
                print("    fail", f, flush=True)
        env.close()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(table, fh, indent=1)
    print()
    print("| robot | " + " | ".join(args.tasks) + " |")
    print("| --- |" + " --- |" * len(args.tasks))
    for robot in args.robots:
        cells = [f"{100 * table[f'{robot}/{t}']['success']:.0f}% ({round(table[f'{robot}/{t}']['success'] * args.episodes)}/{args.episodes})" for t in args.tasks]
        print(f"| {robot} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
