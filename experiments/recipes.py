"""The demonstration recipes at one budget: reactive expert, + noise injection (DART), + a DAgger round,
and the DART demonstrations seen through the scene's earlier, wide camera view.

    python experiments/recipes.py --out runs/recipes                 # every step, in order
    python experiments/recipes.py --out runs/recipes --step train    # one step
    python experiments/recipes.py --dry-run                          # the commands

Every recipe gets the same budget: ``--episodes`` episodes labelled by the reactive expert and
``--steps`` training steps of batch ``--batch-size`` (ModAttn, small preset, Panda, all three tasks,
the base recipe of experiments/cpu_scale.py: cosine schedule, label-consistent shifts, chunks of 5).
What differs is where the expert's labels come from:

* ``reactive`` — ``--episodes`` demonstrations of the reactive expert (``--noise none``): every
  frame is on the expert's own path;
* ``dart`` — ``--episodes`` demonstrations with noise injection (``--noise dart``): the arm executes
  a perturbed goal, the label is the expert's clean goal for the state the arm is in;
* ``dart_dagger`` — the first ``--episodes`` - ``--dagger-episodes`` of those DART demonstrations
  train ``--steps`` - ``--dagger-steps`` steps; that checkpoint then drives ``--dagger-episodes``
  episodes (``record --policy --beta``) while the expert labels every frame; the two are merged
  (``lerobot-edit-dataset --operation.type=merge``) and training continues from the checkpoint for
  ``--dagger-steps`` steps on those demonstrations and the DAgger episodes (``--dataset.episodes``);
* ``dart_wide`` (only when asked: ``--recipes dart,dart_wide``) — ``dart`` recorded, evaluated and
  held out with ``--camera-view wide``, the camera farther back where the placement region spans 53%
  of the image width (benchmarks/results/camera_framing_wide.md): what the framed default view is worth.

Each recipe's policy plays the same ``--eval-episodes-per-task`` episodes of each task (new
layouts, held-out phrasings, seed ``--eval-seed``) with temporal ensembling, as the shipped policy
does; ``heldout`` gives each policy's module errors on ``--heldout-episodes`` recorded episodes
(no noise, held-out phrasings, seed 1: experiments/cpu_scale.py's held-out recording), the offline
figure that the closed-loop errors are held against.

Steps (``--step``): record, label, train, eval, heldout, report, or all. Each is a real command with
its log in ``<out>/logs/<name>.log`` and its command line, wall time and commit in
``<out>/steps.json``; a step whose result exists is skipped and an interrupted one continues
(``record --resume``, ``lerobot-train --resume``, ``modattn-data eval --resume``). ``train`` of
``dart_dagger`` records and merges its DAgger episodes between its two trainings. The report writes
``recipes.md`` and ``recipes.json`` in ``--results``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.common import (  # noqa: E402
    TASKS,
    TRAIN_ENV,
    StepsRun,
    check_results,
    commands_section,
    dataset_info,
    eval_cmd,
    git_commit,
    experiment_main,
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
from modattn_data.contract import DRIVER_POLICY, SIM_DRIVER, SIM_EPISODE_SUCCESS  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

REPO_ID = "modattn/panda_all"
STEPS = ("record", "label", "train", "eval", "heldout", "report")
RECIPES = ("reactive", "dart", "dart_dagger", "dart_wide")
DEFAULT_RECIPES = ("reactive", "dart", "dart_dagger")
LABELS = {
    "reactive": "reactive expert",
    "dart": "reactive expert + DART noise",
    "dart_dagger": "reactive expert + DART noise + 1 DAgger round",
    "dart_wide": "reactive expert + DART noise, wide camera view",
}
WIDE = "dart_wide"  # the recipe whose recordings and evaluation use `--camera-view wide`
EVAL_EXTRA = ("--n-action-steps", "1", "--temporal-ensemble-coeff", "0.01")


@dataclass
class RecipesConfig:
    """Reactive / + DART / + DAgger at one budget of labelled episodes and training steps (see the module doc)."""

    out: str = str(ROOT / "runs" / "recipes")
    results: str = str(ROOT / "docs" / "results" / "recipes")
    # all, or one of record, label, train, eval, heldout, report.
    step: str = "all"
    dry_run: bool = False
    # Of reactive, dart, dart_dagger, dart_wide (default: the first three).
    recipes: list[str] = field(default_factory=lambda: list(DEFAULT_RECIPES))
    # The budget: episodes labelled by the expert, and training steps, per recipe.
    episodes: int = 200
    steps: int = 3000
    batch_size: int = 32
    num_workers: int = 2
    lr: float = 1e-3
    seed: int = 0
    camera_size: int = 128
    workers: int = 2
    # dart_dagger: of the budget, the episodes its first checkpoint drives and the steps trained on them.
    dagger_episodes: int = 75
    dagger_steps: int = 1000
    dagger_beta: float = 0.3
    dagger_seed: int = 101
    eval_episodes_per_task: int = 30
    eval_seed: int = 0
    heldout_episodes: int = 30
    heldout_seed: int = 1
    device: str = "cpu"

    def validate(self) -> None:
        if self.step not in ("all", *STEPS):
            raise ConfigError(f"--step must be all or one of {', '.join(STEPS)}, got {self.step!r}")
        bad = [r for r in self.recipes if r not in RECIPES]
        if bad or not self.recipes:
            raise ConfigError(f"unknown or no --recipes {bad}; valid: {', '.join(RECIPES)}")
        for name in ("episodes", "steps", "batch_size", "eval_episodes_per_task", "heldout_episodes", "workers",
                     "dagger_episodes", "dagger_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.dagger_episodes >= self.episodes:
            raise ConfigError(f"--dagger-episodes ({self.dagger_episodes}) must be below --episodes ({self.episodes}): "
                              "they are part of its budget, and the first checkpoint needs demonstrations to train on")
        if self.dagger_steps >= self.steps:
            raise ConfigError(f"--dagger-steps ({self.dagger_steps}) must be below --steps ({self.steps}): they are "
                              "part of its budget, after the first checkpoint's training")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise ConfigError(f"--dagger-beta must be in [0, 1], got {self.dagger_beta}")


class RecipesRun(StepsRun):
    def __init__(self, cfg: RecipesConfig):
        cfg.validate()
        super().__init__(cfg)
        data = self.out / "data"
        self.data = {"reactive": data / "reactive", "dart": data / "dart", WIDE: data / WIDE}
        self.labeled = {k: data / f"{k}_labeled" for k in self.data}
        self.dagger = data / "dagger"  # the first dart_dagger checkpoint driving
        self.merged = data / "dart_dagger"
        self.merged_labeled = data / "dart_dagger_labeled"
        self.heldout = data / "heldout"
        self.heldout_labeled = data / "heldout_labeled"
        self.heldout_wide = data / "heldout_wide"  # the same episodes seen by the wide view
        self.heldout_wide_labeled = data / "heldout_wide_labeled"

    def recordings(self) -> list[str]:
        """The recordings the asked recipes need (dart_dagger starts from the DART demonstrations)."""
        return [k for k in self.data if k in self.cfg.recipes or (k == "dart" and "dart_dagger" in self.cfg.recipes)]

    # -- record and label ------------------------------------------------------------------------
    def record_cmd(self, root: Path, episodes: int, seed: int, *extra: str) -> list[str]:
        c = self.cfg
        return [self.mdata, "record", "--robot", "panda", "--task", "all", "--episodes", str(episodes),
                "--root", str(root), "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
                "--workers", str(c.workers), "--seed", str(seed), *extra, "--quiet"]

    def record(self) -> None:
        for k in self.recordings():
            self.resumed_record(f"record_{k}", self.data[k],
                                self.record_cmd(self.data[k], self.cfg.episodes, self.cfg.seed, "--noise",
                                                "none" if k == "reactive" else "dart", *camera_view(k)),
                                self.data[k] / "meta" / "info.json")

    def label(self) -> None:
        for k in self.recordings():
            self.run(f"label_{k}", [self.mdata, "label", "--root", str(self.data[k]), "--out", str(self.labeled[k])],
                     done=self.labeled[k] / "meta" / "info.json")

    # -- train -----------------------------------------------------------------------------------
    def train_cmd(self, name: str, data: Path, steps: int, episodes: list[int] | None = None,
                  start: Path | None = None) -> list[str]:
        """lerobot-train of `name`: from scratch (cpu_scale.py's base recipe), or on from `start`."""
        c = self.cfg
        cmd = [bin_path("lerobot-train")]
        cmd += [f"--policy.path={start}"] if start else [
            "--policy.type=modattn", "--policy.preset=small", f"--policy.image_size={c.camera_size}"]
        cmd += [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={data}", "--dataset.video_backend=pyav",
                f"--policy.device={c.device}", "--policy.push_to_hub=false", tracking_off(),
                "--policy.scheduler=cosine", f"--policy.optimizer_lr={c.lr}", f"--steps={steps}",
                f"--batch_size={c.batch_size}", f"--num_workers={c.num_workers}", f"--save_freq={min(1000, steps)}",
                f"--log_freq={max(1, min(200, steps // 20))}", f"--seed={c.seed}",
                f"--output_dir={self.train_dir(name)}", f"--job_name=recipes_{name}"]
        if not start:
            cmd += ["--policy.curriculum_max_steps=300", "--policy.augment_shift=0.04", "--policy.n_action_steps=5"]
        if episodes is not None:
            cmd.append("--dataset.episodes=[" + ",".join(map(str, episodes)) + "]")
        return cmd

    def train_step(self, name: str, cmd: list[str], steps: int) -> None:
        out_dir = self.train_dir(name)
        done = out_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "config.json"
        self.run(f"train_{name}", resume_train_cmd(out_dir, steps, bin_path("lerobot-train")) or cmd,
                 done=done, env=TRAIN_ENV, full=cmd)

    @property
    def first_episodes(self) -> list[int]:
        """The DART demonstrations dart_dagger trains on: the first ones (episode i depends on (seed, i)
        alone, and the tasks take turns, so these are a recording of that many)."""
        return list(range(self.cfg.episodes - self.cfg.dagger_episodes))

    def train(self) -> None:
        c = self.cfg
        for r in c.recipes:
            if r != "dart_dagger":
                self.train_step(r, self.train_cmd(r, self.labeled[r], c.steps), c.steps)
                continue
            info = dataset_info(self.data["dart"])
            if info is not None and info["total_episodes"] != c.episodes:  # the merge's indices assume it
                raise ConfigError(f"{self.data['dart']} holds {info['total_episodes']} episodes, not --episodes "
                                  f"{c.episodes}: pass --episodes {info['total_episodes']}, or another --out")
            first = c.steps - c.dagger_steps
            self.train_step("dart_dagger_1", self.train_cmd("dart_dagger_1", self.labeled["dart"], first,
                                                            self.first_episodes), first)
            self.resumed_record("record_dagger", self.dagger,
                                self.record_cmd(self.dagger, c.dagger_episodes, c.dagger_seed, "--policy",
                                                str(self.policy_dir("dart_dagger_1")), "--beta", str(c.dagger_beta)),
                                self.dagger / "meta" / "info.json")
            self.run("merge_dagger", merge_cmd(REPO_ID, self.merged, [self.data["dart"], self.dagger]),
                     done=self.merged / "meta" / "info.json")
            self.run("label_dart_dagger", [self.mdata, "label", "--root", str(self.merged), "--out",
                                           str(self.merged_labeled)],
                     done=self.merged_labeled / "meta" / "info.json")
            # merged: the c.episodes DART demonstrations, then the DAgger episodes
            episodes = self.first_episodes + list(range(c.episodes, c.episodes + c.dagger_episodes))
            self.train_step("dart_dagger", self.train_cmd("dart_dagger", self.merged_labeled, c.dagger_steps, episodes,
                                                          start=self.policy_dir("dart_dagger_1")), c.dagger_steps)

    # -- evaluate --------------------------------------------------------------------------------
    def eval_dir(self, recipe: str) -> Path:
        return self.out / "eval" / recipe

    def evaluate(self) -> None:
        c = self.cfg
        for r in c.recipes:
            out = self.eval_dir(r)
            cmd = eval_cmd(self.mdata, self.policy_dir(r), "panda", episodes_per_task=c.eval_episodes_per_task,
                           seed=c.eval_seed, workers=c.workers, device=c.device, out=out,
                           extra=EVAL_EXTRA + camera_view(r))
            self.run(f"eval_{r}", cmd, done=out / "results.json", full=[x for x in cmd if x != "--resume"])

    def heldout_result(self, recipe: str) -> Path:
        return self.out / "heldout" / f"{recipe}.json"

    def heldout_step(self) -> None:
        c = self.cfg
        # the held-out episodes seen by each view the asked recipes use: name -> (recording, labelled, options)
        views = {"heldout": (self.heldout, self.heldout_labeled, ()),
                 "heldout_wide": (self.heldout_wide, self.heldout_wide_labeled, camera_view(WIDE))}
        view_of = {r: "heldout_wide" if r == WIDE else "heldout" for r in c.recipes}
        for name in (v for v in views if v in view_of.values()):
            root, labeled, options = views[name]
            self.run(f"{name}_record", self.record_cmd(root, c.heldout_episodes, c.heldout_seed, "--instructions", "eval",
                                                       *options),
                     done=root / "meta" / "info.json")
            self.run(f"{name}_label", [self.mdata, "label", "--root", str(root), "--out", str(labeled)],
                     done=labeled / "meta" / "info.json")
        for r in c.recipes:
            result = self.heldout_result(r)
            labeled = views[view_of[r]][1]
            self.run(f"heldout_module_errors_{r}",
                     [sys.executable, "-m", "modattn_data.eval.module_errors", "--policy", str(self.policy_dir(r)),
                      "--root", str(labeled), "--repo-id", REPO_ID, "--last-fraction", "1",
                      "--json", str(result)],
                     done=result)

    # -- report ----------------------------------------------------------------------------------
    def training_data(self, recipe: str) -> dict | None:
        """Episodes and frames the recipe's trainings saw (each frame once per epoch), and of them the
        DAgger episodes the policy drove."""
        c = self.cfg
        if recipe != "dart_dagger":
            info = dataset_info(self.labeled[recipe])
            return None if info is None else {"episodes": info["total_episodes"], "frames": info["total_frames"],
                                              "policy_episodes": 0, "policy_frames": 0}
        lengths = lengths_by_episode(self.merged_labeled)
        if lengths is None:
            return None
        first = sum(lengths[i] for i in self.first_episodes)
        dagger = sum(lengths[i] for i in range(c.episodes, c.episodes + c.dagger_episodes))
        return {"episodes": len(self.first_episodes) + c.dagger_episodes, "frames": first + dagger,
                "policy_episodes": c.dagger_episodes, "policy_frames": dagger}

    def collect(self) -> dict:
        c = self.cfg
        expected = {"episodes_per_task": c.eval_episodes_per_task, "seed": c.eval_seed, "instructions": "eval"}
        rows, episodes, missing = {}, {}, []
        for r in c.recipes:
            path = self.eval_dir(r) / "results.json"
            if not path.exists():
                missing.append(shown(str(path)))
                continue
            check_results(path, {**expected, **({"camera_view": "wide"} if r == WIDE else {})}, "recipe comparison")
            results = json.loads(path.read_text())
            rows[r] = {**task_table(results), "data": self.training_data(r)}
            episodes[r] = results["episodes"]
        if not rows:
            raise ConfigError("no evaluation to report; missing: " + ", ".join(missing)
                              + " (run python experiments/recipes.py --step eval)")
        heldout = {}
        for r in c.recipes:
            path = self.heldout_result(r)
            if path.exists():
                heldout[r] = module_errors_cm(path)
            else:
                missing.append(shown(str(path)))
        pairs = {f"{a} vs {b}": paired(episodes[a], episodes[b])
                 for a, b in (("dart", "reactive"), ("dart_dagger", "dart"), ("dart", WIDE))
                 if a in episodes and b in episodes}
        return {
            "written_by": f"python experiments/recipes.py --out {shown(str(self.out))} --step report", "commit": git_commit(), "machine": machine(),
            "budget": {"episodes": c.episodes, "steps": c.steps, "batch_size": c.batch_size, "seed": c.seed,
                       "camera_size": c.camera_size, "dagger_episodes": c.dagger_episodes,
                       "dagger_steps": c.dagger_steps, "dagger_beta": c.dagger_beta},
            "eval": {"episodes_per_task": c.eval_episodes_per_task, "seed": c.eval_seed, "extra": list(EVAL_EXTRA)},
            "recipes": rows, "dagger_round": dagger_round(self.dagger), "heldout_module_errors": heldout, "paired": pairs, "missing": missing,
            "steps": shown_steps(self.log.state, set(self.log.state)),
        }

    def report(self) -> list[Path]:
        result = self.collect()
        results = Path(self.cfg.results)
        results.mkdir(parents=True, exist_ok=True)
        (results / "recipes.json").write_text(json.dumps(result, indent=2) + "\n")
        (results / "recipes.md").write_text(markdown(result))
        return [results / "recipes.json", results / "recipes.md"]

    def execute(self) -> list[Path]:
        todo = STEPS if self.cfg.step == "all" else (self.cfg.step,)
        written: list[Path] = []
        for name in todo:
            if name == "report":
                if not self.cfg.dry_run:
                    written += self.report()
                continue
            {"record": self.record, "label": self.label, "train": self.train, "eval": self.evaluate,
             "heldout": self.heldout_step}[name]()
        return written


def camera_view(recipe: str) -> tuple[str, ...]:
    """The `--camera-view` options of a recipe's recordings and evaluation (none: the default, framed)."""
    return ("--camera-view", "wide") if recipe == WIDE else ()


def lengths_by_episode(root: Path) -> list[int] | None:
    """The length (frames) of each episode of a recording, by episode index."""
    import pandas as pd

    files = sorted((root / "meta" / "episodes").glob("**/*.parquet"))
    if not files:
        return None
    table = pd.concat([pd.read_parquet(f, columns=["episode_index", "length"]) for f in files])
    return [int(n) for n in table.sort_values("episode_index")["length"]]


def dagger_round(root: Path) -> dict | None:
    """What the DAgger round recorded: episodes, frames, in how many the task was done, and the share of
    steps the policy drove (`sim.driver`)."""
    import pandas as pd

    files = sorted((root / "data").glob("**/*.parquet"))
    if not files:
        return None
    t = pd.concat([pd.read_parquet(f, columns=["episode_index", SIM_EPISODE_SUCCESS, SIM_DRIVER]) for f in files])
    return {"episodes": int(t["episode_index"].nunique()), "frames": len(t),
            "done": int(t.groupby("episode_index")[SIM_EPISODE_SUCCESS].max().sum()),
            "policy_steps": float((t[SIM_DRIVER] == DRIVER_POLICY).mean())}


def markdown(r: dict) -> str:
    b, e = r["budget"], r["eval"]
    lines = [
        "# Demonstration recipes at one budget: Panda, small preset",
        "",
        f"Written by `{r['written_by']}` (commit {r['commit']}, {r['machine']}).",
        f"Budget per recipe: {b['episodes']} episodes labelled by the reactive expert (all three tasks in turn, "
        f"{b['camera_size']} px, seed {b['seed']}) and {b['steps']} training steps of batch {b['batch_size']}. "
        f"`dart_dagger` spends {b['dagger_episodes']} of the episodes on one DAgger round (its checkpoint after "
        f"{b['steps'] - b['dagger_steps']} steps drives, `--beta {b['dagger_beta']}`) and its last "
        f"{b['dagger_steps']} steps on the demonstrations and those episodes together.",
        f"Every policy plays the same {e['episodes_per_task']} episodes per task (new layouts, held-out phrasings, "
        f"eval seed {e['seed']}) with temporal ensembling (`{' '.join(e['extra'])}`).",
        "",
        "| recipe | training frames (policy-driven) | pick | push | put-down | all (95% interval) | failures | "
        "TAR3D closed loop (mean / median episode) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, g in r["recipes"].items():
        d = g["data"] or {}
        frames = f"{d.get('frames', '—')} ({d.get('policy_frames', '—')})"
        cells = [f"{g[t]['successes']}/{g[t]['episodes']}" for t in TASKS]
        a = g["all"]
        lo, hi = a["success_ci95"]
        fails: dict = {}
        for t in TASKS:
            for k, n in g[t]["failures"].items():
                fails[k] = fails.get(k, 0) + n
        fail = ", ".join(f"{k} {n}" for k, n in fails.items() if n) or "none"
        tar = "—" if a["TAR3D_cm"] is None else f"{a['TAR3D_cm']:.2f} / {a['TAR3D_cm_median']:.2f} cm"
        lines.append(f"| {LABELS[name]} (`{name}`) | {frames} | " + " | ".join(cells)
                     + f" | {a['successes']}/{a['episodes']} ({100 * a['success_rate']:.1f}%, {100 * lo:.1f}–{100 * hi:.1f}%)"
                     f" | {fail} | {tar} |")
    if r.get("dagger_round"):
        d = r["dagger_round"]
        lines += ["", f"The DAgger round of `dart_dagger`: {d['episodes']} episodes, {d['frames']} frames, the policy "
                  f"driving {100 * d['policy_steps']:.0f}% of the steps; the task was done in {d['done']} of them "
                  "(every episode is kept: the expert's labels on the states the policy reaches are the point)."]
    if r["paired"]:
        lines += ["", "Episode by episode (the same layouts and sentences):", ""]
        for name, p in r["paired"].items():
            a, b2 = name.split(" vs ")
            lines.append(f"* `{a}` vs `{b2}`: won by both {p['both']}, only by `{a}` {p['only_first']}, "
                         f"only by `{b2}` {p['only_second']}, by neither {p['neither']}")
    if r["heldout_module_errors"]:
        h = r["heldout_module_errors"]
        n = next(iter(h.values()))
        lines += ["", f"Module errors (cm) on {n['episodes']} held-out recorded episodes ({n['frames']} frames; no noise, "
                  "held-out phrasings, seed 1) against the closed-loop mean above:", "",
                  "| recipe | TAR3D held-out | TAR3D closed loop | EE3D held-out | EE3D closed loop | DISP held-out | "
                  "DISP closed loop |", "| --- | --- | --- | --- | --- | --- | --- |"]
        fmt = lambda x: "—" if x is None else f"{x:.2f}"  # noqa: E731
        for name, g in h.items():
            closed = r["recipes"].get(name, {}).get("all", {})
            cells = []
            for m in ("TAR3D_cm", "EE3D_cm", "DISP_cm"):
                cells += [fmt(g[m]), fmt(closed.get(m))]
            lines.append(f"| {LABELS[name]} (`{name}`) | " + " | ".join(cells) + " |")
    lines += commands_section(r["steps"], r["missing"])
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    return experiment_main(RecipesConfig, RecipesRun, "python experiments/recipes.py", argv)


if __name__ == "__main__":
    sys.exit(run_command("python experiments/recipes.py", main))
