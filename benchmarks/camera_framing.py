"""How the scene's workspace camera frames the work: where the placement region lands in the image,
how wide each object is in pixels, and whether the grip site stays in view along the experts' paths.

    python benchmarks/camera_framing.py --robots panda ur5e kinova3 --camera-size 128 --episodes 6 \
        --layouts 40 --out benchmarks/results/camera_framing

Per robot: the image rectangle (rows, columns) of the placement region's corners on the table top;
each object's width in pixels (the smaller side of its segmentation mask's bounding box, over
`--layouts` seeded layouts: min / median / max); and over `--episodes` expert episodes (tasks cycle)
the range of the grip site's projected position and the fraction of steps it is inside the image.
`--camera-view` picks the camera's pose (`framed`, the default, or `wide`: modattn_data/sim/scene.py).
Writes `<out>.json` and `<out>.md` with the command, commit and machine.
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
from robosuite.utils.camera_utils import get_camera_transform_matrix, project_points_from_world_to_camera

from modattn_data.sim.episode import reset_episode, run_expert_episode
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.scene import CAMERA_VIEWS, PLACEMENT_X, PLACEMENT_Y, TABLE_TOP_Z, WORKSPACE_CAMERA, make_env
from modattn_data.sim.tasks import TASK_NAMES


def measure(robot: str, size: int, episodes: int, layouts: int, view: str = "framed") -> dict:
    env = make_env(robot, camera_size=size, camera_segmentations="instance", camera_view=view)
    try:
        M = get_camera_transform_matrix(env.sim, WORKSPACE_CAMERA, size, size)

        def project(points):  # (row, column) pixels
            return project_points_from_world_to_camera(np.atleast_2d(points), M, size, size)

        corners = np.array([[x, y, TABLE_TOP_Z] for x in PLACEMENT_X for y in PLACEMENT_Y])
        pc = project(corners)
        instances = list(env.model.instances_to_ids.keys())
        widths = {name: [] for name in OBJECT_NAMES}
        for i in range(layouts):
            obs = reset_episode(env, 10_000 + i)
            seg = obs[f"{WORKSPACE_CAMERA}_segmentation_instance"][..., 0]
            for name in OBJECT_NAMES:
                rows, cols = np.nonzero(seg == instances.index(name) + 1)
                if len(rows):
                    widths[name].append(int(min(rows.max() - rows.min() + 1, cols.max() - cols.min() + 1)))
        path = []
        for ep in range(episodes):
            task = TASK_NAMES[ep % len(TASK_NAMES)]
            target = OBJECT_NAMES[ep % len(OBJECT_NAMES)]
            run_expert_episode(env, task, target, 20_000 + ep, on_step=lambda obs, goal: path.append(project(env.grip_site_pos_world())[0]))
        path = np.array(path)
        inside = ((path >= 0) & (path < size)).all(axis=1)
        return {
            "placement_rows": [int(pc[:, 0].min()), int(pc[:, 0].max())],
            "placement_cols": [int(pc[:, 1].min()), int(pc[:, 1].max())],
            "placement_width_fraction": float((pc[:, 1].max() - pc[:, 1].min()) / size),
            "object_width_px": {n: ([min(w), float(np.median(w)), max(w)] if w else None) for n, w in widths.items()},
            "grip_site_rows": [int(path[:, 0].min()), int(path[:, 0].max())],
            "grip_site_cols": [int(path[:, 1].min()), int(path[:, 1].max())],
            "grip_site_inside": float(inside.mean()),
            "steps": int(len(path)),
        }
    finally:
        env.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", nargs="+", default=["panda", "ur5e", "kinova3"])
    p.add_argument("--camera-size", type=int, default=128)
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--layouts", type=int, default=40)
    p.add_argument("--camera-view", default="framed", choices=list(CAMERA_VIEWS))
    p.add_argument("--out", default="benchmarks/results/camera_framing")
    args = p.parse_args(argv)
    t0 = time.time()
    table = {r: measure(r, args.camera_size, args.episodes, args.layouts, args.camera_view) for r in args.robots}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    meta = {"command": "python benchmarks/camera_framing.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "commit": commit, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "seconds": round(time.time() - t0),
            "camera_size": args.camera_size, "camera_view": args.camera_view}
    with open(args.out + ".json", "w") as fh:
        json.dump({"_meta": meta, **table}, fh, indent=1)
    lines = [f"# Workspace camera framing at {args.camera_size} px, view `{args.camera_view}`", "", f"`{meta['command']}` (commit {commit}, {meta['machine']})", "",
             "| robot | placement region rows | columns (width) | grip site rows | columns | grip site in image | "
             + " | ".join(f"{n} px (min/median/max)" for n in OBJECT_NAMES) + " |",
             "| --- " * (6 + len(OBJECT_NAMES)) + "|"]
    for r, m in table.items():
        w = [("n/a" if m["object_width_px"][n] is None else "{}/{:g}/{}".format(*m["object_width_px"][n])) for n in OBJECT_NAMES]
        lines.append(f"| {r} | {m['placement_rows'][0]}–{m['placement_rows'][1]} | {m['placement_cols'][0]}–{m['placement_cols'][1]} "
                     f"({100 * m['placement_width_fraction']:.0f}%) | {m['grip_site_rows'][0]}–{m['grip_site_rows'][1]} | "
                     f"{m['grip_site_cols'][0]}–{m['grip_site_cols'][1]} | {100 * m['grip_site_inside']:.0f}% of {m['steps']} steps | "
                     + " | ".join(w) + " |")
    with open(args.out + ".md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
