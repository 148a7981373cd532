"""What the experiment scripts (cpu_scale, compare, transfer, state_history, recipes) share.

* the figures they report: `TASKS`, `MODULES`;
* the options of compare.py and transfer.py that mean the same in both: `ScaledConfig`;
* the pieces of their commands: `TRAIN_ENV` (the environment of every `lerobot-train`),
  `tracking_off()`, `json_list()`, `resume_train_cmd()` (`lerobot-train --resume` of an interrupted
  training), `merge_cmd()` (`lerobot-edit-dataset`'s merge), `eval_cmd()` (`modattn-data eval`, resumed
  where an interrupted one left episodes);
* their steps and the record of what ran: `StepLog` runs each step (`modattn_data.runner.Step`) and
  keeps ``<out>/steps.json`` — per step its full command line, environment, wall time, end time and
  commit, a continued step's `--resume` command beside it;
* what their reports read and print: `dataset_info()`, `check_results()` (a results.json, refused
  when it is of another evaluation), `task_table()` (its success per task), `paired()` (two
  evaluations episode by episode) and `sign_test()` (its discordant pairs), `module_errors_cm()`,
  `commands_section()` (the table of what ran), `shown_steps()`, `shown()`, `machine()`, `git_commit()`;
* a script of steps (state_history.py, recipes.py, name_augmentation.py): `StepsRun` (each command run
  and logged, or only listed with ``--dry-run``; a recording resumed where it stopped; where its
  trainings and their checkpoints are) and `experiment_main()`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from modattn_data.errors import ConfigError
from modattn_data.runner import Step

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("pick", "push", "putdown")
MODULES = ("TAR3D_cm", "EE3D_cm", "DISP_cm")
# One torch thread per process for lerobot-train (the trainer and its data workers share the cores);
# nothing is downloaded.
TRAIN_ENV = {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


@dataclass
class ScaledConfig:
    """Options of an experiment with a `--scale` (compare.py, transfer.py): each script's config
    adds its own; a None is filled from the scale's numbers by the script."""

    # Where the report's files go.
    results: str = str(ROOT / "docs" / "results")
    # cpu (small presets, 2 CPU cores) or paper (the paper's presets, 224 px, a GPU).
    scale: str = "cpu"
    # all, or one of the script's steps (its docstring lists them).
    step: str = "all"
    # Print every command and stop.
    dry_run: bool = False
    # The rest override the scale's numbers (None: the scale's). Training steps:
    steps: int | None = None
    batch_size: int | None = None
    num_workers: int | None = None
    save_freq: int | None = None
    curriculum_max_steps: int | None = None
    # Camera size of the recordings = the policies' image size.
    camera_size: int | None = None
    # Demonstrations recorded.
    episodes: int | None = None
    eval_episodes_per_task: int | None = None
    # Cap on control steps per evaluation episode (default: the task's).
    max_steps: int | None = None
    device: str | None = None
    # `modattn-data record --noise` of the recordings.
    noise: str = "dart"
    # Processes of `modattn-data record` and `modattn-data eval`.
    workers: int = 2
    eval_workers: int = 2
    lr: float = 1e-3
    # Label-consistent random shift of the training images (fraction of the side).
    augment_shift: float = 0.04
    # Actions of each predicted chunk played before predicting again.
    n_action_steps: int = 5

    def check_scale_and_step(self, steps: tuple[str, ...], scales) -> None:
        if self.scale not in scales:
            raise ConfigError(f"--scale must be one of {', '.join(scales)}, got {self.scale!r}")
        if self.step not in ("all", *steps):
            raise ConfigError(f"--step must be all or one of {', '.join(steps)}, got {self.step!r}")


def check_at_least(values: dict, minimum: float) -> None:
    """ConfigError naming the first option of `values` ({name: value}; None is left out) below `minimum`."""
    for name, value in values.items():
        if value is not None and value < minimum:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= {minimum}, got {value}")


# -- commands -------------------------------------------------------------------------------------
def tracking_off() -> str:
    """lerobot-train's option that turns experiment tracking off (its name differs across LeRobot versions)."""
    from modattn_data.lerobot_compat import tracking_off as flag

    return flag()


def json_list(names) -> str:
    """A list option of lerobot-train (draccus), e.g. ``["LANG","TAR2D"]``."""
    return "[" + ",".join(f'"{n}"' for n in names) + "]"


def resume_train_cmd(out_dir: Path, steps: int, lerobot_train: str) -> list[str] | None:
    """``lerobot-train --config_path=… --resume=true`` when `out_dir` holds a checkpoint, else None;
    ConfigError when that training was started for another number of steps."""
    config = out_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if not config.exists():
        return None
    done = json.loads(config.read_text()).get("steps")
    if done is not None and done != steps:
        raise ConfigError(f"{out_dir} holds a training of {done} steps, not {steps}: pass the number of steps it "
                          f"was started with ({done}), or another --out")
    return [lerobot_train, f"--config_path={config}", "--resume=true"]


def merge_cmd(repo_id: str, new_root: Path, roots: list[Path]) -> list[str]:
    """``lerobot-edit-dataset --operation.type=merge`` of the datasets at `roots` (all of `repo_id`), in
    that order, into `new_root`."""
    from modattn_data.runner import bin_path

    return [bin_path("lerobot-edit-dataset"), f"--new_repo_id={repo_id}", f"--new_root={new_root}",
            "--operation.type=merge", f"--operation.repo_ids=[{', '.join([repo_id] * len(roots))}]",
            f"--operation.roots=[{', '.join(map(str, roots))}]"]


def eval_cmd(mdata: str, policy: Path, robot: str, *, episodes_per_task: int, seed: int, workers: int, device: str,
             out: Path, max_steps: int | None = None, extra: tuple[str, ...] = ()) -> list[str]:
    """``modattn-data eval`` of `policy` on `robot` (held-out phrasings) into `out`; with ``--resume``
    where an interrupted evaluation left its finished episodes there."""
    cmd = [mdata, "eval", "--policy", str(policy), "--robot", robot, "--episodes-per-task", str(episodes_per_task),
           "--seed", str(seed), "--instructions", "eval", "--workers", str(workers), "--device", device, *extra]
    if max_steps is not None:
        cmd += ["--max-steps", str(max_steps)]
    cmd += ["--out", str(out), "--quiet"]
    if (out / "episodes" / "plan.json").exists() and not (out / "results.json").exists():
        cmd.append("--resume")
    return cmd


# -- the record of a run ---------------------------------------------------------------------------
class StepLog:
    """``<out>/steps.json``: what each step of a run ran. A step that was skipped (its result
    existed) keeps what was recorded when it ran; one that continued an interrupted run (its
    command differs from the full one) has that command under ``resumed`` and the time of all its
    runs; another call of the script writing the same file meanwhile keeps its entries."""

    def __init__(self, out: Path):
        self.out = out
        self.file = out / "steps.json"
        self.state: dict = json.loads(self.file.read_text()) if self.file.exists() else {}
        self._runner: Step | None = None

    def run(self, name: str, cmd: list[str], done: Path | None = None, env: dict | None = None,
            full: list[str] | None = None) -> None:
        """Run step `name` (`modattn_data.runner.Step`: skipped when `done` exists, its output in
        ``<out>/logs/<name>.log``) and record it."""
        if self._runner is None:
            self.out.mkdir(parents=True, exist_ok=True)
            self._runner = Step(self.out)
        self._runner.run(name, cmd, done, env)
        self.record(name, self._runner.times[name], cmd, full, env)

    def save(self) -> None:
        self.file.write_text(json.dumps(self.state, indent=2) + "\n")

    def record(self, name: str, seconds: float, cmd: list[str], full: list[str] | None = None,
               env: dict | None = None) -> None:
        """Note step `name`: `cmd` ran for `seconds` (0: skipped); `full`, when given, is the command
        it continues (the one a fresh run would have run)."""
        if self.file.exists():
            self.state = {**json.loads(self.file.read_text()), **{k: v for k, v in self.state.items() if k == name}}
        entry = self.state.setdefault(name, {})
        if seconds <= 0 and "command" in entry:
            return
        full = full or cmd
        entry["command"] = shlex.join(full)
        if env:
            entry["env"] = dict(env)
        if seconds > 0:
            if cmd != full:
                entry.setdefault("resumed", []).append(shlex.join(cmd))
                entry["seconds"] = round(entry.get("seconds", 0) + seconds, 1)
            else:
                entry.pop("resumed", None)
                entry["seconds"] = round(seconds, 1)
            entry["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
            entry["commit"] = git_commit()
        self.save()


def shown_steps(state: dict, names) -> dict:
    """The entries of `names` in a steps.json, each with ``shown``: its environment and command as a
    reader of the report would type them (paths in the repository relative to it)."""
    steps = {}
    for name, entry in state.items():
        if name in names:
            env = " ".join(f"{k}={v}" for k, v in entry.get("env", {}).items())
            steps[name] = {**entry, "shown": (env + " " if env else "") + shown(entry.get("command", ""))}
    return steps


# -- what the reports read ---------------------------------------------------------------------------
def dataset_info(root: Path) -> dict | None:
    """A LeRobot dataset's meta/info.json, or None where there is none."""
    path = root / "meta" / "info.json"
    return json.loads(path.read_text()) if path.exists() else None


def check_results(path: Path, expected: dict, experiment: str) -> dict:
    """The summary of a results.json, refused when it is of another evaluation than `expected`
    (e.g. other episodes per task) or lacks one of the three tasks."""
    summary = json.loads(path.read_text())["summary"]
    diff = [f"{k} {summary.get(k)!r} (expected {v!r})" for k, v in expected.items() if summary.get(k) != v]
    if diff:
        raise ConfigError(f"{path} is of another evaluation: {', '.join(diff)}; delete its folder to evaluate again, "
                          "or pass the options it was made with")
    missing = [t for t in TASKS if t not in summary.get("tasks", {})]
    if missing:
        raise ConfigError(f"{path} has no episodes of {', '.join(missing)}: the {experiment} evaluates all three tasks")
    return summary


def shown(cmd: str) -> str:
    """A command line as a user in the repository types it: paths relative to it, no venv prefix; a
    long ``--dataset.episodes`` list shortened (the JSON next to the report keeps the whole command)."""
    cmd = cmd.replace(str(Path(sys.executable).parent) + "/", "").replace(str(ROOT) + "/", "")

    def short(m: re.Match) -> str:
        eps = m.group(1).split(",")
        return m.group(0) if len(eps) <= 8 else f"--dataset.episodes=[{','.join(eps[:3])},…,{eps[-1]}] ({len(eps)} episodes)"

    return re.sub(r"--dataset\.episodes=\[([0-9, ]+)\]", short, cmd)


def prob_cell(x: float | None) -> str:
    """A probability for a report's table (e.g. LANG's of the target): four decimals, or n/a."""
    return "n/a" if x is None else f"{x:.4f}"


def machine() -> str:
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


def git_commit() -> str | None:
    """The repository's commit, with "+uncommitted changes" when tracked files differ from it."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return commit + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def task_table(results: dict) -> dict:
    """Per task and over all (``all``) the success of a 90-episode results.json; ``all`` also holds the
    closed-loop module errors (mean over the episodes, as the summary gives them) and the median of the
    episodes' TAR3D (a target pushed off the table puts one episode's mean tens of cm off)."""
    import numpy as np

    summary = results["summary"]
    table = {t: {k: g[k] for k in ("episodes", "successes", "success_rate", "success_ci95", "failures")}
             for t, g in summary["tasks"].items()}
    table["all"] = {k: summary.get(k) for k in ("episodes", "successes", "success_rate", "success_ci95",
                                                "TAR3D_cm", "EE3D_cm", "DISP_cm")}
    tar = [e["TAR3D_cm"] for e in results["episodes"] if e.get("TAR3D_cm") is not None]
    table["all"]["TAR3D_cm_median"] = float(np.median(tar)) if tar else None
    return table


def paired(a: list[dict], b: list[dict]) -> dict:
    """Episode by episode (the same layouts and sentences): how many only `a` won, only `b`, both, neither."""
    if [e["seed"] for e in a] != [e["seed"] for e in b]:
        raise ConfigError("the two evaluations played other episodes: evaluate both with the same --eval-seed")
    won = [(bool(x["success"]), bool(y["success"])) for x, y in zip(a, b, strict=True)]
    return {"only_first": sum(x and not y for x, y in won), "only_second": sum(y and not x for x, y in won),
            "both": sum(x and y for x, y in won), "neither": sum(not x and not y for x, y in won)}


def sign_test(only_first: int, only_second: int) -> float:
    """Two-sided exact sign test (McNemar's exact test) on the discordant pairs of `paired()`: the
    probability, were both equally likely to win an episode the other loses, of a split at least this
    uneven."""
    n = only_first + only_second
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(only_first, only_second) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


# -- a script of steps -------------------------------------------------------------------------------
class StepsRun:
    """What a script of steps (state_history.py, recipes.py) does with each command: run it through
    `StepLog`, or with ``cfg.dry_run`` only keep its line in `commands`."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.out = Path(cfg.out)
        from modattn_data.runner import bin_path

        self.mdata = bin_path("modattn-data")
        self.log = StepLog(self.out)
        self.commands: list[str] = []

    def run(self, name: str, cmd: list[str], done: Path | None = None, env: dict | None = None,
            full: list[str] | None = None) -> None:
        if self.cfg.dry_run:
            self.commands.append(" ".join(full or cmd))
            return
        self.log.run(name, cmd, done, env, full)

    def train_dir(self, name: str) -> Path:
        return self.out / "train" / name

    def policy_dir(self, name: str) -> Path:
        """The last checkpoint of training `name`; ``base``: the script's ``--base`` checkpoint, where it has one."""
        if name == "base" and getattr(self.cfg, "base", None):
            return Path(self.cfg.base)
        return self.train_dir(name) / "checkpoints" / "last" / "pretrained_model"

    def resumed_record(self, name: str, root: Path, cmd: list[str], done: Path | None) -> None:
        """Run the recording `cmd`, as `--resume` where an earlier run left shards or episodes in `root`."""
        started = root.exists() or Path(str(root) + ".shards").exists()
        self.run(name, cmd + ["--resume"] if started else cmd, done, full=cmd)


def experiment_main(config_cls, run_cls, prog: str, argv: list[str] | None) -> int:
    """A script's main: parse `config_cls` from `argv`, execute `run_cls`, say what it wrote (or, with
    ``--dry-run``, every command)."""
    import logging

    from modattn_data.cli import echo
    from modattn_data.config import parse_config

    cfg = parse_config(config_cls, argv, prog=prog)
    run = run_cls(cfg)
    if not cfg.dry_run:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    for path in run.execute():
        echo(f"wrote {path}")
    for line in run.commands:
        echo(line)
    return 0


def module_errors_cm(path: Path) -> dict:
    """A `modattn_data.eval.module_errors --json` file in cm, with its frame and episode counts."""
    m = json.loads(path.read_text())
    return {"TAR3D_cm": 100 * m["TAR3D_err_m"], "EE3D_cm": 100 * m["EE3D_err_m"], "DISP_cm": 100 * m["DISP_err_m"],
            "frames": m["frames"], "episodes": len(m["episodes"])}


def commands_section(steps: dict, missing: list[str] = ()) -> list[str]:
    """The end of a report: what is `missing` (not run yet), then the "Commands" table of
    `shown_steps()`' entries: wall time, commit, command."""
    lines = ["", "Not run yet: " + ", ".join(f"`{m}`" for m in missing)] if missing else []
    lines += ["", "## Commands", "", "| step | wall time | commit | command |", "| --- | --- | --- | --- |"]
    for name, s in steps.items():
        t = f"{s['seconds'] / 60:.1f} min" if "seconds" in s else "—"
        lines.append(f"| {name} | {t} | {s.get('commit') or '—'} | `{s['shown']}` |")
    return lines + ["", "A step without a wall time was not run by this script: its result was already there."]
