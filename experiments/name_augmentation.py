"""Synonyms of object names: does training on more names per object help? Panda, small preset.

    python experiments/name_augmentation.py --out runs/names             # every step
    python experiments/name_augmentation.py --dry-run                    # the commands
    python experiments/name_augmentation.py --step report                # the tables from what ran

The shipped policy loses episodes when its target is named by a synonym it never saw, although LANG
still names the right object: the target is then placed worse (docs/results/language.md). This
experiment fine-tunes ``--base`` (default ``checkpoints/panda_small``) twice on the same data, the same
steps and the same seed, the two differing in one option:

* ``plain`` — the fine-tune that made the shipped checkpoint (experiments/state_history.py's
  ``mix_plain``: the same steps, learning rate and DAgger share), here with demonstrations of all
  three tasks where it had put-down only: ``--episodes`` new demonstrations (``--noise dart``) merged
  with ``--dagger-episodes`` episodes that ``--base`` drove while the reactive expert labelled every frame;
* ``names`` — the same with ``--policy.augment_names_file`` (default
  experiments/data/object_names_train.tsv, ``--names-prob``): in training each sentence's object name
  is swapped for another name of that object (`modattn_train.instruction_augment`). None of the file's
  new names shares a word outside the templates' with the synonym test or the free-form sentences, so
  both tests stay unseen;
* ``names_lang_frozen`` — ``names`` with LANG and the sentence token's projection frozen
  (``--policy.freeze_modules=["LANG","LANGUAGE"]``): LANG stays what ``--base`` learnt on the
  templates, while the modules after it see the swapped names;
* ``names_class_tar`` — ``names_lang_frozen`` with ``--policy.class_readers=["TAR2D","TAR3D"]``: the
  target's modules read an embedding of LANG's decoded class where they read its slot, so a name
  that LANG decodes right reaches them as the object it names (`network.ClassEmbedding`); CTRL still
  reads LANG's slot, which also carries the task. The report also pairs it with
  ``names_lang_frozen``, the run it differs from in that option alone;
* ``names_class_tar_blind`` — ``names_class_tar`` with ``--policy.class_readers_see_language=false``:
  TAR2D and TAR3D no longer attend to the sentence's token nor to the slots they do not read, so
  they see the instruction only through LANG's decoded class; paired also with ``names_class_tar``;
* ``base`` — ``--base`` itself (``--variants base plain ...``).

Each variant plays experiments/language.py's three conditions (templates, free-form, synonyms; ``--scale
paper``: 90 episodes each) on each of ``--eval-seeds``, and its offline module errors on
``--heldout-episodes`` held-out recorded episodes, as recorded and with the target named by a synonym
(`modattn_data.eval.module_errors --synonyms`). The report pairs each variant with ``plain`` episode
by episode in every condition (the same layouts and sentences; an exact sign test on the episodes one
of them won alone), per seed and pooled.

Steps (``--step``: record, label, train, heldout, eval, report or all) are real commands, each logged
to ``<out>/logs/<name>.log`` with its command line, wall time and commit in ``<out>/steps.json``; a
step whose result exists is skipped, an interrupted one continues (``record --resume``,
``lerobot-train --resume``, ``modattn-data eval --resume``). The report writes
``name_augmentation.md`` and ``.json`` in ``--results``.

A second training seed trains on the first run's recordings and pools its report with the first's:

    python experiments/name_augmentation.py --out runs/names_seed1 --data runs/names/data --train-seed 1 \
        --variants plain names_class_tar names_lang_frozen --results docs/results/name_augmentation_seed1 \
        --pool-with docs/results/name_augmentation/name_augmentation.json
"""

from __future__ import annotations

import json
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
    experiment_main,
    git_commit,
    json_list,
    machine,
    merge_cmd,
    module_errors_cm,
    paired,
    prob_cell,
    resume_train_cmd,
    shown_steps,
    sign_test,
    tracking_off,
)
from experiments.language import CONDITIONS  # noqa: E402
from modattn_data.cli import run_command  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

REPO_ID = "modattn/panda_all"
STEPS = ("record", "label", "train", "heldout", "eval", "report")
VARIANTS = ("base", "plain", "names", "names_lang_frozen", "names_class_tar", "names_class_tar_blind")
# A variant paired, besides plain, with the variant it differs from in one option.
NEAREST = {"names_class_tar": "names_lang_frozen", "names_class_tar_blind": "names_class_tar"}
# The modules that names_class_tar lets read LANG as its decoded class.
CLASS_READERS = ("TAR2D", "TAR3D")
# The modules a names_lang_frozen fine-tune keeps as --base has them: LANG and the sentence token's projection.
FROZEN = ("LANG", "LANGUAGE")
DATA = ROOT / "experiments" / "data"


@dataclass
class NamesConfig:
    """Fine-tunes with and without name augmentation (see the module doc)."""

    out: str = str(ROOT / "runs" / "names")
    results: str = str(ROOT / "docs" / "results" / "name_augmentation")
    step: str = "all"
    dry_run: bool = False
    # The recordings (demos, dagger, mix, heldout); empty: <out>/data. Another run's data with another
    # --train-seed gives a second training seed on the same episodes.
    data: str = ""
    # lerobot-train's --seed for every fine-tune (batch order, name swaps).
    train_seed: int = 0
    # name_augmentation.json files of runs on the same data and evaluation seeds with other
    # --train-seed values: the report pools the episode-by-episode pairings over them.
    pool_with: list[str] = field(default_factory=list)
    base: str = str(ROOT / "checkpoints" / "panda_small")
    variants: list[str] = field(default_factory=lambda: ["plain", "names"])
    names_file: str = str(DATA / "object_names_train.tsv")
    names_prob: float = 0.5
    # New demonstrations (all three tasks, --noise dart) and episodes --base drives (beta: the expert's share).
    episodes: int = 150
    seed: int = 310
    dagger_episodes: int = 150
    dagger_beta: float = 0.3
    dagger_seed: int = 110
    camera_size: int = 128
    workers: int = 2
    finetune_steps: int = 2000
    batch_size: int = 32
    num_workers: int = 2
    lr: float = 1e-3
    device: str = "cpu"
    # experiments/language.py's scale and the evaluation seeds each variant plays.
    scale: str = "paper"
    eval_seeds: list[int] = field(default_factory=lambda: [0, 1])
    synonyms: str = str(DATA / "object_synonyms.tsv")
    # Held-out recorded episodes for the offline module errors (experiments/cpu_scale.py's settings).
    heldout_episodes: int = 30
    heldout_seed: int = 1

    def validate(self) -> None:
        if self.step not in ("all", *STEPS):
            raise ConfigError(f"--step must be all or one of {', '.join(STEPS)}, got {self.step!r}")
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ConfigError(f"unknown --variants {bad or '[]'}; valid: {', '.join(VARIANTS)}")
        for name in ("episodes", "dagger_episodes", "finetune_steps", "batch_size", "heldout_episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.names_prob <= 1.0:
            raise ConfigError(f"--names-prob must be in (0, 1], got {self.names_prob}")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise ConfigError(f"--dagger-beta must be in [0, 1], got {self.dagger_beta}")
        if not self.eval_seeds:
            raise ConfigError("--eval-seeds needs at least one seed, e.g. [0,1]")
        for path in self.pool_with:
            if not Path(path).is_file():
                raise ConfigError(f"--pool-with {path}: no such file; pass the name_augmentation.json of a run with "
                                  "another --train-seed")
        if not (Path(self.base) / "config.json").exists():
            raise ConfigError(f"--base {self.base} is not a saved policy (no config.json); pass a pretrained_model folder")
        for option, path in (("--names-file", self.names_file), ("--synonyms", self.synonyms)):
            if not Path(path).is_file():
                raise ConfigError(f"{option} {path}: no such file")


class NamesRun(StepsRun):
    def __init__(self, cfg: NamesConfig):
        cfg.validate()
        super().__init__(cfg)
        data = Path(cfg.data) if cfg.data else self.out / "data"
        self.demos, self.dagger = data / "demos", data / "dagger"
        self.mix, self.mix_labeled = data / "mix", data / "mix_labeled"
        self.heldout, self.heldout_labeled = data / "heldout", data / "heldout_labeled"

    # -- the steps -------------------------------------------------------------------------------
    def record_cmd(self, root: Path, episodes: int, seed: int, *extra: str) -> list[str]:
        c = self.cfg
        return [self.mdata, "record", "--robot", "panda", "--task", "all", "--episodes", str(episodes),
                "--root", str(root), "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
                "--workers", str(c.workers), "--seed", str(seed), *extra, "--quiet"]

    def record(self) -> None:
        c = self.cfg
        self.resumed_record("record_dagger", self.dagger,
                            self.record_cmd(self.dagger, c.dagger_episodes, c.dagger_seed, "--policy", str(c.base),
                                            "--beta", str(c.dagger_beta)),
                            self.dagger / "meta" / "info.json")
        self.resumed_record("record", self.demos, self.record_cmd(self.demos, c.episodes, c.seed, "--noise", "dart"),
                            self.demos / "meta" / "info.json")

    def label(self) -> None:
        self.run("merge", merge_cmd(REPO_ID, self.mix, [self.demos, self.dagger]), done=self.mix / "meta" / "info.json")
        self.run("label", [self.mdata, "label", "--root", str(self.mix), "--out", str(self.mix_labeled)],
                 done=self.mix_labeled / "meta" / "info.json")

    def train_cmd(self, variant: str) -> list[str]:
        c, steps = self.cfg, self.cfg.finetune_steps
        cmd = [bin_path("lerobot-train"), f"--policy.path={c.base}", f"--dataset.repo_id={REPO_ID}",
               f"--dataset.root={self.mix_labeled}", "--dataset.video_backend=pyav", f"--policy.device={c.device}",
               "--policy.push_to_hub=false", tracking_off(), "--policy.scheduler=cosine",
               f"--policy.optimizer_lr={c.lr}", f"--steps={steps}", f"--batch_size={c.batch_size}",
               f"--num_workers={c.num_workers}", f"--save_freq={min(1000, steps)}",
               f"--log_freq={max(1, min(100, steps // 20))}", f"--seed={c.train_seed}", f"--output_dir={self.train_dir(variant)}",
               f"--job_name=name_augmentation_{variant}"]
        if variant.startswith("names"):
            cmd += [f"--policy.augment_names_file={c.names_file}", f"--policy.augment_names_prob={c.names_prob}"]
        if variant in ("names_lang_frozen", "names_class_tar", "names_class_tar_blind"):
            cmd.append(f"--policy.freeze_modules={json_list(FROZEN)}")
        if variant in ("names_class_tar", "names_class_tar_blind"):
            cmd.append(f"--policy.class_readers={json_list(CLASS_READERS)}")
        if variant == "names_class_tar_blind":
            cmd.append("--policy.class_readers_see_language=false")
        return cmd

    @property
    def trained(self) -> list[str]:
        return [v for v in self.cfg.variants if v != "base"]

    def train(self) -> None:
        steps = self.cfg.finetune_steps
        for v in self.trained:
            full, out_dir = self.train_cmd(v), self.train_dir(v)
            done = out_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "config.json"
            self.run(f"train_{v}", resume_train_cmd(out_dir, steps, bin_path("lerobot-train")) or full,
                     done=done, env=TRAIN_ENV, full=full)

    def language_dir(self, variant: str, seed: int) -> Path:
        return self.out / "language" / f"{variant}_seed{seed}"

    def evaluate(self) -> None:
        c = self.cfg
        for seed in c.eval_seeds:
            for v in c.variants:
                out = self.language_dir(v, seed)
                self.run(f"language_{v}_seed{seed}",
                         [sys.executable, str(ROOT / "experiments" / "language.py"), "--policy", str(self.policy_dir(v)),
                          "--out", str(out), "--results", str(out), "--scale", c.scale, "--seed", str(seed),
                          "--synonyms", c.synonyms, "--workers", str(c.workers), "--device", c.device],
                         done=out / "language.json")

    def heldout_result(self, variant: str, synonyms: bool) -> Path:
        return self.out / "heldout" / f"{variant}{'_synonyms' if synonyms else ''}.json"

    def heldout_step(self) -> None:
        c = self.cfg
        self.run("heldout_record", self.record_cmd(self.heldout, c.heldout_episodes, c.heldout_seed,
                                                   "--instructions", "eval"),
                 done=self.heldout / "meta" / "info.json")
        self.run("heldout_label", [self.mdata, "label", "--root", str(self.heldout), "--out", str(self.heldout_labeled)],
                 done=self.heldout_labeled / "meta" / "info.json")
        for v in c.variants:
            for syn in (False, True):
                result = self.heldout_result(v, syn)
                self.run(f"heldout_module_errors_{v}{'_synonyms' if syn else ''}",
                         [sys.executable, "-m", "modattn_data.eval.module_errors", "--policy", str(self.policy_dir(v)),
                          "--root", str(self.heldout_labeled), "--repo-id", REPO_ID, "--last-fraction", "1",
                          *(["--synonyms", c.synonyms] if syn else []), "--json", str(result)],
                         done=result)

    # -- the report ------------------------------------------------------------------------------
    def collect(self) -> dict:
        c = self.cfg
        lang, episodes, medians, missing = {}, {}, {}, []
        for seed in c.eval_seeds:
            for v in c.variants:
                path = self.language_dir(v, seed) / "language.json"
                if not path.exists():
                    missing.append(f"language_{v}_seed{seed}")
                    continue
                lang[f"{v}_seed{seed}"] = json.loads(path.read_text())
                for cond in CONDITIONS:
                    res = json.loads((self.language_dir(v, seed) / cond / "results.json").read_text())
                    episodes[(v, seed, cond)] = sorted(res["episodes"], key=lambda e: e["index"])
                    medians[(f"{v}_seed{seed}", cond)] = median_tar3d(res["episodes"])
        pairs = {v: against(episodes, "plain", v, c.eval_seeds) for v in c.variants if v != "plain" and "plain" in c.variants}
        nearest = {v: {"reference": NEAREST[v], **against(episodes, NEAREST[v], v, c.eval_seeds)}
                   for v in c.variants if NEAREST.get(v) in c.variants}
        heldout = {}
        for v in c.variants:
            for sentence, syn in (("recorded", False), ("synonyms", True)):
                path = self.heldout_result(v, syn)
                if path.exists():
                    m = json.loads(path.read_text())
                    heldout.setdefault(v, {})[sentence] = {**module_errors_cm(path), "LANG_acc": m.get("LANG_acc"),
                                                           "TAR2D_attn_peak_acc": m.get("TAR2D_attn_peak_acc")}
                else:
                    missing.append(f"heldout_module_errors_{path.stem}")
        info = {k: dataset_info(p) for k, p in (("demos", self.demos), ("dagger", self.dagger))}
        return {
            "written_by": "python experiments/name_augmentation.py " + " ".join(sys.argv[1:]),
            "commit": git_commit(), "machine": machine(), "base": c.base, "names_file": c.names_file,
            "names_prob": c.names_prob, "scale": c.scale, "eval_seeds": c.eval_seeds, "train_seed": c.train_seed,
            "data": {k: {"episodes": i["total_episodes"], "frames": i["total_frames"]} if i else None
                     for k, i in info.items()},
            "language": {k: {"conditions": {cond: {**{x: g[x] for x in ("episodes", "successes", "success_rate",
                                                                         "success_ci95", "LANG_acc", "TAR3D_cm", "tasks")},
                                                   "LANG_p": g.get("LANG_p"), "TAR3D_cm_median": medians.get((k, cond))}
                                            for cond, g in d["conditions"].items()},
                             "templates_vs_synonyms": d["templates_vs_synonyms"]}
                         for k, d in lang.items()},
            "against_plain": {v: p for v, p in pairs.items() if p},
            "against_nearest": {v: p for v, p in nearest.items() if len(p) > 1}, "heldout_module_errors": heldout, "missing": missing,
            "steps": shown_steps(self.log.state, self.log.state.keys()),
        }

    def report(self) -> list[Path]:
        data = self.collect()
        if self.cfg.pool_with:
            data["training_seeds"] = pool_training_seeds(
                data, {p: json.loads(Path(p).read_text()) for p in self.cfg.pool_with})
        results = Path(self.cfg.results)
        results.mkdir(parents=True, exist_ok=True)
        js, md = results / "name_augmentation.json", results / "name_augmentation.md"
        js.write_text(json.dumps(data, indent=2) + "\n")
        md.write_text(markdown(data) + "\n")
        return [md, js]

    def execute(self) -> list[Path]:
        todo = STEPS if self.cfg.step == "all" else (self.cfg.step,)
        written: list[Path] = []
        for name in todo:
            if name == "report":
                if not self.cfg.dry_run:
                    written += self.report()
            else:
                {"record": self.record, "label": self.label, "train": self.train, "eval": self.evaluate,
                 "heldout": self.heldout_step}[name]()
        return written


def median_tar3d(episodes: list[dict]) -> float | None:
    """The median over episodes of each episode's closed-loop TAR3D (cm); None when none has one. A few
    targets knocked far off dominate the mean, not the median."""
    values = sorted(e["TAR3D_cm"] for e in episodes if e.get("TAR3D_cm") is not None)
    if not values:
        return None
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else (values[mid - 1] + values[mid]) / 2


def against(episodes: dict, reference: str, variant: str, seeds: list[int]) -> dict:
    """{condition: {"seed<S>": `paired()` of `reference` (first) and `variant` with the sign test's p,
    ..., "pooled": the same over the seeds}} for the conditions both played; `episodes`: {(variant,
    seed, condition): results.json episodes in index order}."""
    out = {}
    for cond in CONDITIONS:
        per_seed = {s: paired(episodes[(reference, s, cond)], episodes[(variant, s, cond)]) for s in seeds
                    if (reference, s, cond) in episodes and (variant, s, cond) in episodes}
        if per_seed:
            pooled = {k: sum(p[k] for p in per_seed.values()) for k in next(iter(per_seed.values()))}
            out[cond] = {**{f"seed{s}": p for s, p in per_seed.items()}, "pooled": pooled}
            for p in out[cond].values():
                p["sign_test_p"] = sign_test(p["only_first"], p["only_second"])
    return out


def pool_training_seeds(report: dict, others: dict[str, dict]) -> dict:
    """`report` (this run's `collect()`) pooled with `others` ({path: name_augmentation.json} of runs with
    other ``--train-seed`` values on the same data and evaluation seeds): per variant and condition the
    successes summed, and the ``pooled`` pairings of ``against_plain`` and ``against_nearest`` summed
    with a sign test on the sums. Only variants and conditions that every run has are pooled."""
    runs = [report, *others.values()]
    for path, other in others.items():
        for key in ("eval_seeds", "data", "scale", "base"):
            if other.get(key) != report[key]:
                raise ConfigError(f"--pool-with {path} has {key} {other.get(key)!r} where this run has {report[key]!r}: "
                                  "pool only runs on the same data and evaluation seeds")
    for path, r in (("this run", report), *others.items()):
        unplayed = [m for m in r["missing"] if m.startswith("language_")]
        if unplayed:
            raise ConfigError(f"--pool-with: {path} has not run {', '.join(unplayed)}; pool only runs whose "
                              "evaluations all ran, so that the sums cover the same episodes")
    seeds = [r.get("train_seed", 0) for r in runs]
    if len(set(seeds)) < len(seeds):
        raise ConfigError(f"--pool-with: the runs' --train-seed values repeat ({seeds}); pool runs of distinct seeds")

    def common(key: str) -> dict:
        out = {}
        for variant, conds in report[key].items():
            if not all(variant in r.get(key, {}) for r in runs):
                continue
            names = [c for c in conds if c != "reference" and all(c in r[key][variant] for r in runs)]
            summed = {}
            for cond in names:
                p = {k: sum(r[key][variant][cond]["pooled"][k] for r in runs)
                     for k in ("both", "only_first", "only_second", "neither")}
                summed[cond] = {"pooled": {**p, "sign_test_p": sign_test(p["only_first"], p["only_second"])}}
            out[variant] = {**({"reference": conds["reference"]} if "reference" in conds else {}), **summed}
        return out

    success = {}
    for key, lang in report["language"].items():
        variant, seed = key.rsplit("_seed", 1)
        for cond, g in lang["conditions"].items():
            if all(key in r["language"] and cond in r["language"][key]["conditions"] for r in runs):
                cell = success.setdefault(variant, {}).setdefault(cond, {"successes": 0, "episodes": 0})
                for r in runs:
                    cell["successes"] += r["language"][key]["conditions"][cond]["successes"]
                    cell["episodes"] += r["language"][key]["conditions"][cond]["episodes"]
    return {"train_seeds": seeds, "pooled_with": list(others), "success": success,
            "against_plain": common("against_plain"), "against_nearest": common("against_nearest")}


LABELS = {"base": "the base checkpoint", "plain": "fine-tuned", "names": "fine-tuned, names swapped in training",
          "names_lang_frozen": "as names, LANG frozen",
          "names_class_tar": "as names, LANG frozen, TAR2D and TAR3D read LANG's decoded class",
          "names_class_tar_blind": "as names_class_tar, TAR2D and TAR3D blind to the sentence's token"}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _cm(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _p(p: float) -> str:
    """A sign test's p for a table: three decimals, or "<0.001"."""
    return "<0.001" if p < 0.0005 else f"{p:.3f}"


def _pair_rows(first: list[str], conds: dict) -> list[str]:
    """Table rows of `against()`'s result: the `first` cells, then condition, seeds and the counts."""
    return ["| " + " | ".join([*first, cond, s, *(str(p[k]) for k in ("both", "only_first", "only_second", "neither")),
                               _p(p["sign_test_p"])]) + " |"
            for cond, per in conds.items() for s, p in per.items()]


def _plain_table(against_plain: dict) -> list[str]:
    """The table of `against()`'s results with ``plain``: {variant: {condition: {seeds: counts}}}."""
    return ["| policy | condition | seeds | won by both | only plain | only the policy | by neither | sign test p |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
            *(row for variant, conds in against_plain.items() for row in _pair_rows([variant], conds))]


def _nearest_table(against_nearest: dict) -> list[str]:
    """The table of `against()`'s results with each variant's ``reference``, the variant one option away."""
    return ["| policy | against | condition | seeds | won by both | only the other | only the policy | by neither | "
            "sign test p |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
            *(row for variant, conds in against_nearest.items()
              for row in _pair_rows([variant, conds["reference"]], {c: v for c, v in conds.items() if c != "reference"}))]


def markdown(r: dict) -> str:
    lines = ["# Object names: fine-tuning with and without name augmentation", "",
             f"Written by `{r['written_by'].strip()}` (commit {r['commit']}, {r['machine']}). Base: `{r['base']}`; "
             f"training seed {r.get('train_seed', 0)}; names file `{r['names_file']}` (swap probability {r['names_prob']}). Fine-tune data: "
             + ", ".join(f"{k} {d['episodes']} episodes ({d['frames']} frames)" for k, d in r["data"].items() if d)
             + ".", "",
             "## Closed loop", "",
             "Each policy plays experiments/language.py's conditions (the same episodes for every policy on a seed). "
             "Success with its Wilson 95% interval; LANG: the fraction of steps LANG names the target; LANG p: its mean "
             "softmax probability of the target (n/a: evaluated before it was recorded); TAR3D: closed-loop mean and "
             "median over the episodes (cm).", "",
             "| policy | seed | condition | success | 95% interval | LANG | LANG p | TAR3D mean (cm) | TAR3D median (cm) | "
             "pick | push | putdown |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key, d in r["language"].items():
        variant, seed = key.rsplit("_seed", 1)
        for cond, g in d["conditions"].items():
            tasks = [f"{g['tasks'][t]['successes']}/{g['tasks'][t]['episodes']}" if t in g["tasks"] else "–"
                     for t in ("pick", "push", "putdown")]
            lo, hi = g["success_ci95"]
            lines.append(f"| {variant} ({LABELS[variant]}) | {seed} | {cond} | {g['successes']}/{g['episodes']} "
                         f"({_pct(g['success_rate'])}) | {_pct(lo)}–{_pct(hi)} | {_pct(g['LANG_acc'])} | "
                         f"{prob_cell(g.get('LANG_p'))} | {_cm(g['TAR3D_cm'])} | {_cm(g.get('TAR3D_cm_median'))} | "
                         + " | ".join(tasks) + " |")
    if r["language"]:
        lines += ["", "Synonyms against templates within each policy (paired episodes; sign test on the discordant ones):", "",
                  "| policy | seed | only with the template | only with the synonym | sign test p |", "| --- | --- | --- | --- | --- |"]
        for key, d in r["language"].items():
            variant, seed = key.rsplit("_seed", 1)
            a = d["templates_vs_synonyms"]["all"]
            lines.append(f"| {variant} | {seed} | {a['only_first']} | {a['only_second']} | {_p(a['sign_test_p'])} |")
    if r["against_plain"]:
        lines += ["", "## Against plain, episode by episode", "",
                  "Each policy against `plain` on the same episodes and sentences; sign test: two-sided exact, on the "
                  "episodes one of the two won alone.", "", *_plain_table(r["against_plain"])]
    if r.get("against_nearest"):
        lines += ["", "## Against the variant one option away, episode by episode", "",
                  *_nearest_table(r["against_nearest"])]
    if r.get("training_seeds"):
        t = r["training_seeds"]
        seeds = " and ".join(str(s) for s in t["train_seeds"])
        lines += ["", f"## Pooled over training seeds {seeds}", "",
                  f"This run (`--train-seed {t['train_seeds'][0]}`) with " + ", ".join(f"`{p}`" for p in t["pooled_with"])
                  + f": the same data and evaluation seeds ({', '.join(map(str, r['eval_seeds']))}); successes and the "
                  "episode-by-episode counts summed over the runs, the sign test on the sums.", "",
                  "| policy | condition | successes |", "| --- | --- | --- |"]
        for variant, conds in t["success"].items():
            for cond, g in conds.items():
                lines.append(f"| {variant} | {cond} | {g['successes']}/{g['episodes']} "
                             f"({_pct(g['successes'] / g['episodes'] if g['episodes'] else None)}) |")
        if t["against_plain"]:
            lines += ["", *_plain_table(t["against_plain"])]
        if t["against_nearest"]:
            lines += ["", *_nearest_table(t["against_nearest"])]
    if r["heldout_module_errors"]:
        lines += ["", "## Offline module errors on held-out recorded episodes", "",
                  "`python -m modattn_data.eval.module_errors` on the same frames, the sentence as recorded and with the "
                  "target named by a synonym (`--synonyms`). LANG: the fraction of frames LANG names the target; TAR2D "
                  "peak: of frames whose TAR2D attention peaks on the target's patch.", "",
                  "| policy | sentence | frames | LANG | TAR2D peak | TAR3D (cm) | EE3D (cm) | DISP (cm) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for variant, rows in r["heldout_module_errors"].items():
            for sentence, m in rows.items():
                lines.append(f"| {variant} | {sentence} | {m['frames']} | {_pct(m['LANG_acc'])} | "
                             f"{_pct(m['TAR2D_attn_peak_acc'])} | {_cm(m['TAR3D_cm'])} | {_cm(m['EE3D_cm'])} | "
                             f"{_cm(m['DISP_cm'])} |")
    return "\n".join(lines + commands_section(r["steps"], r["missing"]))


def main(argv: list[str] | None = None) -> int:
    return experiment_main(NamesConfig, NamesRun, "python experiments/name_augmentation.py", argv)


if __name__ == "__main__":
    sys.exit(run_command("python experiments/name_augmentation.py", main))
