"""Frames/s of `modattn-data record` against a bare robosuite loop on the same scene, in one run.

    python benchmarks/record_throughput.py --robot panda --episodes 48 --camera-size 224 --repeat 3 --bare-x2

* bare:      the same episodes (same seeds, tasks, targets, failed attempts included), building the
             scene, then `env.step` + camera rendering only;
* record:    `record()` with one worker (builds the scene; adds frame buffering, video encoding,
             parquet, per-episode parts and the final merge);
* record x2: `record()` with `--workers 2` (adds the workers' start-up: spawn, imports, scenes).
* bare x2:   (with `--bare-x2`) the bare loop in two processes at once, each with its own scene and,
             like each of record's two workers, one llvmpipe render thread; a free process takes the
             next episode. What two simulations alone reach on this machine: a ceiling for
             `record x2`, and `bare x2 / bare` one for the two-worker speed-up of any recorder whose
             one-worker row is as fast as the bare loop.

Each row runs in a fresh process, as `modattn-data record` would: library imports (robosuite,
LeRobot, torch) happen there before its timing starts (they are not per-frame work and the bare loop
does not pay them either), and a recorder that has not rendered yet may fork its helper processes.
The default, 48 episodes (a round of the four rows took 6–7 minutes on 2 cores), measures a
recording's steady rate. Every row pays its scene's start-up once, and two processes rarely run out
of episodes at the same moment; in a short run these fixed parts hold back the two-process rows
most (at 12 episodes, 2.5 s of a 19 s two-worker run: record_timeline.py in docs/record.md).
Overhead = 1 - record / bare frames/s. Each row also reports the CPU time it used per frame (all
its processes and threads), which bounds what two workers can reach on this machine's cores. The
figures go to docs/ with this command line.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from modattn_data.record.recorder import EpisodeSpec, RecordConfig, record
from modattn_data.sim.episode import run_expert_episode
from modattn_data.sim.scene import make_env


def bare_loop(cfg: RecordConfig) -> tuple[int, float]:
    t0 = time.perf_counter()
    env = make_env(cfg.robot, camera_size=cfg.camera_size, cameras=tuple(cfg.cameras),
                   render_samples=cfg.render_samples)
    env.reset()
    frames = 0
    for i in range(cfg.episodes):
        spec = EpisodeSpec.make(cfg, i)
        for attempt in range(20):
            res = run_expert_episode(env, spec.task, spec.target, spec.layout_seed(cfg, attempt))
            frames += res.num_frames if res.success else 0
            if res.success:
                break
    dt = time.perf_counter() - t0
    env.close()
    return frames, dt


_BARE_ENV = None


def _bare_worker_init(cfg: RecordConfig, render_threads: int) -> None:
    global _BARE_ENV
    from modattn_data.record.processes import helper_init
    from modattn_data.record.recorder import _llvmpipe_threads

    helper_init()
    with _llvmpipe_threads(render_threads):
        _BARE_ENV = make_env(cfg.robot, camera_size=cfg.camera_size, cameras=tuple(cfg.cameras),
                             render_samples=cfg.render_samples)
        _BARE_ENV.reset()


def _bare_episode(cfg: RecordConfig, index: int) -> int:
    spec = EpisodeSpec.make(cfg, index)
    for attempt in range(20):
        res = run_expert_episode(_BARE_ENV, spec.task, spec.target, spec.layout_seed(cfg, attempt))
        if res.success:
            return res.num_frames
    return 0


def bare_loop_x2(cfg: RecordConfig) -> tuple[int, float]:
    """The bare loop's episodes in two processes at once (see the module docstring)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from modattn_data.record.processes import process_context, thread_budget

    t0 = time.perf_counter()
    frames = 0
    with ProcessPoolExecutor(2, mp_context=process_context(), initializer=_bare_worker_init,
                             initargs=(cfg, thread_budget(2))) as pool:
        todo, pending = list(range(cfg.episodes)), set()
        while todo or pending:
            while todo and len(pending) < 2:  # one episode per free process, none queued ahead
                pending.add(pool.submit(_bare_episode, cfg, todo.pop(0)))
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            frames += sum(f.result() for f in done)
        dt = time.perf_counter() - t0
    return frames, dt


def timed_record(cfg: RecordConfig) -> tuple[int, float]:
    t0 = time.perf_counter()
    root = record(cfg)
    dt = time.perf_counter() - t0
    info = json.loads((root / "meta" / "info.json").read_text())
    return int(info["total_frames"]), dt


ROWS = {"bare": None, "record": 1, "record x2": 2, "bare x2": None}


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (helpers are joined when `record`
    returns, so their time is counted)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_row(row: str, base: dict, work: Path) -> tuple[int, float, float]:
    import lerobot.datasets.aggregate  # noqa: F401  (imports outside the timings, see above)
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    workers = ROWS[row]
    cpu0 = cpu_seconds()
    if row == "bare x2":
        frames, dt = bare_loop_x2(RecordConfig(root=str(work / "unused"), **base))
    elif workers is None:
        frames, dt = bare_loop(RecordConfig(root=str(work / "unused"), **base))
    else:
        frames, dt = timed_record(RecordConfig(root=str(work / f"w{workers}"), workers=workers, **base))
    return frames, dt, cpu_seconds() - cpu0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="panda")
    p.add_argument("--task", default="all")
    p.add_argument("--episodes", type=int, default=48, help="episodes per row (default 48: see above)")
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--render-samples", type=int, default=0, help="anti-aliasing samples (record --render-samples)")
    p.add_argument("--workdir", default=None)
    p.add_argument("--repeat", type=int, default=1, help="rounds of the three rows (medians are reported)")
    p.add_argument("--bare-x2", action="store_true",
                   help="also run the bare loop in two processes at once (the ceiling of two workers)")
    p.add_argument("--child", choices=sorted(ROWS), default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = dict(robot=args.robot, task=args.task, episodes=args.episodes, camera_size=args.camera_size,
                render_samples=args.render_samples, quiet=True)
    if args.child:
        frames, dt, cpu = run_row(args.child, base, Path(args.workdir))
        print(json.dumps({"frames": frames, "seconds": dt, "cpu_seconds": cpu}))
        return 0

    work = Path(args.workdir or tempfile.mkdtemp(prefix="modattn_bench_"))
    print(f"{args.robot}, {args.episodes} episodes, {args.camera_size}x{args.camera_size} camera, "
          f"{args.render_samples} render samples", flush=True)
    rows = [row for row in ROWS if row != "bare x2" or args.bare_x2]
    overheads, speedups, ceilings, efficiencies = [], [], [], []
    cpu_ms: dict[str, list[float]] = {row: [] for row in rows}
    for round_ in range(args.repeat):
        fps = {}
        for row in rows:
            cmd = [sys.executable, __file__, "--child", row, "--workdir", str(work / f"round_{round_}"),
                   "--robot", args.robot, "--task", args.task, "--episodes", str(args.episodes),
                   "--camera-size", str(args.camera_size), "--render-samples", str(args.render_samples)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode:
                sys.stderr.write(out.stderr[-3000:])
                raise SystemExit(f"row {row!r} failed (exit {out.returncode})")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            fps[row] = r["frames"] / r["seconds"]
            cpu_ms[row].append(1000 * r["cpu_seconds"] / r["frames"])
            print(f"  round {round_ + 1}: {row:10s} {r['frames']:6d} frames {r['seconds']:7.1f} s "
                  f"{fps[row]:7.1f} frames/s {cpu_ms[row][-1]:5.1f} CPU-ms/frame", flush=True)
        overheads.append(100 * (1 - fps["record"] / fps["bare"]))
        speedups.append(fps["record x2"] / fps["record"])
        line = f"  round {round_ + 1}: recorder overhead {overheads[-1]:.1f}%, 2 workers {speedups[-1]:.2f}x"
        if args.bare_x2:
            ceilings.append(fps["bare x2"] / fps["bare"])
            efficiencies.append(fps["record x2"] / fps["bare x2"])
            line += (f"; bare loop in 2 processes {ceilings[-1]:.2f}x the bare loop, "
                     f"record x2 at {100 * efficiencies[-1]:.0f}% of it")
        print(line, flush=True)
    shutil.rmtree(work, ignore_errors=True)
    # Rounds interleave the rows, so a machine whose speed drifts biases every ratio alike.
    print(f"recorder overhead vs bare loop: median {statistics.median(overheads):.1f}% "
          f"(rounds: {', '.join(f'{o:.1f}' for o in overheads)})")
    print(f"speed-up with 2 workers: median {statistics.median(speedups):.2f}x "
          f"(rounds: {', '.join(f'{x:.2f}' for x in speedups)})")
    if ceilings:
        print(f"bare loop in 2 processes / bare loop: median {statistics.median(ceilings):.2f}x "
              f"(rounds: {', '.join(f'{x:.2f}' for x in ceilings)}); record x2 / bare x2: median "
              f"{100 * statistics.median(efficiencies):.0f}% (rounds: {', '.join(f'{100 * x:.0f}' for x in efficiencies)})")
    # Two workers keep every core busy: their frames/s cannot exceed cores / CPU time per frame.
    cores = len(os.sched_getaffinity(0))
    bound = cores * 1000 / statistics.median(cpu_ms["record x2"])
    print(f"CPU per frame: median {', '.join(f'{row} {statistics.median(v):.1f} ms' for row, v in cpu_ms.items())}; "
          f"{cores} cores bound 2 workers to {bound:.1f} frames/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
