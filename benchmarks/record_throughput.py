"""Frames/s of `modattn-data record` against a bare robosuite loop on the same scene, in one run.

    python benchmarks/record_throughput.py --robot panda --episodes 48 --camera-size 224

Rows, each in a fresh process (library imports happen before its timing starts):

* bare:      the same episodes (same seeds, tasks, targets, failed attempts included), building the
             scene, then `env.step` + camera rendering only;
* record:    `record()` with one worker (adds LeRobot's writer: frame buffering, streaming video
             encoding, parquet, per-episode datasets and their aggregation);
* record x2: `record()` with `--workers 2` (two datatrove tasks at once, then the final aggregation);
* bare x2:   the bare loop in two processes at once, each with its own scene and half the cores for
             rendering: what two simulations alone reach on this machine (the ceiling of record x2).

Overhead = 1 - record / bare frames/s; the 2-worker speed-up = record x2 / record. The results go to
benchmarks/results/record_throughput.json and .md (command, git commit, machine, per-row figures).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from modattn_data.record.recorder import (
    EpisodeSpec,
    RecordConfig,
    llvmpipe_threads,
    record,
)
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
    with llvmpipe_threads(render_threads):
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
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    t0 = time.perf_counter()
    frames = 0
    threads = max(1, len(os.sched_getaffinity(0)) // 2)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"), initializer=_bare_worker_init,
                             initargs=(cfg, threads)) as pool:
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


def run_row(row: str, base: dict, work: Path) -> tuple[int, float]:
    import lerobot.datasets.aggregate
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    workers = ROWS[row]
    if row == "bare x2":
        frames, dt = bare_loop_x2(RecordConfig(root=str(work / "unused"), **base))
    elif workers is None:
        frames, dt = bare_loop(RecordConfig(root=str(work / "unused"), **base))
    else:
        frames, dt = timed_record(RecordConfig(root=str(work / f"w{workers}"), workers=workers, **base))
    return frames, dt


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                               cwd=Path(__file__).parent).stdout.strip()
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty else "")
    except OSError:
        return "unknown"


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
            "platform": platform.platform()}


def write_results(out_dir: Path, result: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "record_throughput.json").write_text(json.dumps(result, indent=2) + "\n")
    s = result["summary"]
    lines = [
        "# Recorder throughput",
        "",
        f"Command: `{result['command']}`  ",
        f"Commit: {result['commit']}  ",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores, Python {result['machine']['python']}  ",
        f"Setting: {result['setting']}",
        "",
        "| row | frames | seconds | frames/s |",
        "| --- | ---: | ---: | ---: |",
    ]
    for row, r in result["rows"].items():
        lines.append(f"| {row} | {r['frames']} | {statistics.median(r['seconds']):.1f} | "
                     f"{statistics.median(r['frames_per_s']):.1f} |")
    lines += [
        "",
        f"Recorder overhead over the bare loop: {s['overhead_percent']:.1f}% (target <= 15%).  ",
        f"2 workers / 1 worker: {s['speedup_2_workers']:.2f}x (target >= 1.5x on 2 cores).  ",
        f"Two bare loops at once / one bare loop: {s['bare_x2_speedup']:.2f}x (the ceiling of 2 workers on this machine).",
        "",
        f"Medians over {result['repeat']} round(s).",
        "",
    ]
    (out_dir / "record_throughput.md").write_text("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="panda")
    p.add_argument("--task", default="all")
    p.add_argument("--episodes", type=int, default=48, help="episodes per row (default 48)")
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--render-samples", type=int, default=0, help="anti-aliasing samples (record --render-samples)")
    p.add_argument("--workdir", default=None)
    p.add_argument("--repeat", type=int, default=1, help="rounds of the four rows (medians are reported)")
    p.add_argument("--results", default=str(Path(__file__).parent / "results"),
                   help="folder for record_throughput.json and .md")
    p.add_argument("--child", choices=sorted(ROWS), default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = dict(robot=args.robot, task=args.task, episodes=args.episodes, camera_size=args.camera_size,
                render_samples=args.render_samples, quiet=True)
    if args.child:
        frames, dt = run_row(args.child, base, Path(args.workdir))
        print(json.dumps({"frames": frames, "seconds": dt}))
        return 0

    work = Path(args.workdir or tempfile.mkdtemp(prefix="modattn_bench_"))
    setting = (f"{args.robot}, task {args.task}, {args.episodes} episodes, {args.camera_size}x{args.camera_size} "
               f"camera, {args.render_samples} render samples")
    print(setting, flush=True)
    rows = {row: {"frames": 0, "seconds": [], "frames_per_s": []} for row in ROWS}
    for round_ in range(args.repeat):
        for row in ROWS:
            cmd = [sys.executable, __file__, "--child", row, "--workdir", str(work / f"round_{round_}"),
                   "--robot", args.robot, "--task", args.task, "--episodes", str(args.episodes),
                   "--camera-size", str(args.camera_size), "--render-samples", str(args.render_samples)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode:
                sys.stderr.write(out.stderr[-3000:])
                raise SystemExit(f"row {row!r} failed (exit {out.returncode})")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            rows[row]["frames"] = r["frames"]
            rows[row]["seconds"].append(r["seconds"])
            rows[row]["frames_per_s"].append(r["frames"] / r["seconds"])
            print(f"  round {round_ + 1}: {row:10s} {r['frames']:6d} frames {r['seconds']:7.1f} s "
                  f"{rows[row]['frames_per_s'][-1]:7.1f} frames/s", flush=True)
    shutil.rmtree(work, ignore_errors=True)
    fps = {row: statistics.median(r["frames_per_s"]) for row, r in rows.items()}
    summary = {
        "overhead_percent": 100 * (1 - fps["record"] / fps["bare"]),
        "speedup_2_workers": fps["record x2"] / fps["record"],
        "bare_x2_speedup": fps["bare x2"] / fps["bare"],
    }
    result = {
        "command": " ".join(["python", "benchmarks/record_throughput.py", *(argv if argv is not None else sys.argv[1:])]),
        "commit": _git_commit(),
        "machine": _machine(),
        "setting": setting,
        "repeat": args.repeat,
        "rows": rows,
        "summary": summary,
    }
    write_results(Path(args.results), result)
    print(f"recorder overhead vs bare loop: {summary['overhead_percent']:.1f}%; 2 workers: "
          f"{summary['speedup_2_workers']:.2f}x; bare loop x2: {summary['bare_x2_speedup']:.2f}x; "
          f"written to {args.results}/record_throughput.{{json,md}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
