"""The paper's comparison table at our scale: BC-Z, ModAttn and ModAttn's two ablations, trained and
evaluated on the same labelled dataset, each with several training seeds.

    python experiments/compare.py --out runs/compare                                # every step, cpu scale (records its data)
    python experiments/compare.py --data runs/X/data/panda_all_labeled              # on an existing labelled recording
    python experiments/compare.py --data D_labeled --dry-run                        # print the commands
    python experiments/compare.py --step train --variants bcz modattn --seeds 0     # one step, a subset
    python experiments/compare.py --scale paper --out runs/compare_paper            # GPU, records its own data

Variants (``--variants``, default all four), each a `lerobot-train` of the same recipe:

* ``bcz``           — ``--policy.type=bcz``: the BC-Z baseline (modattn_train/configuration_bcz.py);
* ``modattn``       — ``--policy.type=modattn``: supervised attention and hierarchical modularity;
* ``no_attention``  — ModAttn with ``--policy.supervised_attention=false``;
* ``no_modularity`` — ModAttn with ``--policy.hierarchical=false``.

The recipe is experiments/cpu_scale.py's: the scale's preset (``small`` / ``paper``) at
``--policy.image_size`` = the camera size, cosine schedule from lr ``--lr``, images shifted at random
by up to ``--augment-shift`` of their side, ``--n-action-steps`` actions of each chunk played per
prediction, ``--policy.curriculum_max_steps`` for the ModAttn variants (BC-Z has no curriculum),
``--batch-size``, ``--num-workers`` data workers, one torch thread (``OMP_NUM_THREADS=1``).

Steps (``--step``: data, train, eval, report or all), each a real command whose output goes to
``<out>/logs/<step>.log`` and whose command line, wall time and commit go to ``<out>/steps.json``:

* data   — ``--data PATH``: an existing labelled dataset (its robot, camera size and render setting
           are read from it); without it ``modattn-data record --noise dart`` (``--episodes``
           demonstrations, train phrasings) and ``modattn-data label`` into ``<out>/data``;
* train  — per (variant, seed): ``<out>/train/<variant>/seed_<seed>``, ``--seed`` the training seed;
* eval   — per (variant, seed): ``modattn-data eval`` of the checkpoint of the last step,
           ``--eval-episodes-per-task`` per task, held-out phrasings, ``--seed`` = the training seed
           (so for one seed every variant plays the same layouts and sentences, and the seeds play
           different ones), ``--eval-workers`` processes, into ``<out>/eval/<variant>/seed_<seed>``;
* report — ``comparison.md`` and ``comparison.json`` in ``--results`` (default docs/results): a row
           per variant with pick / push / put down / overall success (mean ± standard deviation over
           the seeds and the Wilson 95% interval of all seeds' episodes pooled) and TAR3D / EE3D /
           DISP in cm (n/a for BC-Z, which has no modules); the paper's rows, read from the paper's
           LaTeX source (``--paper``), in a separate group; the ModAttn variant's overall success
           next to the 60% target; per-seed figures, failure categories, the commands, commit and
           machine. Written only from results files that exist (otherwise: an error naming the
           missing files and the commands that make them).

With ``all`` the steps run seed by seed (train and evaluate every variant for the first seed, then
the next), so an interrupted run has whole seeds to report. A step whose result exists is skipped;
`record --resume`, `lerobot-train --config_path=…/train_config.json --resume=true` and
`modattn-data eval --resume` continue an interrupted one.

Scales (every number can be overridden by its option):

=================== ========================== =====================================
                    ``--scale cpu`` (default)  ``--scale paper``
=================== ========================== =====================================
presets             small                      paper
camera / image size 128 px                     224 px
seeds               0, 1                       0, 1, 2
training steps      4000 (batch 32)            30000 (batch 32)
data workers        2                          8
curriculum stage    300 steps at most          1000 steps at most
recording           400 DART episodes          1600 DART episodes
evaluation          30 episodes per task       50 episodes per task
device              cpu                        cuda
=================== ========================== =====================================

Time at cpu scale, measured by `python experiments/compare.py --out runs/compare` on 2 otherwise
idle CPU cores (its steps.json): recording and labelling 400 DART episodes 24 min (1404 s + 20 s,
2 workers); a 4000-step training 20 min for BC-Z (1196 s) and 22 min for ModAttn (1309 s); an
evaluation of 90 episodes about 8 min with 2 workers (487 s for BC-Z, 455 s for ModAttn, policies
that fail most episodes, which run to the step cap). One seed of the four variants is about 2 hours,
the default two seeds 4.2 hours with the recording (the sum of its steps.json's wall times). Beside other work the same steps took up
to twice as long (experiments/cpu_scale.py's run: the recording 43 min, a ModAttn training 32 min).
The paper scale's time has not been measured.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import shlex
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))

from experiments.common import (  # noqa: E402
    MODULES, TASKS, TRAIN_ENV, ScaledConfig, StepLog, check_at_least, check_results, dataset_info, eval_cmd, git_commit,
    machine, resume_train_cmd, shown, shown_steps, tracking_off,
)
from modattn_data.cli import echo, run_command  # noqa: E402
from modattn_data.config import parse_config  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

logger = logging.getLogger("modattn.experiments.compare")

STEPS = ("data", "train", "eval", "report")
TASK_TITLES = {"pick": "pick", "push": "push", "putdown": "put down"}
REPO_ID = "modattn/panda_all"
PAPER_TEX = ROOT.parent / "shared" / "paper" / "modattn-corl2022.tex"
PAPER_LABEL = "tab:simulation"
TARGET_OVERALL, TARGET_TASK = 0.60, 0.40


@dataclass(frozen=True)
class Variant:
    title: str
    policy_type: str
    flags: tuple[str, ...] = ()
    # the paper's name for it in its table (the first cell of the row)
    paper_row: str = ""


VARIANTS: dict[str, Variant] = {
    "bcz": Variant("BC-Z", "bcz", (), "BC-Z"),
    "modattn": Variant("ModAttn", "modattn", (), "Ours (UR5 sim)"),
    "no_attention": Variant("ModAttn w/o supervised attention", "modattn", ("--policy.supervised_attention=false",),
                            "Ours w/o Sup. Attn."),
    "no_modularity": Variant("ModAttn w/o hierarchical modularity", "modattn", ("--policy.hierarchical=false",),
                             "Ours w/o Hier. Mod."),
}

SCALES: dict[str, dict] = {
    "cpu": {"preset": "small", "camera_size": 128, "seeds": [0, 1], "steps": 4000, "batch_size": 32, "num_workers": 2,
            "curriculum_max_steps": 300, "save_freq": 1000, "episodes": 400, "eval_episodes_per_task": 30,
            "device": "cpu"},
    "paper": {"preset": "paper", "camera_size": 224, "seeds": [0, 1, 2], "steps": 30000, "batch_size": 32,
              "num_workers": 8, "curriculum_max_steps": 1000, "save_freq": 5000, "episodes": 1600,
              "eval_episodes_per_task": 50, "device": "cuda"},
}


@dataclass
class CompareConfig(ScaledConfig):
    """Train and evaluate BC-Z, ModAttn and its ablations on one dataset; see the module docstring.
    The report goes to --results (comparison.md, comparison.json); --step: all, data, train, eval or
    report. --episodes: the recording made without --data; --camera-size and --robot: with --data,
    the dataset's."""

    out: str = "runs/compare"
    # An existing labelled dataset (e.g. runs/cpu_scale/data/panda_all_labeled); empty: record and
    # label one into <out>/data.
    data: str = ""
    repo_id: str = REPO_ID
    # A subset of bcz, modattn, no_attention, no_modularity (default: all four).
    variants: list[str] | None = None
    # Training seeds (default: the scale's); seed S is also the evaluation's --seed.
    seeds: list[int] | None = None
    # The robot (with --data: the dataset's; else panda).
    robot: str | None = None
    # Seed of the recording made without --data.
    data_seed: int = 0
    # The paper's LaTeX source, whose comparison table the report quotes.
    paper: str = str(PAPER_TEX)

    def resolve(self) -> CompareConfig:
        """A copy with every option checked and every None filled (from the scale or the dataset)."""
        self.check_scale_and_step(STEPS, SCALES)
        variants = list(VARIANTS) if self.variants is None else list(self.variants)
        unknown = [v for v in variants if v not in VARIANTS]
        if unknown:
            raise ConfigError(f"unknown variant{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                              f"valid variants: {', '.join(VARIANTS)}")
        if not variants:
            raise ConfigError(f"--variants needs at least one variant; valid variants: {', '.join(VARIANTS)}")
        if len(set(variants)) != len(variants):
            raise ConfigError(f"--variants names a variant twice: {' '.join(variants)}")
        scale = SCALES[self.scale]
        seeds = list(scale["seeds"] if self.seeds is None else self.seeds)
        if not seeds:
            raise ConfigError("--seeds needs at least one training seed (e.g. --seeds 0 1)")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"--seeds names a seed twice: {' '.join(map(str, seeds))}")
        if any(s < 0 for s in seeds):
            raise ConfigError(f"--seeds must be >= 0, got {' '.join(map(str, seeds))}")
        if len(seeds) < 2:
            logger.warning("one training seed: the report has no spread over seeds (the comparison wants >= 2)")
        filled = {k: scale[k] if getattr(self, k) is None else getattr(self, k)
                  for k in ("steps", "batch_size", "num_workers", "save_freq", "curriculum_max_steps",
                            "episodes", "eval_episodes_per_task", "device")}
        check_at_least({k: filled[k] for k in ("steps", "batch_size", "save_freq", "curriculum_max_steps", "episodes",
                                               "eval_episodes_per_task")}, 1)
        check_at_least({"num_workers": filled["num_workers"]}, 0)
        check_at_least({k: getattr(self, k) for k in ("max_steps", "workers", "eval_workers")}, 1)
        if not self.lr > 0:
            raise ConfigError(f"--lr must be > 0, got {self.lr}")
        if self.data:
            if self.episodes is not None:
                raise ConfigError("--episodes sets the size of the recording made without --data; leave it out with --data")
            robot, camera_size = self._dataset_settings()
            if camera_size != scale["camera_size"]:
                logger.warning("the dataset's images are %d px; --scale %s trains at %d px", camera_size, self.scale,
                               scale["camera_size"])
        else:
            robot, camera_size = self.robot or "panda", self.camera_size or scale["camera_size"]
        return dataclasses.replace(self, variants=variants, seeds=seeds, robot=robot, camera_size=camera_size, **filled)

    def _dataset_settings(self) -> tuple[str, int]:
        info = dataset_info(Path(self.data))
        if info is None:
            raise ConfigError(f"--data {self.data}: not a LeRobot dataset (no meta/info.json); record and label one "
                              "with `modattn-data record` and `modattn-data label`, or leave --data out")
        features = info.get("features", {})
        if "label.valid" not in features:
            raise ConfigError(f"--data {self.data} is not labelled (no label.valid feature): "
                              f"run `modattn-data label --root {self.data}` and pass its output (…_labeled)")
        images = [k for k in features if k.startswith("observation.images.")]
        if not images:
            raise ConfigError(f"--data {self.data} has no camera (no observation.images.* feature)")
        size = int(features[images[0]]["shape"][0])
        robot = info.get("robot_type") or "panda"
        if self.camera_size is not None and self.camera_size != size:
            raise ConfigError(f"--camera-size {self.camera_size} differs from the dataset's {size} px ({images[0]}); "
                              "leave --camera-size out with --data")
        if self.robot is not None and self.robot != robot:
            raise ConfigError(f"--robot {self.robot} differs from the dataset's robot {robot}; leave --robot out with --data")
        return robot, size


def render_samples(info: dict | None) -> int:
    """The anti-aliasing the dataset was rendered with (what its policies are evaluated with)."""
    from modattn_data.contract import feature_meta

    rec = feature_meta((info or {}).get("features", {}), "recording") or {}
    return int((rec.get("render") or {}).get("samples", 0))


class Comparison:
    """The paths and commands of a comparison run (nothing is written until `run` is called)."""

    def __init__(self, cfg: CompareConfig, argv: list[str] | None = None):
        self.cfg = cfg  # resolved
        self.argv = list(argv) if argv is not None else None
        self.out = Path(cfg.out).resolve()
        self.mdata = bin_path("modattn-data")
        self.raw = self.out / "data" / f"{cfg.robot}_all"
        self.labeled = Path(cfg.data).resolve() if cfg.data else self.out / "data" / f"{cfg.robot}_all_labeled"
        self.log = StepLog(self.out)

    @property
    def state(self) -> dict:
        """steps.json: what each step ran."""
        return self.log.state

    # -- paths --------------------------------------------------------------------------------------
    def train_dir(self, variant: str, seed: int) -> Path:
        return self.out / "train" / variant / f"seed_{seed}"

    def checkpoint(self, variant: str, seed: int) -> Path:
        return self.train_dir(variant, seed) / "checkpoints" / f"{self.cfg.steps:06d}" / "pretrained_model"

    def eval_dir(self, variant: str, seed: int) -> Path:
        return self.out / "eval" / variant / f"seed_{seed}"

    def results_file(self, variant: str, seed: int) -> Path:
        return self.eval_dir(variant, seed) / "results.json"

    @staticmethod
    def name(kind: str, variant: str, seed: int) -> str:
        return f"{kind}_{variant}_seed{seed}"

    # -- commands -----------------------------------------------------------------------------------
    def record_cmd(self) -> list[str]:
        c = self.cfg
        cmd = [self.mdata, "record", "--robot", c.robot, "--task", "all", "--episodes", str(c.episodes),
               "--root", str(self.raw), "--repo-id", c.repo_id, "--camera-size", str(c.camera_size),
               "--workers", str(c.workers), "--seed", str(c.data_seed), "--noise", c.noise, "--quiet"]
        if self.raw.exists() or Path(str(self.raw) + ".shards").exists():
            cmd.append("--resume")
        return cmd

    def label_cmd(self) -> list[str]:
        return [self.mdata, "label", "--root", str(self.raw), "--out", str(self.labeled)]

    def train_cmd(self, variant: str, seed: int) -> list[str]:
        """The full lerobot-train command of (variant, seed)."""
        c, v = self.cfg, VARIANTS[variant]
        out_dir = self.train_dir(variant, seed)
        preset = SCALES[c.scale]["preset"]
        cmd = [bin_path("lerobot-train"), f"--policy.type={v.policy_type}", f"--policy.preset={preset}",
               f"--policy.image_size={c.camera_size}", *v.flags,
               f"--dataset.repo_id={c.repo_id}", f"--dataset.root={self.labeled}", "--dataset.video_backend=pyav",
               f"--policy.device={c.device}", "--policy.push_to_hub=false", tracking_off(),
               "--policy.scheduler=cosine", f"--policy.optimizer_lr={c.lr}",
               f"--policy.augment_shift={c.augment_shift}", f"--policy.n_action_steps={c.n_action_steps}",
               f"--steps={c.steps}", f"--batch_size={c.batch_size}", f"--num_workers={c.num_workers}",
               f"--save_freq={min(c.save_freq, c.steps)}", f"--log_freq={max(1, min(200, c.steps // 20))}",
               f"--seed={seed}", f"--output_dir={out_dir}", f"--job_name=compare_{variant}_seed{seed}"]
        if v.policy_type == "modattn":
            cmd.append(f"--policy.curriculum_max_steps={c.curriculum_max_steps}")
        return cmd

    def resume_cmd(self, variant: str, seed: int) -> list[str] | None:
        """lerobot-train --resume when the training's output folder holds a checkpoint, else None."""
        return resume_train_cmd(self.train_dir(variant, seed), self.cfg.steps, bin_path("lerobot-train"))

    def eval_cmd(self, variant: str, seed: int) -> list[str]:
        c = self.cfg
        return eval_cmd(self.mdata, self.checkpoint(variant, seed), c.robot, episodes_per_task=c.eval_episodes_per_task,
                        seed=seed, workers=c.eval_workers, device=c.device, out=self.eval_dir(variant, seed),
                        max_steps=c.max_steps,
                        extra=("--render-samples", str(render_samples(dataset_info(self.labeled)))))

    def plan(self, step: str) -> list[tuple[str, str, list[str], Path, dict | None]]:
        """(step kind, name, command, result path, env) of every command `step` runs, in order."""
        c = self.cfg
        out: list[tuple[str, str, list[str], Path, dict | None]] = []
        if step in ("all", "data") and not c.data:
            out.append(("data", "record", self.record_cmd(), self.raw / "meta" / "info.json", None))
            out.append(("data", "label", self.label_cmd(), self.labeled / "meta" / "info.json", None))
        for seed in c.seeds:
            for variant in c.variants:
                if step in ("all", "train"):
                    cmd = self.resume_cmd(variant, seed) or self.train_cmd(variant, seed)
                    out.append(("train", self.name("train", variant, seed), cmd,
                                self.checkpoint(variant, seed) / "config.json", TRAIN_ENV))
                if step in ("all", "eval"):
                    out.append(("eval", self.name("eval", variant, seed), self.eval_cmd(variant, seed),
                                self.results_file(variant, seed), None))
        return out

    # -- running ------------------------------------------------------------------------------------
    def dry_run(self) -> list[str]:
        lines = []
        for _, name, cmd, done, env in self.plan(self.cfg.step):
            prefix = " ".join(f"{k}={v}" for k, v in (env or {}).items())
            lines.append(f"{name}{' (done, skipped)' if done.exists() else ''}: {prefix + ' ' if prefix else ''}"
                         f"{shlex.join(cmd)}")
        if self.cfg.step in ("all", "report"):
            lines.append(f"report: writes {Path(self.cfg.results) / 'comparison.md'} and comparison.json")
        return lines

    def run(self) -> list[Path]:
        """Run the steps of cfg.step; the report's files when it wrote them."""
        c = self.cfg
        if c.data and c.step in ("all", "data"):
            logger.info("[data] using the labelled dataset %s", self.labeled)
        for kind, name, _, done, env in self.plan(c.step):
            if kind == "train" and not (self.labeled / "meta" / "info.json").exists():
                raise ConfigError(f"no labelled dataset at {self.labeled}: run --step data first")
            if kind == "eval":
                variant, seed = self._parse_name(name)
                if not done.exists() and not (self.checkpoint(variant, seed) / "config.json").exists():
                    raise ConfigError(f"no checkpoint at {self.checkpoint(variant, seed)}: run --step train first")
                if done.exists():
                    check_results(done, self.expected(seed), "comparison")
            # the command is recomputed now: an earlier step may have made what it resumes from
            cmd = self._command(kind, name)
            full = self.train_cmd(*self._parse_name(name)) if kind == "train" else [a for a in cmd if a != "--resume"]
            self.log.run(name, cmd, done, env, full)
        if c.step in ("all", "report"):
            md, js = write_report(self, Path(c.results))
            return [md, js]
        return []

    def _command(self, kind: str, name: str) -> list[str]:
        if kind == "data":
            return self.record_cmd() if name == "record" else self.label_cmd()
        variant, seed = self._parse_name(name)
        if kind == "train":
            return self.resume_cmd(variant, seed) or self.train_cmd(variant, seed)
        return self.eval_cmd(variant, seed)

    def _parse_name(self, name: str) -> tuple[str, int]:
        kind, rest = name.split("_", 1)
        variant, seed = rest.rsplit("_seed", 1)
        return variant, int(seed)

    def expected(self, seed: int) -> dict:
        """What a results.json of this comparison's evaluation with `seed` says about itself."""
        return {"seed": seed, "episodes_per_task": self.cfg.eval_episodes_per_task, "max_steps": self.cfg.max_steps,
                "instructions": "eval"}


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def spread(values: list[float]) -> dict:
    """mean, std (sample standard deviation; None for one value), min, max and the values."""
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else None,
            "min": min(values), "max": max(values), "values": list(values)}


def summarise_variant(summaries: dict[int, dict]) -> dict:
    """Success per task and overall, module errors, failures: per seed, over seeds and pooled."""
    from modattn_data.eval.stats import wilson_interval

    success = {}
    for key in (*TASKS, "overall"):
        groups = {s: (sm if key == "overall" else sm["tasks"][key]) for s, sm in summaries.items()}
        k = sum(g["successes"] for g in groups.values())
        n = sum(g["episodes"] for g in groups.values())
        lo, hi = wilson_interval(k, n)
        success[key] = {**spread([g["success_rate"] for g in groups.values()]),
                        "pooled": {"successes": k, "episodes": n, "success_rate": k / n, "ci95": [lo, hi]}}
    modules = {}
    for m in MODULES:
        values = [sm.get(m) for sm in summaries.values()]
        modules[m] = None if any(v is None for v in values) else spread(values)
    failures: dict[str, int] = {}
    for sm in summaries.values():
        for cat, count in sm["failures"].items():
            failures[cat] = failures.get(cat, 0) + count
    per_seed = {str(s): {"results": None, **{t: {k: sm["tasks"][t][k] for k in ("successes", "episodes", "success_rate")}
                                             for t in TASKS},
                         "overall": {k: sm[k] for k in ("successes", "episodes", "success_rate")},
                         **{m: sm.get(m) for m in (*MODULES, "LANG_acc")}, "seconds": sm.get("seconds")}
                for s, sm in summaries.items()}
    return {"success": success, "modules": modules, "failures": failures, "per_seed": per_seed}


_NUM = re.compile(r"^(-?\d+(?:\.\d+)?)\s*\\pm\s*(\d+(?:\.\d+)?)$")


def paper_table(path: Path) -> dict | None:
    """The rows of the paper's comparison table (``tab:simulation``) from its LaTeX source:
    {"caption", "source", "rows": [{"name", "variant", "pick", "push", "putdown", "overall", "TAR3D_cm",
    "EE3D_cm", "DISP_cm"}]}, each value {"mean", "pm"} (mean ± spread) as printed (success in %) or None where the
    table has "-". None when the file does not exist."""
    if not path.is_file():
        return None
    text = path.read_text()
    at = text.find(f"\\label{{{PAPER_LABEL}}}")
    start = text.rfind("\\begin{table}", 0, at) if at >= 0 else -1
    end = text.find("\\end{table}", at) if at >= 0 else -1
    body = text[start:end] if start >= 0 and end >= 0 else ""
    if "\\midrule" not in body or "\\bottomrule" not in body:
        raise ConfigError(f"--paper {path}: no table labelled {PAPER_LABEL} with \\midrule ... \\bottomrule rows")
    caption = re.search(r"\\caption\{([^}]*)\}", body)
    by_row = {v.paper_row: k for k, v in VARIANTS.items()}
    rows = []
    for line in body.split("\\midrule", 1)[1].split("\\bottomrule", 1)[0].split("\\\\"):
        cells = [c.strip() for c in line.split("&")]
        if len(cells) != 8:
            continue
        name = re.sub(r"\s*~?\\cite\{[^}]*\}", "", cells[0]).strip()
        values = []
        for cell in cells[1:]:
            plain = re.sub(r"\\boldsymbol|[{}$]", "", cell).strip()
            match = _NUM.match(plain)
            if match is None and plain != "-":
                raise ConfigError(f"--paper {path}: cannot read the cell {cell!r} of the row {name!r}")
            values.append({"mean": float(match[1]), "pm": float(match[2])} if match else None)
        keys = (*TASKS, "overall", *MODULES)
        rows.append({"name": name, "variant": by_row.get(name), **dict(zip(keys, values, strict=True))})
    if not rows:
        raise ConfigError(f"--paper {path}: the table labelled {PAPER_LABEL} has no row of 8 cells")
    return {"caption": caption[1].strip() if caption else None, "source": str(path), "label": PAPER_LABEL, "rows": rows}


def collect(cmp: Comparison) -> dict:
    """Every figure of the comparison, from the results files; ConfigError when one is missing."""
    c = cmp.cfg
    missing = []
    for seed in c.seeds:
        for variant in c.variants:
            path = cmp.results_file(variant, seed)
            if path.exists():
                continue
            line = f"  {path}\n    made by: {shown(shlex.join(cmp.eval_cmd(variant, seed)))}"
            ckpt = cmp.checkpoint(variant, seed)
            if not (ckpt / "config.json").exists():
                line += (f"\n    which needs the checkpoint {ckpt}, made by: "
                         f"{' '.join(f'{k}={v}' for k, v in TRAIN_ENV.items())} {shown(shlex.join(cmp.train_cmd(variant, seed)))}")
            missing.append(line)
    if missing:
        raise ConfigError(f"cannot write the report: {len(missing)} results file{'s are' if len(missing) > 1 else ' is'} "
                          "missing:\n" + "\n".join(missing)
                          + f"\n(`python experiments/compare.py --out {shown(str(cmp.out))} --step all` with this run's "
                            "options runs what is missing)")
    variants = {}
    for variant in c.variants:
        summaries = {seed: check_results(cmp.results_file(variant, seed), cmp.expected(seed), "comparison")
                     for seed in c.seeds}
        v = VARIANTS[variant]
        row = {"title": v.title, "policy_type": v.policy_type, "flags": list(v.flags), **summarise_variant(summaries)}
        for seed in c.seeds:
            row["per_seed"][str(seed)]["results"] = str(cmp.results_file(variant, seed))
            row["per_seed"][str(seed)]["checkpoint"] = str(cmp.checkpoint(variant, seed))
        variants[variant] = row
    info = dataset_info(cmp.labeled) or {}
    wanted = {"record", "label"} | {cmp.name(kind, v, s) for kind in ("train", "eval") for v in c.variants for s in c.seeds}
    steps = shown_steps(cmp.state, wanted)
    resolved = {k: v for k, v in dataclasses.asdict(c).items() if k not in ("dry_run", "step", "results")}
    return {
        "config": resolved,
        "invocation": (f"python experiments/compare.py {shlex.join(cmp.argv)}" if cmp.argv is not None
                       else f"python experiments/compare.py --scale {c.scale} --out {shown(str(cmp.out))}"),
        "commit": git_commit(),
        "machine": machine(),
        "dataset": {"root": str(cmp.labeled), "recorded_here": not c.data, "episodes": info.get("total_episodes"),
                    "frames": info.get("total_frames"), "robot": c.robot, "camera_size": c.camera_size,
                    "render_samples": render_samples(info)},
        "training": {"preset": SCALES[c.scale]["preset"], "steps": c.steps, "batch_size": c.batch_size,
                     "lr": c.lr, "scheduler": "cosine", "augment_shift": c.augment_shift,
                     "n_action_steps": c.n_action_steps, "curriculum_max_steps": c.curriculum_max_steps,
                     "num_workers": c.num_workers, "device": c.device, "seeds": c.seeds},
        "evaluation": {"episodes_per_task": c.eval_episodes_per_task, "max_steps": c.max_steps,
                       "instructions": "eval", "seed": "the training seed", "workers": c.eval_workers},
        "variants": variants,
        "target": target_check(variants),
        "paper": paper_table(Path(c.paper)),
        "paper_file": c.paper,
        "steps": steps,
    }


def target_check(variants: dict) -> dict | None:
    """The modattn variant's mean success against the targets (overall >= 60%, each task >= 40%)."""
    row = variants.get("modattn")
    if row is None:
        return None
    s = row["success"]
    overall = s["overall"]["mean"]
    tasks = {t: s[t]["mean"] for t in TASKS}
    return {"overall": overall, "overall_ci95": s["overall"]["pooled"]["ci95"], "overall_target": TARGET_OVERALL,
            "overall_met": overall >= TARGET_OVERALL,
            "tasks": tasks, "task_target": TARGET_TASK, "tasks_met": all(v >= TARGET_TASK for v in tasks.values())}


def _where(path: str) -> str:
    """A path as seen from the repository (relative when it is in it or next to it)."""
    p = Path(path).resolve()
    return os.path.relpath(p, ROOT) if p.is_relative_to(ROOT.parent) else str(p)


def _n(count: int | None, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def _success_cell(g: dict) -> str:
    lo, hi = g["pooled"]["ci95"]
    std = "" if g["std"] is None else f" ± {100 * g['std']:.1f}"
    return f"{_pct(g['mean'])}{std} [{_pct(lo)}–{_pct(hi)}]"


def _module_cell(g: dict | None) -> str:
    if g is None:
        return "n/a"
    return f"{g['mean']:.2f}" + ("" if g["std"] is None else f" ± {g['std']:.2f}")


def _paper_cell(g: dict | None, digits: int) -> str:
    return "n/a" if g is None else f"{g['mean']:.{digits}f} ± {g['pm']:.{digits}f}"


def write_report(cmp: Comparison, results_dir: Path) -> tuple[Path, Path]:
    data = collect(cmp)
    results_dir.mkdir(parents=True, exist_ok=True)
    js = results_dir / "comparison.json"
    js.write_text(json.dumps(data, indent=2) + "\n")
    c, ds, tr = cmp.cfg, data["dataset"], data["training"]
    seeds = ", ".join(map(str, c.seeds))
    origin = "recorded and labelled by this run" if ds["recorded_here"] else "an existing labelled dataset"
    lines = [
        "# BC-Z, ModAttn and its ablations on one dataset",
        "",
        f"Written by `{data['invocation']}` (commit {data['commit']}, {data['machine']}).",
        "",
        f"Dataset: `{_where(str(cmp.labeled))}` ({origin}: "
        f"{_n(ds['episodes'], 'episode')}, {ds['frames']} frames, robot {ds['robot']}, {ds['camera_size']} px). "
        f"Training, the same for every variant: {tr['preset']} preset at {ds['camera_size']} px, {tr['steps']} steps of "
        f"batch {tr['batch_size']}, cosine schedule from lr {tr['lr']}, `--policy.augment_shift={tr['augment_shift']}`, "
        f"`--policy.n_action_steps={tr['n_action_steps']}` (ModAttn variants: `--policy.curriculum_max_steps="
        f"{tr['curriculum_max_steps']}`), device {tr['device']}; training seeds {seeds}. Evaluation: "
        f"`modattn-data eval`, {_n(c.eval_episodes_per_task, 'episode')} per task per seed"
        + (f" of at most {c.max_steps} control steps" if c.max_steps is not None else "")
        + ", new layouts, held-out phrasings, `--seed` = the training seed.",
        "",
        "## Success (%) and module errors in closed loop (cm)",
        "",
        "| model | pick | push | put down | overall | TAR3D | EE3D | DISP |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| **ours** ({len(c.seeds)} training seed{'s' if len(c.seeds) > 1 else ''} each) | | | | | | | |",
    ]
    for variant, row in data["variants"].items():
        s, m = row["success"], row["modules"]
        lines.append(f"| {row['title']} (`{variant}`) | " + " | ".join(_success_cell(s[k]) for k in (*TASKS, "overall"))
                     + " | " + " | ".join(_module_cell(m[k]) for k in MODULES) + " |")
    paper = data["paper"]
    if paper:
        lines.append("| **the paper** (Zhou et al., CoRL 2022; UR5 in simulation, 1600 training demonstrations) | | | | | | | |")
        for r in paper["rows"]:
            lines.append(f"| {r['name']} | " + " | ".join(_paper_cell(r[k], 1) for k in (*TASKS, "overall"))
                         + " | " + " | ".join(_paper_cell(r[k], 2) for k in MODULES) + " |")
    lines += [
        "",
        "Ours: mean ± standard deviation over the training seeds of each seed's success rate (sample standard "
        "deviation; none with one seed); in brackets the Wilson 95% interval of all seeds' episodes pooled. Module "
        "errors: each evaluation's mean over its rollout steps against the simulator's truth, then mean ± standard "
        "deviation over the seeds; n/a for BC-Z, which has no modules.",
    ]
    if paper:
        lines.append(f"The paper's rows are its table \"{paper['caption']}\" (`{paper['label']}` in `{_where(paper['source'])}`), "
                     "mean ± spread as printed there; it trains and tests each method three times.")
    else:
        lines.append(f"The paper's rows are not included: no file at `{data['paper_file']}` (`--paper PATH`).")
    t = data["target"]
    lines.append("")
    if t is None:
        lines.append("The `modattn` variant was not part of this run: no comparison with the 60% target.")
    else:
        lines.append(f"**Target:** ModAttn (`modattn`) overall success {_pct(t['overall'])}% (mean over {len(c.seeds)} "
                     f"seed{'s' if len(c.seeds) > 1 else ''}; pooled 95% interval {_pct(t['overall_ci95'][0])}–"
                     f"{_pct(t['overall_ci95'][1])}%) against the target of {_pct(t['overall_target'])}%: "
                     f"**{'met' if t['overall_met'] else 'not met'}**; per task "
                     + ", ".join(f"{TASK_TITLES[k]} {_pct(v)}%" for k, v in t["tasks"].items())
                     + f" against {_pct(t['task_target'])}% each: **{'met' if t['tasks_met'] else 'not met'}**.")
    lines += ["", "## Per seed", "", "| model | seed | pick | push | put down | overall | TAR3D | EE3D | DISP |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    cm = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    for variant, row in data["variants"].items():
        for seed, g in row["per_seed"].items():
            lines.append(f"| `{variant}` | {seed} | " + " | ".join(
                f"{g[k]['successes']}/{g[k]['episodes']} ({_pct(g[k]['success_rate'])})" for k in (*TASKS, "overall"))
                + " | " + " | ".join(cm(g[k]) for k in MODULES) + " |")
    cats = list(next(iter(data["variants"].values()))["failures"])
    lines += ["", "## Failure categories (all seeds' episodes)", "",
              "| model | " + " | ".join(cats) + " |", "| --- | " + " | ".join("---" for _ in cats) + " |"]
    for variant, row in data["variants"].items():
        lines.append(f"| `{variant}` | " + " | ".join(str(row["failures"].get(k, 0)) for k in cats) + " |")
    lines += ["", "## Commands", "", "| step | wall time | code (commit) | command |", "| --- | --- | --- | --- |"]
    for name, st in data["steps"].items():
        secs = st.get("seconds")
        resumed = "".join(f" — resumed: `{cmd}`" for cmd in st.get("resumed", []))
        lines.append(f"| {name} | {'n/a' if secs is None else f'{secs / 60:.1f} min'} | {st.get('commit', 'n/a')} | "
                     f"`{st['shown']}`{resumed} |")
    md = results_dir / "comparison.md"
    md.write_text("\n".join(lines) + "\n")
    return md, js


def _check_list_options(argv: list[str]) -> None:
    """`--seeds` / `--variants` given without a value (argparse would only print its usage)."""
    for i, arg in enumerate(argv):
        if arg in ("--seeds", "--variants") and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            what = "training seed (e.g. --seeds 0 1)" if arg == "--seeds" else f"variant; valid variants: {', '.join(VARIANTS)}"
            raise ConfigError(f"{arg} needs at least one {what}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _check_list_options(argv)
    cfg = parse_config(CompareConfig, argv, prog="python experiments/compare.py").resolve()
    cmp = Comparison(cfg, argv)
    if cfg.dry_run:
        for line in cmp.dry_run():
            echo(line)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    written = cmp.run()
    if written:
        echo(f"wrote {written[0]} and {written[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command("python experiments/compare.py", main))
