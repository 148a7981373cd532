"""Where a policy closes its gripper, against where the reactive expert would: the grasp failures
of a closed-loop evaluation, measured.

    python benchmarks/grasp_offsets.py --policy checkpoints/panda_small --robot panda --task pick \
        --episodes 10 --n-action-steps 1 --temporal-ensemble-coeff 0.01 --out benchmarks/results/grasp_offsets

The policy drives `--episodes` evaluation episodes (`modattn-data eval`'s episodes of `--seed`, the
held-out phrasings). At every step the reactive expert is asked for its goal in the same state
(it never drives). Per episode: the grip site's offset from the target object (x, y, z in the robot
base frame, cm) at the policy's first closing command (gripper > 0), the expert's gripper command
in that state (does it agree that it is time to close?), the distance between the policy's and the
expert's goal positions over the steps the grip site is within 5 cm of the target, and the episode's
success and failure category. With `--task putdown`, also the wrist turn each commands per step in
the states where the expert is turning the target (phase ``rotate``): how far the policy's yaw goal
is from the current finger yaw, against the expert's. Writes `<out>.json` and `<out>.md` with the
command, commit and machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from modattn_data.eval.closed_loop import load_policy, policy_goal, policy_inputs
from modattn_data.eval.rollout import Rollout, draw_eval_episode
from modattn_data.sim.experts import make_expert, rpy_to_rotation, wrap_angle
from modattn_data.sim.scene import make_env

NEAR = 0.05  # m: grip site to target centre, the steps whose goals are compared


def measure(policy_path: str, robot: str, task: str, episodes: int, seed: int, overrides: dict | None = None) -> list[dict]:
    policy, pre, post = load_policy(policy_path, "cpu", overrides)
    cams, size, _ = policy_inputs(policy.config)
    env = make_env(robot, camera_size=size, cameras=tuple(cams))
    rollout = Rollout(env, cams)
    rows = []
    try:
        for i in range(episodes):
            ep = draw_eval_episode(seed, i, (task,), "eval")
            rollout.reset(ep)
            policy.reset()
            expert = make_expert(task, env, ep.target, np.random.default_rng(ep.layout_seed))
            close, near, phases, turns = None, [], {}, []
            while not rollout.done:
                want = expert.goal()
                goal, _ = policy_goal(rollout, policy, pre, post, cams, ep.instruction)
                if expert.phase == "rotate":
                    ee_yaw = expert.read_state().ee_yaw
                    turns.append([abs(wrap_angle(finger_yaw(expert, g) - ee_yaw)) for g in (goal, want)])
                ee, tgt = rollout.ground_truth()
                if close is None and goal[6] > 0:
                    close = {"step": rollout.steps, "offset_cm": (100 * (ee - tgt)).round(2).tolist(),
                             "expert_gripper": float(want[6]), "expert_phase": expert.phase}
                if np.linalg.norm(ee - tgt) < NEAR:
                    near.append(float(np.linalg.norm(goal[:3] - want[:3])))
                    phases[expert.phase] = phases.get(expert.phase, 0) + 1
                rollout.step(goal)
            rows.append({"index": i, "target": ep.target, "success": rollout.success, "failure": rollout.failure,
                         "first_close": close, "near_steps": len(near), "expert_phases_near": phases,
                         "rotate_steps": len(turns),
                         "rotate_turn_rad": np.mean(turns, axis=0).round(3).tolist() if turns else None,
                         "goal_gap_near_cm": round(100 * float(np.mean(near)), 2) if near else None})
    finally:
        env.close()
    return rows


def finger_yaw(expert, goal: np.ndarray) -> float:
    """The finger-axis yaw (base frame) of a goal [x, y, z, roll, pitch, yaw, gripper]."""
    f = rpy_to_rotation(np.asarray(goal[3:6], dtype=np.float64)) @ expert.finger_axis_site
    return float(np.arctan2(f[1], f[0]))


def summarise(rows: list[dict]) -> dict:
    closes = [r["first_close"] for r in rows if r["first_close"]]
    off = np.array([c["offset_cm"] for c in closes]) if closes else np.zeros((0, 3))
    gaps = [r["goal_gap_near_cm"] for r in rows if r["goal_gap_near_cm"] is not None]
    phases: dict[str, int] = {}
    for r in rows:
        for k, v in r["expert_phases_near"].items():
            phases[k] = phases.get(k, 0) + v
    return {
        "episodes": len(rows), "successes": sum(r["success"] for r in rows),
        "closed": len(closes),
        "expert_agrees_to_close": sum(c["expert_gripper"] > 0 for c in closes),
        "offset_at_close_cm_mean_abs": np.abs(off).mean(0).round(2).tolist() if len(off) else None,
        "offset_at_close_cm_mean": off.mean(0).round(2).tolist() if len(off) else None,
        "goal_gap_near_cm_mean": round(float(np.mean(gaps)), 2) if gaps else None,
        "expert_phases_near": dict(sorted(phases.items(), key=lambda kv: -kv[1])),
        "rotate_steps": sum(r["rotate_steps"] for r in rows),
        # mean |yaw goal - finger yaw| (rad) over the rotate steps: [policy, expert]
        "rotate_turn_rad": (np.average([r["rotate_turn_rad"] for r in rows if r["rotate_turn_rad"]], axis=0,
                                       weights=[r["rotate_steps"] for r in rows if r["rotate_turn_rad"]]).round(3).tolist()
                            if any(r["rotate_turn_rad"] for r in rows) else None),
    }


def markdown(args, rows: list[dict], s: dict, meta: dict) -> str:
    lines = [f"# Where the policy closes its gripper ({args.robot}, {args.task})", "",
             f"`{meta['command']}` (commit {meta['commit']}, {meta['machine']}, {meta['seconds']:.0f} s)", "",
             f"{s['successes']}/{s['episodes']} successes; the policy closed in {s['closed']} episodes, and the expert, "
             f"in the same state, would have closed in {s['expert_agrees_to_close']} of them. Mean |offset| of the grip "
             f"site from the target at the first close (x, y, z cm): {s['offset_at_close_cm_mean_abs']}; mean offset: "
             f"{s['offset_at_close_cm_mean']}. Mean distance between the policy's and the expert's goal within "
             f"{100 * NEAR:.0f} cm of the target: {s['goal_gap_near_cm_mean']} cm. The expert's phase in those steps "
             f"(steps): {', '.join(f'{k} {v}' for k, v in s['expert_phases_near'].items())}."
             + (f" In the {s['rotate_steps']} steps where the expert turns the target (rotate), the policy's yaw goal is "
                f"{s['rotate_turn_rad'][0]:.3f} rad from the fingers' yaw on average, the expert's {s['rotate_turn_rad'][1]:.3f} rad."
                if s["rotate_turn_rad"] else ""), "",
             "| episode | target | success | failure | first close: step | offset x, y, z (cm) | expert gripper | expert phase | goal gap near (cm) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        c = r["first_close"] or {}
        lines.append(f"| {r['index']} | {r['target']} | {r['success']} | {r['failure'] or ''} | {c.get('step', '–')} | "
                     f"{c.get('offset_cm', '–')} | {c.get('expert_gripper', '–')} | {c.get('expert_phase', '–')} | "
                     f"{r['goal_gap_near_cm'] if r['goal_gap_near_cm'] is not None else '–'} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--task", default="pick", choices=["pick", "putdown"])
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-action-steps", type=int, default=None, help="override the checkpoint's (as modattn-data eval)")
    ap.add_argument("--temporal-ensemble-coeff", type=float, default=None, help="override the checkpoint's")
    ap.add_argument("--out", default="benchmarks/results/grasp_offsets")
    args = ap.parse_args()
    overrides = {k: v for k, v in (("n_action_steps", args.n_action_steps),
                                   ("temporal_ensemble_coeff", args.temporal_ensemble_coeff)) if v is not None}
    t0 = time.time()
    rows = measure(args.policy, args.robot, args.task, args.episodes, args.seed, overrides)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = None
    meta = {"command": " ".join(["python", "benchmarks/grasp_offsets.py", *sys.argv[1:]]), "commit": commit,
            "machine": f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs", "seconds": time.time() - t0}
    s = summarise(rows)
    with open(args.out + ".json", "w") as fh:
        json.dump({**meta, "summary": s, "episodes": rows}, fh, indent=2)
    with open(args.out + ".md", "w") as fh:
        fh.write(markdown(args, rows, s, meta))
    print(markdown(args, rows, s, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
