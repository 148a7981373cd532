"""Put-down with and without proprioceptive history (`--policy.state_history`), Panda, small preset.

    python experiments/state_history.py --out runs/history                  # every step
    python experiments/state_history.py --dry-run                           # the commands
    python experiments/state_history.py --step report                       # the tables from what ran

The put-down turns the held target a quarter turn from its start yaw, then sets it down and lets go
(`modattn_data.sim.experts.PutDownExpert`). Once the target is lifted, how much of the turn is done
is not in the current frame: the grasp yaw was chosen from the start pose, and a cube turned 90 deg
looks as it did. The joints of earlier frames say it (`modattn_train.state_history`). This
experiment measures what that history is worth, on put-down data alone and with episodes of all
three tasks added, and it made the shipped ``checkpoints/panda_small`` (``--step ship``):

* ``plain`` / ``history`` — ModAttn trained from scratch on ``--episodes`` put-down demonstrations
  (``--noise dart``), the recipe of ``experiments/cpu_scale.py``'s base training, without and with
  ``--policy.state_history``;
* ``finetune_plain`` / ``finetune_history`` — ``--base`` (default ``checkpoints/panda_small_dagger8``,
  the DAgger round-8 checkpoint of experiments/cpu_scale.py) trained on for ``--finetune-steps`` on
  the same demonstrations, without and with history (its encoder starts at zero: the fine-tune
  starts as the checkpoint);
* ``mix_plain`` / ``mix_history`` — the same fine-tunes on the put-down demonstrations merged with
  ``--dagger-episodes`` episodes of all three tasks that ``--base`` drove while the reactive expert
  labelled every frame (``record --policy --beta``, seed ``--dagger-seed``): a put-down fine-tune
  that still sees pick and push, in the states the base policy reaches;
* ``base`` — ``--base`` itself, evaluated on the same episodes.

Every policy plays the same ``--eval-episodes`` put-down episodes (new layouts, held-out phrasings,
seed ``--eval-seed``) with temporal ensembling (``--n-action-steps 1 --temporal-ensemble-coeff
0.01``, as the shipped policy). The fine-tunes also play ``--eval-episodes`` episodes of each of the
three tasks, as experiments/cpu_scale.py's evaluation does: what training on put-down alone does
to pick and push.

Steps (``--step``: record, label, train, eval, heldout, confirm, report, ship or all; ``record`` and
``label`` also record the DAgger episodes, merge them into the demonstrations (``lerobot-edit-dataset
--operation.type=merge``) and label the merge when a ``mix`` variant is asked for):

* heldout — ``--heldout-episodes`` recorded episodes of all three tasks (no noise, held-out phrasings,
  seed ``--heldout-seed``: 1 and these settings are those of experiments/cpu_scale.py's held-out
  recording), and the module errors of the base and of each fine-tune on them
  (``modattn_data.eval.module_errors``): the offline figure the closed-loop TAR3D is held against;
* confirm — with ``--ship-variant V``: V and the base play the 90 episodes of ``--confirm-seed``. V
  was chosen on ``--eval-seed``'s episodes, which therefore overstate it;
* ship — with ``--ship-variant V``, once confirmed: V's checkpoint copied to ``--ship-to`` with a
  README naming its commands, both evaluations and, below them, the base's own README.

Each step is a real command with its log in
``<out>/logs/<name>.log`` and its command line, wall time and commit in ``<out>/steps.json``; a step
whose result exists is skipped, an interrupted one continues (``record --resume``,
``lerobot-train --resume``, ``modattn-data eval --resume``). The report writes
``state_history.md`` and ``state_history.json`` in ``--results``: per policy the put-down success
with its Wilson 95% interval, the failure categories, and for the failed episodes how they ended
(still holding the target at the step cap; the turn reached), from each episode's ``end_state``.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.common import (  # noqa: E402
    TRAIN_ENV,
    StepsRun,
    commands_section,
    dataset_info,
    eval_cmd,
    experiment_main,
    git_commit,
    machine,
    merge_cmd,
    module_errors_cm,
    paired,
    resume_train_cmd,
    shown,
    shown_steps,
    task_table,
    tracking_off,
)
from modattn_data.cli import run_command  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.eval.rollout import MAX_STEPS  # noqa: E402
from modattn_data.eval.stats import wilson_interval  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

REPO_ID = "modattn/panda_putdown"
STEPS = ("record", "label", "train", "eval", "heldout", "confirm", "report", "ship")
VARIANTS = ("plain", "history", "finetune_plain", "finetune_history", "mix_plain", "mix_history")
EVAL_EXTRA = ("--task", "putdown", "--n-action-steps", "1", "--temporal-ensemble-coeff", "0.01")


@dataclass
class HistoryConfig:
    """Put-down with and without state history (see the module doc)."""

    out: str = str(ROOT / "runs" / "history")
    results: str = str(ROOT / "docs" / "results" / "state_history")
    step: str = "all"
    dry_run: bool = False
    # Put-down demonstrations recorded (seed --seed, --noise dart) for every training.
    episodes: int = 200
    seed: int = 300
    camera_size: int = 128
    workers: int = 2
    # The history's frame offsets (20 Hz): 0.25, 0.75, 1.5 and 3 s back.
    offsets: list[int] = field(default_factory=lambda: [5, 15, 30, 60])
    # Which trainings run (all by default).
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    steps: int = 4000  # from scratch
    finetune_steps: int = 2000
    batch_size: int = 32
    num_workers: int = 2
    lr: float = 1e-3
    # The checkpoint the fine-tunes start from, also evaluated as it is (the round-8 checkpoint of
    # experiments/cpu_scale.py, checkpoints/panda_small until this experiment's `ship` replaced it).
    base: str = str(ROOT / "checkpoints" / "panda_small_dagger8")
    # The mix variants' DAgger episodes (all three tasks, --base driving with probability 1 - beta).
    dagger_episodes: int = 150
    dagger_beta: float = 0.3
    dagger_seed: int = 109
    eval_episodes: int = 30
    eval_seed: int = 0
    device: str = "cpu"
    # Held-out recorded episodes for the offline module errors (no noise, held-out phrasings); seed 1
    # and these settings are those of experiments/cpu_scale.py's held-out recording.
    heldout_episodes: int = 30
    heldout_seed: int = 1
    # `ship` copies this variant's checkpoint to --ship-to with a README naming its commands (empty:
    # nothing is shipped, and `all` skips the step).
    ship_variant: str = ""
    # `confirm` plays --ship-variant and --base on the 90 episodes of this other eval seed: the variant
    # was chosen on --eval-seed's episodes, so those overstate it.
    confirm_seed: int = 1
    ship_to: str = str(ROOT / "checkpoints" / "panda_small")

    def validate(self) -> None:
        if self.step not in ("all", *STEPS):
            raise ConfigError(f"--step must be all or one of {', '.join(STEPS)}, got {self.step!r}")
        if self.ship_variant and self.ship_variant not in self.variants:
            raise ConfigError(f"--ship-variant {self.ship_variant!r} is not among --variants {self.variants}")
        if self.ship_variant and self.confirm_seed == self.eval_seed:
            raise ConfigError(f"--confirm-seed must differ from --eval-seed ({self.eval_seed}): the confirmation plays other layouts")
        if self.step in ("ship", "confirm") and not self.ship_variant:
            raise ConfigError(f"--step {self.step} needs --ship-variant, one of --variants (e.g. mix_history)")
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad:
            raise ConfigError(f"unknown --variants {bad}; valid: {', '.join(VARIANTS)}")
        for name in ("episodes", "steps", "finetune_steps", "eval_episodes", "batch_size", "dagger_episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise ConfigError(f"--dagger-beta must be in [0, 1], got {self.dagger_beta}")
        if any(v.startswith(("finetune", "mix")) for v in self.variants) or self.step in ("all", "eval"):
            if not (Path(self.base) / "config.json").exists():
                raise ConfigError(f"--base {self.base} is not a saved policy (no config.json); pass a pretrained_model folder")


class HistoryRun(StepsRun):
    def __init__(self, cfg: HistoryConfig):
        cfg.validate()
        super().__init__(cfg)
        self.data = self.out / "data" / "panda_putdown"
        self.labeled = self.out / "data" / "panda_putdown_labeled"
        self.dagger = self.out / "data" / "dagger_base"  # --base driving, all three tasks
        self.mix = self.out / "data" / "mix"  # the put-down demonstrations and the DAgger episodes
        self.mix_labeled = self.out / "data" / "mix_labeled"
        self.heldout = self.out / "data" / "panda_heldout"
        self.heldout_labeled = self.out / "data" / "panda_heldout_labeled"

    # -- the steps -------------------------------------------------------------------------------
    def record_cmd(self, root: Path, task: str, episodes: int, seed: int, *extra: str) -> list[str]:
        c = self.cfg
        return [self.mdata, "record", "--robot", "panda", "--task", task, "--episodes", str(episodes),
                "--root", str(root), "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
                "--workers", str(c.workers), "--seed", str(seed), *extra, "--quiet"]

    def record(self) -> None:
        c = self.cfg
        done = self.data / "meta" / "info.json"
        if done.exists() and json.loads(done.read_text())["total_episodes"] < c.episodes:
            done = None
        self.resumed_record("record", self.data,
                            self.record_cmd(self.data, "putdown", c.episodes, c.seed, "--noise", "dart"), done)
        if self.mixing:
            self.resumed_record("record_dagger", self.dagger,
                                self.record_cmd(self.dagger, "all", c.dagger_episodes, c.dagger_seed, "--policy", c.base,
                                                "--beta", str(c.dagger_beta)),
                                self.dagger / "meta" / "info.json")

    @property
    def mixing(self) -> bool:
        return any(v.startswith("mix") for v in self.cfg.variants)

    def label(self) -> None:
        self.run("label", [self.mdata, "label", "--root", str(self.data), "--out", str(self.labeled)],
                 done=self.labeled / "meta" / "info.json")
        if self.mixing:
            self.run("merge", merge_cmd(REPO_ID, self.mix, [self.data, self.dagger]), done=self.mix / "meta" / "info.json")
            self.run("label_mix", [self.mdata, "label", "--root", str(self.mix), "--out", str(self.mix_labeled)],
                     done=self.mix_labeled / "meta" / "info.json")

    def train_cmd(self, variant: str) -> tuple[list[str], int]:
        c, out_dir = self.cfg, self.train_dir(variant)
        finetune = variant.startswith(("finetune", "mix"))
        steps = c.finetune_steps if finetune else c.steps
        data = self.mix_labeled if variant.startswith("mix") else self.labeled
        cmd = [bin_path("lerobot-train")]
        cmd += [f"--policy.path={c.base}"] if finetune else [
            "--policy.type=modattn", "--policy.preset=small", f"--policy.image_size={c.camera_size}"]
        cmd += [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={data}", "--dataset.video_backend=pyav",
                f"--policy.device={c.device}", "--policy.push_to_hub=false", tracking_off(),
                "--policy.scheduler=cosine", f"--policy.optimizer_lr={c.lr}", f"--steps={steps}",
                f"--batch_size={c.batch_size}", f"--num_workers={c.num_workers}", f"--save_freq={min(1000, steps)}",
                f"--log_freq={max(1, min(200, steps // 20))}", "--seed=0", f"--output_dir={out_dir}",
                f"--job_name=state_history_{variant}"]
        if not finetune:  # cpu_scale.py's base recipe
            cmd += ["--policy.curriculum_max_steps=300", "--policy.augment_shift=0.04", "--policy.n_action_steps=5"]
        if variant.endswith("history"):
            cmd.append("--policy.state_history=[" + ",".join(map(str, c.offsets)) + "]")
        return cmd, steps

    def train(self) -> None:
        for v in self.cfg.variants:
            full, steps = self.train_cmd(v)
            out_dir = self.train_dir(v)
            done = out_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "config.json"
            self.run(f"train_{v}", resume_train_cmd(out_dir, steps, bin_path("lerobot-train")) or full,
                     done=done, env=TRAIN_ENV, full=full)

    def eval_dir(self, variant: str) -> Path:
        return self.out / "eval" / variant

    def eval_step(self, name: str, variant: str, out: Path, seed: int, extra: tuple[str, ...]) -> None:
        """`modattn-data eval` of `variant` into `out` (resumed where an earlier run left episodes)."""
        c = self.cfg
        cmd = eval_cmd(self.mdata, self.policy_dir(variant), "panda", episodes_per_task=c.eval_episodes, seed=seed,
                       workers=c.workers, device=c.device, out=out, extra=extra)
        self.run(name, cmd, done=out / "results.json", full=[x for x in cmd if x != "--resume"])

    def evaluate(self) -> None:
        for v in ("base", *self.cfg.variants):
            self.eval_step(f"eval_{v}", v, self.eval_dir(v), self.cfg.eval_seed, EVAL_EXTRA)
        for v in self.all_task_variants:  # what a put-down fine-tune does to pick and push
            self.eval_step(f"eval_all_{v}", v, self.eval_all_dir(v), self.cfg.eval_seed, EVAL_EXTRA[2:])

    def heldout_result(self, variant: str) -> Path:
        return self.out / "heldout" / f"{variant}.json"

    def heldout_step(self) -> None:
        """The module errors of the base and of the fine-tunes on held-out recorded episodes of all three
        tasks: the offline figure their closed-loop TAR3D is held against."""
        c = self.cfg
        self.run("heldout_record", self.record_cmd(self.heldout, "all", c.heldout_episodes, c.heldout_seed,
                                                   "--instructions", "eval"),
                 done=self.heldout / "meta" / "info.json")
        self.run("heldout_label", [self.mdata, "label", "--root", str(self.heldout), "--out", str(self.heldout_labeled)],
                 done=self.heldout_labeled / "meta" / "info.json")
        for v in ("base", *self.all_task_variants):
            result = self.heldout_result(v)
            self.run(f"heldout_module_errors_{v}",
                     [sys.executable, "-m", "modattn_data.eval.module_errors", "--policy", str(self.policy_dir(v)),
                      "--root", str(self.heldout_labeled), "--repo-id", REPO_ID, "--last-fraction", "1",
                      "--json", str(result)],
                     done=result)

    def confirm_dir(self, variant: str) -> Path:
        return self.out / f"eval_all_seed{self.cfg.confirm_seed}" / variant

    def confirm(self) -> None:
        for v in ("base", self.cfg.ship_variant):
            self.eval_step(f"confirm_{v}", v, self.confirm_dir(v), self.cfg.confirm_seed, EVAL_EXTRA[2:])

    @property
    def all_task_variants(self) -> list[str]:
        return [v for v in self.cfg.variants if v.startswith(("finetune", "mix"))]

    def eval_all_dir(self, variant: str) -> Path:
        return self.out / "eval_all" / variant

    # -- the report ------------------------------------------------------------------------------
    def collect(self) -> dict:
        rows, episodes, missing = {}, {}, []
        for v in ("base", *self.cfg.variants):
            path = self.eval_dir(v) / "results.json"
            if not path.exists():
                missing.append(str(path))
                continue
            results = json.loads(path.read_text())
            rows[v], episodes[v] = summarise(results, self.cfg.eval_episodes), results["episodes"]
        if not rows:
            raise ConfigError("no evaluation to report; missing: " + ", ".join(missing)
                              + " (run python experiments/state_history.py --step eval)")
        all_tasks = {}
        for v in self.all_task_variants:
            path = self.eval_all_dir(v) / "results.json"
            if not path.exists():
                missing.append(str(path))
                continue
            all_tasks[v] = task_table(json.loads(path.read_text()))
        confirm = {}
        for v in ("base", self.cfg.ship_variant) if self.cfg.ship_variant else ():
            path = self.confirm_dir(v) / "results.json"
            if path.exists():
                confirm[v] = task_table(json.loads(path.read_text()))
            else:
                missing.append(str(path))
        heldout = {}
        for v in ("base", *self.all_task_variants):
            path = self.heldout_result(v)
            if path.exists():
                heldout[v] = module_errors_cm(path)
        pairs = {}
        for a, b in (("plain", "history"), ("finetune_plain", "finetune_history"), ("mix_plain", "mix_history"),
                     ("finetune_history", "mix_history")):
            if a in rows and b in rows:
                pairs[f"{a} vs {b}"] = paired(episodes[a], episodes[b])
        steps = shown_steps(self.log.state, set(self.log.state))
        return {
            "written_by": "python experiments/state_history.py --step report"
                          + (f" --ship-variant {self.cfg.ship_variant}" if self.cfg.ship_variant else ""),
            "commit": git_commit(), "machine": machine(),
            "data": {"root": str(self.data.relative_to(ROOT)) if self.data.is_relative_to(ROOT) else str(self.data),
                     "episodes": (dataset_info(self.data) or {}).get("total_episodes"),
                     "frames": (dataset_info(self.data) or {}).get("total_frames"), "seed": self.cfg.seed,
                     "episode_length": episode_lengths(self.data)},
            "dagger": None if not self.mixing else {
                "episodes": (dataset_info(self.dagger) or {}).get("total_episodes"),
                "frames": (dataset_info(self.dagger) or {}).get("total_frames"),
                "beta": self.cfg.dagger_beta, "seed": self.cfg.dagger_seed},
            "offsets": self.cfg.offsets, "base": self.cfg.base, "ship_to": self.cfg.ship_to,
            "policies": rows, "all_tasks": all_tasks, "confirm": {"seed": self.cfg.confirm_seed, "policies": confirm},
            "heldout_module_errors": heldout, "paired": pairs, "missing": missing, "steps": steps,
        }

    def report(self) -> list[Path]:
        result = self.collect()
        results = Path(self.cfg.results)
        results.mkdir(parents=True, exist_ok=True)
        (results / "state_history.json").write_text(json.dumps(result, indent=2) + "\n")
        (results / "state_history.md").write_text(markdown(result))
        return [results / "state_history.json", results / "state_history.md"]

    def ship(self) -> list[Path]:
        """Copy `--ship-variant`'s checkpoint to `--ship-to` with a README: the fine-tune's commands, its
        two 90-episode evaluations, and the base checkpoint's own README below them (its lineage)."""
        c, v = self.cfg, self.cfg.ship_variant
        src, dst = self.policy_dir(v), Path(c.ship_to)
        results = self.eval_all_dir(v) / "results.json"
        if not (src / "config.json").exists() or not results.exists():
            raise ConfigError(f"nothing to ship: {src} or {results} is missing (run --step train and --step eval "
                              f"with --variants {v})")
        shipped = (dst / "model.safetensors").exists() and (dst / "model.safetensors").read_bytes() == (
            src / "model.safetensors").read_bytes()
        base_readme = (Path(c.base) / "README.md").read_text() if (Path(c.base) / "README.md").exists() else ""
        if SHIP_MARK in base_readme:
            raise ConfigError(f"--base {c.base} is itself a checkpoint shipped by this script; pass the checkpoint "
                              "it was fine-tuned from (its README names it)")
        confirmed = self.confirm_dir(v) / "results.json"
        if not confirmed.exists():
            raise ConfigError(f"{v} was chosen on eval seed {c.eval_seed}'s episodes; play it on other layouts first "
                              f"(--step confirm --ship-variant {v}: {confirmed} is missing)")
        readme = checkpoint_readme(self, v, json.loads(results.read_text())["summary"], base_readme,
                                   json.loads(confirmed.read_text())["summary"])
        if shipped:  # the weights are there already: the README is written again
            (dst / "README.md").write_text(readme)
            return [dst / "README.md"]
        tmp = dst.with_name(dst.name + ".new")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        (tmp / "README.md").write_text(readme)
        shutil.rmtree(dst, ignore_errors=True)
        tmp.rename(dst)
        return [dst / "README.md"]

    def execute(self) -> list[Path]:
        todo = STEPS if self.cfg.step == "all" else (self.cfg.step,)
        written: list[Path] = []
        for name in todo:
            if name == "report":
                if not self.cfg.dry_run:
                    written += self.report()
            elif name == "ship":
                if self.cfg.ship_variant and not self.cfg.dry_run:
                    written += self.ship()
            elif name == "confirm":
                if self.cfg.ship_variant:
                    self.confirm()
            else:
                {"record": self.record, "label": self.label, "train": self.train, "eval": self.evaluate,
                 "heldout": self.heldout_step}[name]()
        return written


LABELS = {
    "base": "the base checkpoint as it is",
    "plain": "from scratch",
    "history": "from scratch, state history",
    "finetune_plain": "base fine-tuned",
    "finetune_history": "base fine-tuned, state history",
    "mix_plain": "base fine-tuned with its DAgger episodes",
    "mix_history": "base fine-tuned with its DAgger episodes, state history",
}


def _task_rows(table: dict) -> list[str]:
    rows = []
    for v, g in table.items():
        cells = [f"{g[t]['successes']}/{g[t]['episodes']}" for t in ("pick", "push", "putdown") if t in g]
        lo, hi = g["all"]["success_ci95"]
        rows.append(f"| {LABELS[v]} (`{v}`) | " + " | ".join(cells) + f" | {g['all']['successes']}/"
                    f"{g['all']['episodes']} ({100 * g['all']['success_rate']:.1f}%, {100 * lo:.1f}–{100 * hi:.1f}%) |")
    return rows


def summarise(results: dict, expected_episodes: int) -> dict:
    """Put-down success (Wilson 95%), failures, and how the failed episodes ended, of one results.json."""
    eps = [e for e in results["episodes"] if e["task"] == "putdown"]
    if len(eps) != expected_episodes:
        raise ConfigError(f"{results['summary'].get('results_file', 'a results.json')} has {len(eps)} put-down "
                          f"episodes, not --eval-episodes {expected_episodes}: delete its folder to evaluate again")
    wins = sum(bool(e["success"]) for e in eps)
    failed = [e for e in eps if not e["success"]]
    ends = [e.get("end_state") for e in failed]
    held = [s for s in ends if s and s["grasped"]]
    return {
        "episodes": len(eps), "successes": wins, "success_rate": wins / len(eps),
        "success_ci95": list(wilson_interval(wins, len(eps))),
        "failures": results["summary"]["tasks"]["putdown"]["failures"],
        "failed_holding_at_cap": len(held) if all(ends) else None,
        "held_turn_deg": sorted(round(math.degrees(s["turn"]), 1) for s in held),
        "held_height_cm": sorted(round(100 * s["height"], 1) for s in held),
        "TAR3D_cm": results["summary"]["tasks"]["putdown"].get("TAR3D_cm"),
        "policy": results["summary"].get("policy"),
    }


def episode_lengths(root: Path) -> dict | None:
    """Median, 90th percentile and longest episode (frames) of a recording: how long the expert takes."""
    import numpy as np
    import pandas as pd

    files = sorted((root / "meta" / "episodes").glob("**/*.parquet"))
    if not files:
        return None
    lengths = pd.concat([pd.read_parquet(f, columns=["length"]) for f in files])["length"].to_numpy()
    return {"median": float(np.median(lengths)), "p90": float(np.percentile(lengths, 90)), "max": int(lengths.max())}


def _lengths(e: dict | None) -> str:
    if not e:
        return ""
    return (f"; the expert's episodes take {e['median']:.0f} frames (median; 90th percentile {e['p90']:.0f}, "
            f"longest {e['max']}) against the evaluation's cap of {MAX_STEPS['putdown']}")


def _old_name(r: dict) -> str:
    """Where commands that ran before `ship` name the base by the folder `ship` has since filled."""
    old = shown(r.get("ship_to", ""))
    if not old or Path(r["ship_to"]) == Path(r["base"]) or not any(names_path(s["shown"], old) for s in r["steps"].values()):
        return ""
    return f" (the commands below that ran before the `ship` step name it `{old}`, its folder then)"


def _trained_on(dagger: dict | None) -> str:
    if not dagger:
        return "The trainings saw put-down demonstrations only."
    return (f"The `mix_*` fine-tunes also saw {dagger['episodes']} episodes of all three tasks ({dagger['frames']} frames) "
            f"that the base checkpoint drove while the expert labelled every frame (`--beta {dagger['beta']}`, seed "
            f"{dagger['seed']}); the other trainings saw put-down demonstrations only.")


SHIP_MARK = "Fine-tuned by `python experiments/state_history.py"


def names_path(cmd: str, path: str) -> bool:
    """Whether `cmd` names `path` itself (or a file in it), not merely a longer name that starts so."""
    return re.search(re.escape(path) + r"(?![\w.-])", cmd) is not None


def _success(summary: dict) -> str:
    lo, hi = summary["success_ci95"]
    return (f"{summary['successes']} ({100 * summary['success_rate']:.1f}%, 95% interval {100 * lo:.1f}%–{100 * hi:.1f}%); "
            "per task: " + ", ".join(f"{t} {g['successes']}/{g['episodes']}" for t, g in summary["tasks"].items()))


def checkpoint_readme(run: HistoryRun, variant: str, summary: dict, base_readme: str, confirmed: dict) -> str:
    """The shipped checkpoint's README: how it was fine-tuned from the base, and the base's README."""
    c, state = run.cfg, run.log.state
    names = ["record", "record_dagger", "merge", "label_mix"] if variant.startswith("mix") else ["record", "label"]
    cmds = [shown(state[n]["command"]) for n in [*names, f"train_{variant}"]
            if "command" in state.get(n, {})]
    dagger = (f" and {c.dagger_episodes} episodes of all three tasks that the base drove while the reactive expert "
              f"labelled every frame (`--beta {c.dagger_beta}`, seed {c.dagger_seed})") if variant.startswith("mix") else ""
    history = (f" It keeps the robot's state history (`state_history` {c.offsets}: the state differences to "
               "0.25, 0.75, 1.5 and 3 s back enter its proprioception token).") if variant.endswith("history") else ""
    lines = [
        "# panda_small: ModAttn, small preset, trained on the CPU",
        "",
        f"{SHIP_MARK} --out {shown(str(run.out))} --variants {variant} --ship-variant {variant}` "
        f"(commit {state.get(f'train_{variant}', {}).get('commit', 'n/a')}): the base checkpoint below, trained on "
        f"for {c.finetune_steps} steps on {c.episodes} new put-down demonstrations (`--noise dart`, seed {c.seed}){dagger}."
        + history,
        "",
        *("    " + cmd for cmd in cmds),
        "",
        *([f"In these commands `{shown(c.ship_to)}` is the base: they ran before this checkpoint replaced it there. "
           f"The base is kept as `{shown(c.base)}`.", ""]
          if Path(c.ship_to) != Path(c.base) and any(names_path(cmd, shown(c.ship_to)) for cmd in cmds) else []),
        "It plays the actions with ACT's temporal ensembling, as the base did (`n_action_steps` 1, "
        "`temporal_ensemble_coeff` 0.01).",
        "",
        "Evaluate it on layouts of your own (any `--seed`):",
        "",
        "    modattn-data eval --policy checkpoints/panda_small --robot panda --seed 7",
        "",
        f"On {summary['episodes']} evaluation episodes (eval seed {c.eval_seed}, held-out phrasings), the ones it was "
        f"chosen on, it succeeded in {_success(summary)}. On the {confirmed['episodes']} episodes of eval seed "
        f"{c.confirm_seed}: {_success(confirmed)}. docs/results/state_history/state_history.md has the tables.",
        "",
    ]
    if base_readme:
        body = base_readme.split("\n", 1)[1] if base_readme.startswith("# ") else base_readme
        lines += ["## The base checkpoint", "", f"`{shown(c.base)}`, as its README describes it:", "", body.strip(), ""]
    return "\n".join(lines)


def markdown(r: dict) -> str:
    d = r["data"]
    lines = [
        "# Put-down: proprioceptive history, and a fine-tune that keeps pick and push",
        "",
        f"Written by `{r['written_by']}` (commit {r['commit']}, {r['machine']}).",
        f"Demonstrations: {d['episodes']} put-down episodes ({d['frames']} frames, 128 px, `--noise dart`, seed "
        f"{d['seed']}){_lengths(d.get('episode_length'))}. History offsets: {r['offsets']} frames (20 Hz). Base checkpoint: "
        f"`{shown(r['base'])}`" + _old_name(r) + ".",
        "Every policy plays the same put-down episodes (new layouts, held-out phrasings, eval seed 0) with temporal "
        "ensembling. " + _trained_on(r.get("dagger")),
        "",
        "| policy | success | 95% interval | failures | failed while still holding the target at the step cap | TAR3D |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for v, g in r["policies"].items():
        lo, hi = g["success_ci95"]
        fails = ", ".join(f"{k} {n}" for k, n in g["failures"].items() if n) or "none"
        held = "—" if g["failed_holding_at_cap"] is None else str(g["failed_holding_at_cap"])
        tar = "—" if g["TAR3D_cm"] is None else f"{g['TAR3D_cm']:.2f} cm"
        lines.append(f"| {LABELS[v]} (`{v}`) | {g['successes']}/{g['episodes']} ({100 * g['success_rate']:.1f}%) | "
                     f"{100 * lo:.1f}%–{100 * hi:.1f}% | {fails} | {held} | {tar} |")
    lines += ["", "Of the failed episodes that still held the target at the step cap, the turn reached "
              "(degrees; the expert turns 90 and the task needs at least 45) and the target's height above the table:", ""]
    for v, g in r["policies"].items():
        if g["held_turn_deg"]:
            lines.append(f"* `{v}`: turn {g['held_turn_deg']}; height (cm) {g['held_height_cm']}")
    if r["paired"]:
        lines += ["", "Episode by episode (the same layouts and sentences):", ""]
        for name, c in r["paired"].items():
            a, b = name.split(" vs ")
            lines.append(f"* `{a}` vs `{b}`: won by both {c['both']}, only by `{a}` {c['only_first']}, "
                         f"only by `{b}` {c['only_second']}, by neither {c['neither']}")
    if r.get("all_tasks"):
        lines += ["", "The fine-tunes on all three tasks (experiments/cpu_scale.py's evaluation: 30 episodes per task, eval "
                  "seed 0, temporal ensembling; docs/results/cpu_scale.md has the base's figures on these episodes):", "",
                  "| policy | pick | push | put-down | all |", "| --- | --- | --- | --- | --- |", *_task_rows(r["all_tasks"])]
    if r.get("confirm", {}).get("policies"):
        lines += ["", f"Confirmation (`--step confirm`): the fine-tune to ship was chosen on the episodes above, so it and "
                  f"the base also play the 90 episodes of eval seed {r['confirm']['seed']} (other layouts and sentences):", "",
                  "| policy | pick | push | put-down | all |", "| --- | --- | --- | --- | --- |",
                  *_task_rows(r["confirm"]["policies"])]
    if r.get("heldout_module_errors"):
        h = r["heldout_module_errors"]
        n = next(iter(h.values()))
        lines += ["", f"Module errors (cm) on {n['episodes']} held-out recorded episodes of all three tasks ({n['frames']} "
                  "frames; `--step heldout`: no noise, held-out phrasings, seed 1: the seed and settings of "
                  "experiments/cpu_scale.py's held-out recording) against the same errors in closed loop: the mean "
                  "over the 90 episodes of eval seed 0 (above) and, for TAR3D, the median episode on eval seeds 0 "
                  f"and {r['confirm']['seed']} (one target pushed off the table puts an episode tens of cm off):", "",
                  "| policy | TAR3D held-out | TAR3D closed loop | median, seed 0 | median, seed "
                  f"{r['confirm']['seed']} | EE3D held-out | EE3D closed loop | DISP held-out | DISP closed loop |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        fmt = lambda x: "—" if x is None else f"{x:.2f}"  # noqa: E731
        for v, g in h.items():
            closed = r.get("all_tasks", {}).get(v, {}).get("all", {})
            other = r["confirm"]["policies"].get(v, {}).get("all", {})
            cells = [fmt(g["TAR3D_cm"]), fmt(closed.get("TAR3D_cm")), fmt(closed.get("TAR3D_cm_median")),
                     fmt(other.get("TAR3D_cm_median"))]
            for m in ("EE3D_cm", "DISP_cm"):
                cells += [fmt(g[m]), fmt(closed.get(m))]
            lines.append(f"| {LABELS[v]} (`{v}`) | " + " | ".join(cells) + " |")
    lines += commands_section(r["steps"], r["missing"])
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    return experiment_main(HistoryConfig, HistoryRun, "python experiments/state_history.py", argv)


if __name__ == "__main__":
    sys.exit(run_command("python experiments/state_history.py", main))
