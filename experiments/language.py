"""The language experiment: one trained policy, evaluated three ways by `modattn-data eval`.

    python experiments/language.py --policy CKPT --out runs/language               # cpu scale
    python experiments/language.py --policy CKPT --out runs/language --scale paper
    python experiments/language.py --policy CKPT --out runs/language --dry-run     # print the commands

Conditions (same policy, robot, `--seed`):

* ``templates`` — the default evaluation: generated instructions from the held-out (``eval``)
  template phrasings;
* ``free_form`` — `--instructions-file` (default: experiments/data/free_form_instructions.tsv,
  sentences as a person would write them, 10 per task over the six objects), played
  ``--instructions-file-repeats`` times;
* ``synonyms`` — the templates condition again with `--synonyms` (default:
  experiments/data/object_synonyms.tsv): the same episodes, layouts and sentences, the target named
  by a synonym instead of the template's name.

``--scale cpu`` (sized for about 20 minutes on 2 cores with ``--workers 2``): 15 episodes per task for
``templates`` and ``synonyms`` and the free-form file once (45 + 45 + 30 episodes); ``--scale
paper``: 30 per task and the file 3 times (90 + 90 + 90). ``--episodes-per-task`` /
``--file-repeats`` override the scale's numbers and ``--max-steps`` caps each episode (for a quick
check).

Each condition's `modattn-data eval` writes ``<out>/<condition>/results.json``, its output goes to
``<out>/logs/<condition>.log``; a condition whose results exist is skipped. Then
``docs/results/language.md`` and ``.json`` (``--results`` folder): commands, commit, machine, the
success of each condition with its Wilson 95% interval (overall and per task) and its closed-loop
TAR3D, the synonyms condition against the templates one episode by episode (the same episodes; an
exact sign test on those won in one only), and the per-sentence table of the free-form file.
"""

from __future__ import annotations

import json
import logging
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))

from modattn_data.cli import echo, run_command  # noqa: E402
from modattn_data.config import parse_config  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.runner import Step, bin_path  # noqa: E402

logger = logging.getLogger("modattn.experiments.language")

CONDITIONS = ("templates", "free_form", "synonyms")
TASKS = ("pick", "push", "putdown")
DATA = ROOT / "experiments" / "data"
# (episodes per task for templates / synonyms, passes over the free-form file)
SCALES = {"cpu": (15, 1), "paper": (30, 3)}


@dataclass
class LanguageConfig:
    """Evaluate a policy on template, free-form and synonym instructions; see the module docstring."""

    policy: str = ""
    out: str = "runs/language"
    # cpu (~20 minutes on 2 cores) or paper.
    scale: str = "cpu"
    robot: str = "panda"
    seed: int = 0
    # Override the scale: episodes per task of templates / synonyms, passes over the free-form file.
    episodes_per_task: int | None = None
    file_repeats: int | None = None
    # Cap on control steps per episode (default: the task's).
    max_steps: int | None = None
    # Anti-aliasing samples per pixel: what the training data was recorded with.
    render_samples: int = 0
    device: str = "cpu"
    # Processes each evaluation plays episodes with (`modattn-data eval --workers`).
    workers: int = 2
    instructions_file: str = str(DATA / "free_form_instructions.tsv")
    synonyms: str = str(DATA / "object_synonyms.tsv")
    # Where language.md / language.json go.
    results: str = str(ROOT / "docs" / "results")
    # Print the three commands and stop.
    dry_run: bool = False

    def validate(self) -> None:
        if not self.policy:
            raise ConfigError("--policy is required: a checkpoint folder (…/checkpoints/last/pretrained_model)")
        if self.scale not in SCALES:
            raise ConfigError(f"--scale must be one of {', '.join(SCALES)}, got {self.scale!r}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        for name in ("episodes_per_task", "file_repeats", "max_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        for option, path in (("--instructions-file", self.instructions_file), ("--synonyms", self.synonyms)):
            if not Path(path).is_file():
                raise ConfigError(f"{option} {path}: no such file")

    @property
    def per_task(self) -> int:
        return self.episodes_per_task or SCALES[self.scale][0]

    @property
    def repeats(self) -> int:
        return self.file_repeats or SCALES[self.scale][1]


def commands(cfg: LanguageConfig, out: Path) -> dict[str, list[str]]:
    """{condition: the `modattn-data eval` command line}."""
    common = ["--policy", str(cfg.policy), "--robot", cfg.robot, "--seed", str(cfg.seed), "--device", cfg.device,
              "--render-samples", str(cfg.render_samples), "--workers", str(cfg.workers), "--resume", "--quiet"]
    if cfg.max_steps is not None:
        common += ["--max-steps", str(cfg.max_steps)]
    per_task = ["--episodes-per-task", str(cfg.per_task), "--instructions", "eval"]
    extra = {
        "templates": per_task,
        "free_form": ["--instructions-file", str(Path(cfg.instructions_file).resolve()),
                      "--instructions-file-repeats", str(cfg.repeats)],
        "synonyms": [*per_task, "--synonyms", str(Path(cfg.synonyms).resolve())],
    }
    mdata = bin_path("modattn-data")
    return {c: [mdata, "eval", *common, *extra[c], "--out", str(out / c)] for c in CONDITIONS}


def collect(cfg: LanguageConfig, cmds: dict[str, list[str]], out: Path) -> dict:
    from experiments.common import git_commit, machine

    conditions, episodes = {}, {}
    for c in CONDITIONS:
        res = json.loads((out / c / "results.json").read_text())
        s, episodes[c] = res["summary"], sorted(res["episodes"], key=lambda e: e["index"])
        conditions[c] = {
            "command": shlex.join(cmds[c]),
            **{k: s[k] for k in ("episodes", "successes", "success_rate", "success_ci95", "failures", "seconds")},
            "LANG_acc": s.get("LANG_acc"), "LANG_p": s.get("LANG_p"), "TAR3D_cm": s.get("TAR3D_cm"),
            "tasks": {t: {k: g[k] for k in ("episodes", "successes", "success_rate", "success_ci95")}
                      for t, g in s["tasks"].items()},
            **{k: s[k] for k in ("instructions_file", "per_instruction", "synonyms") if k in s},
        }
    return {"policy": str(cfg.policy), "robot": cfg.robot, "seed": cfg.seed, "scale": cfg.scale,
            "commit": git_commit(), "machine": machine(), "conditions": conditions,
            "templates_vs_synonyms": paired_synonyms(episodes["templates"], episodes["synonyms"])}


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def paired_synonyms(templates: list[dict], synonyms: list[dict]) -> dict:
    """The synonyms condition against the templates one, episode by episode (results.json episodes in
    index order): the same layouts, tasks and sentences but for the target's name. Per task and
    overall: `paired()`'s counts (first: templates) and the sign test's p; over the episodes won with
    the template and lost with the synonym, the mean closed-loop TAR3D (cm) of each and in how many
    LANG named the target in every step with the synonym."""
    from experiments.common import paired, sign_test

    for a, b in zip(templates, synonyms, strict=True):
        if (a["task"], a["target"]) != (b["task"], b["target"]):
            raise ConfigError(f"episode {a['index']}: templates played {a['task']} {a['target']}, synonyms "
                              f"{b['task']} {b['target']}: evaluate both with the same --seed and episodes")
    groups = {t: [i for i, e in enumerate(templates) if e["task"] == t] for t in TASKS}
    groups = {"all": list(range(len(templates))), **{t: idx for t, idx in groups.items() if idx}}
    table = {}
    for g, idx in groups.items():
        counts = paired([templates[i] for i in idx], [synonyms[i] for i in idx])
        table[g] = {**counts, "sign_test_p": sign_test(counts["only_first"], counts["only_second"])}
    lost = [i for i, (a, b) in enumerate(zip(templates, synonyms)) if a["success"] and not b["success"]]
    table["lost_with_synonym"] = {
        "episodes": len(lost),
        "TAR3D_cm_templates": _mean([templates[i].get("TAR3D_cm") for i in lost]),
        "TAR3D_cm_synonyms": _mean([synonyms[i].get("TAR3D_cm") for i in lost]),
        "LANG_every_step": sum(synonyms[i].get("LANG_acc") == 1.0 for i in lost),
        "failures": {f: sum(synonyms[i]["failure"] == f for i in lost)
                     for f in sorted({synonyms[i]["failure"] for i in lost})},
    }
    return table


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _ci(g: dict) -> str:
    return f"{_pct(g['success_ci95'][0])}–{_pct(g['success_ci95'][1])}"


def _cm(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def write_report(data: dict, results_dir: Path) -> tuple[Path, Path]:
    from experiments.common import prob_cell

    results_dir.mkdir(parents=True, exist_ok=True)
    js = results_dir / "language.json"
    js.write_text(json.dumps(data, indent=2) + "\n")
    titles = {"templates": "held-out template phrasings", "free_form": "free-form sentences (instructions file)",
              "synonyms": "template phrasings, target named by a synonym"}
    conds = data["conditions"]
    lines = [
        "# Language: template, free-form and synonym instructions",
        "",
        f"Written by `python experiments/language.py --scale {data['scale']}` (commit {data['commit']}, {data['machine']}); "
        f"policy `{data['policy']}`, robot {data['robot']}, seed {data['seed']}.",
        "",
        "| condition | instructions | success | 95% interval | LANG accuracy | LANG p(target) | TAR3D (cm) | "
        + " | ".join(TASKS) + " |",
        "| --- | --- | --- | --- | --- | --- | --- | " + " | ".join("---" for _ in TASKS) + " |",
    ]
    for c, g in conds.items():
        per_task = [f"{g['tasks'][t]['successes']}/{g['tasks'][t]['episodes']}" if t in g["tasks"] else "–" for t in TASKS]
        lines.append(f"| {c} | {titles[c]} | {g['successes']}/{g['episodes']} ({_pct(g['success_rate'])}) | {_ci(g)} | "
                     f"{_pct(g.get('LANG_acc'))} | {prob_cell(g.get('LANG_p'))} | {_cm(g.get('TAR3D_cm'))} | "
                     + " | ".join(per_task) + " |")
    lines += ["", "Intervals: Wilson score, 95%. LANG accuracy: the fraction of steps the LANG module names the target; "
              "LANG p(target): its mean softmax probability of the target over the steps. "
              "TAR3D: the target's 3-D position estimate against the simulator in closed loop, mean over the episodes."]
    pair = data.get("templates_vs_synonyms")
    if pair:
        lost = pair["lost_with_synonym"]
        lines += ["", "## Templates against synonyms, episode by episode", "",
                  "The synonyms condition plays the templates condition's episodes (layouts, tasks, sentences) with the "
                  "target named by a synonym. Sign test: two-sided exact, on the episodes won in one condition only.", "",
                  "| episodes | won in both | only with the template | only with the synonym | in neither | sign test p |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for g, c in pair.items():
            if g != "lost_with_synonym":
                lines.append(f"| {g} | {c['both']} | {c['only_first']} | {c['only_second']} | {c['neither']} | "
                             f"{c['sign_test_p']:.3f} |")
        if lost["episodes"]:
            kinds = ", ".join(f"{k} {v}" for k, v in lost["failures"].items())
            lines += ["", f"Won with the template, lost with the synonym: {lost['episodes']} episodes ({kinds}); "
                      f"their mean TAR3D {_cm(lost['TAR3D_cm_synonyms'])} cm with the synonym against "
                      f"{_cm(lost['TAR3D_cm_templates'])} cm with the template; LANG named the target in every step "
                      f"of {lost['LANG_every_step']} of them with the synonym."]
    lines += ["", "## Commands", ""]
    lines += [f"* {c}: `{g['command']}`" for c, g in conds.items()]
    files = [(k, conds[c].get(k)) for c, k in (("free_form", "instructions_file"), ("synonyms", "synonyms"))]
    lines += ["", "## Input files", ""]
    lines += [f"* {k}: `{f['path']}` ({f['entries']} entries, sha256 {f['sha256']})" for k, f in files if f]
    rows = conds["free_form"].get("per_instruction") or []
    if rows:
        lines += ["", "## Free-form sentences", "", "| line | task | target | sentence | success | 95% interval |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            text = r["instruction"].replace("|", "\\|")
            lines.append(f"| {', '.join(map(str, r['lines']))} | {r['task']} | {r['target']} | {text} | "
                         f"{r['successes']}/{r['episodes']} | {_ci(r)} |")
    md = results_dir / "language.md"
    md.write_text("\n".join(lines) + "\n")
    return md, js


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(LanguageConfig, argv, prog="python experiments/language.py")
    cfg.validate()
    out = Path(cfg.out).resolve()
    cmds = commands(cfg, out)
    if cfg.dry_run:
        for c in CONDITIONS:
            echo(f"{c}: {shlex.join(cmds[c])}")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    out.mkdir(parents=True, exist_ok=True)
    runner = Step(out)
    for c in CONDITIONS:
        runner.run(c, cmds[c], done=out / c / "results.json")
    md, js = write_report(collect(cfg, cmds, out), Path(cfg.results))
    echo(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command("python experiments/language.py", main))
