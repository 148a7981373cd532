"""The closed-loop experiment at CPU scale: record -> label -> train -> (DAgger rounds) -> evaluate,
Panda, all three tasks, fixed seeds, on 2 CPU cores.

    python experiments/cpu_scale.py --out runs/cpu_scale                 # every step, in order
    python experiments/cpu_scale.py --out runs/cpu_scale --step record   # one step (record, label,
                                # train, heldout, dagger, eval, report, ship)

Every step is the real command a user would type (`modattn-data record / label / eval`,
`lerobot-train`, `python -m modattn_data.eval.module_errors`); its output goes to
`<out>/logs/<step>.log` and its command line to `<out>/steps.json`. A step whose result exists is
skipped, and an interrupted step continues: `record --resume` keeps every finished episode,
`lerobot-train --resume` goes on from the last checkpoint (saved every `--save-freq` steps). So a
run longer than one sitting is a sequence of calls of this script, each well under 2.5 hours on 2
cores (record 400 episodes ~30 min, train 4000 steps ~35 min, eval 90 episodes ~15 min).

Steps:
* record  — `--episodes` demonstrations (train phrasings) with `--noise` (DART) at `--camera-size`;
* label   — the labels the policy trains on (the recording carries its camera calibration);
* train   — ModAttn, small preset, `--steps` steps of batch `--batch-size`, cosine schedule, images
            shifted at random by up to `--augment-shift` of their side (labels moved with them), and
            `--n-action-steps` actions of each chunk played per prediction;
* heldout — `--heldout-episodes` new demonstrations (another seed, held-out phrasings, no noise),
            labelled, and the module errors of the checkpoint on them: the offline figure that the
            closed-loop TAR3D is compared with;
* dagger  — `--dagger-rounds` rounds: the latest checkpoint drives (`record --policy --beta`), the
            reactive expert labels every frame, the episodes are merged into the recordings so far
            (`lerobot-edit-dataset --operation.type=merge`; a recording of an earlier `record` — the
            recordings so far included — is first copied into the current data contract by
            `modattn-data upgrade`), labelled, and training
            continues from the checkpoint for `--dagger-steps` steps. When a task's expert changed,
            `--refresh-task T --refresh-round K` replaces T's earlier episodes: round K also records
            `--refresh-episodes` new demonstrations of T (with `--noise`), and from round K on
            training leaves out the episodes of T recorded before round K (`lerobot-train
            --dataset.episodes`): their labels are the old expert's;
* eval    — `modattn-data eval --workers --resume` of each stage's checkpoint (base, dagger_1, ...),
            `--eval-episodes-per-task` per task, new layouts, held-out phrasings, the same episodes
            for every stage; with `--eval-ensemble` also the final checkpoint with temporal
            ensembling; and the held-out module errors of each DAgger stage;
* report  — `docs/results/cpu_scale.md` and `.json`: commands, commit, machine, step times and
            every figure;
* ship    — copies the final `pretrained_model` (or `--ship-stage`'s) to `--ship-to` (default `checkpoints/panda_small`)
            with a README naming the command and data that trained it.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))

from experiments.common import TRAIN_ENV, StepLog, check_at_least, dataset_info, git_commit, machine, merge_cmd, resume_train_cmd, shown, tracking_off  # noqa: E402
from modattn_data.cli import echo, run_command  # noqa: E402
from modattn_data.config import parse_config  # noqa: E402
from modattn_data.contract import TASK_NAMES  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.record.episodes import episodes_of_tasks  # noqa: E402
from modattn_data.record.upgrade import needs_upgrade  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

logger = logging.getLogger("modattn.experiments.cpu_scale")

STEPS = ("record", "label", "train", "heldout", "dagger", "eval", "report", "ship")
REPO_ID = "modattn/panda_all"
ENSEMBLE_COEFF = 0.01  # ACT's temporal ensembling weight exp(-coeff * i) (ACT's default)


@dataclass
class CpuScaleConfig:
    """Record, label, train, (DAgger), evaluate the Panda at CPU scale; see the module docstring."""

    out: str = "runs/cpu_scale"
    # all, or one of record, label, train, heldout, dagger, eval, report, ship.
    step: str = "all"
    robot: str = "panda"
    episodes: int = 400
    camera_size: int = 128
    noise: str = "dart"
    seed: int = 0
    workers: int = 2
    steps: int = 4000
    batch_size: int = 32
    # lerobot-train's data workers: decoding and LeRobot's per-sample query are the bottleneck on a
    # CPU (the small model waits for data), so one worker per core.
    num_workers: int = 2
    lr: float = 1e-3
    save_freq: int = 1000
    # Label-consistent random shift of the training images (fraction of the side; 0 = off).
    augment_shift: float = 0.04
    # Actions of each predicted chunk played before predicting again (the chunk is 10).
    n_action_steps: int = 5
    heldout_episodes: int = 30
    heldout_seed: int = 1
    dagger_rounds: int = 0
    dagger_episodes: int = 90
    dagger_beta: float = 0.5
    dagger_steps: int = 2000
    # A task whose earlier episodes are replaced at DAgger round --refresh-round (its expert changed,
    # so their action labels are stale): that round records --refresh-episodes new demonstrations
    # of it, and training from then on leaves out its episodes recorded before that round.
    refresh_task: str = ""
    refresh_round: int = 0
    refresh_episodes: int = 200
    eval_episodes_per_task: int = 30
    # Also evaluate the final checkpoint with ACT's temporal ensembling (n_action_steps 1).
    eval_ensemble: bool = False
    # Evaluate each stage's checkpoint as trained (its chunks of --n-action-steps); false with
    # --eval-ensemble: only the final checkpoint, with temporal ensembling.
    eval_chunks: bool = True
    eval_seed: int = 0
    # `ship` sets temporal ensembling (n_action_steps 1, ENSEMBLE_COEFF) in the shipped config.json.
    ship_ensemble: bool = False
    # Where `ship` puts the final checkpoint (the repository's checkpoints/panda_small by default).
    ship_to: str = str(ROOT / "checkpoints" / "panda_small")
    # The stage `ship` copies (base, dagger_1, ...); empty: the last one. A later DAgger round is not
    # always better: ship the stage that evaluated best.
    ship_stage: str = ""
    # Where `report` writes cpu_scale.md / cpu_scale.json.
    results: str = str(ROOT / "docs" / "results")

    def validate(self) -> None:
        if self.step not in ("all", *STEPS):
            raise ConfigError(f"--step must be all or one of {', '.join(STEPS)}, got {self.step!r}")
        for name in ("episodes", "steps", "batch_size", "save_freq", "eval_episodes_per_task", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.dagger_rounds < 0:
            raise ConfigError(f"--dagger-rounds must be >= 0, got {self.dagger_rounds}")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise ConfigError(f"--dagger-beta must be in [0, 1], got {self.dagger_beta}")
        if self.refresh_task:
            if self.refresh_task not in TASK_NAMES:
                raise ConfigError(f"--refresh-task must be one of {', '.join(TASK_NAMES)}, got {self.refresh_task!r}")
            if not 1 <= self.refresh_round <= self.dagger_rounds:
                raise ConfigError(f"--refresh-round must be a DAgger round, 1..{self.dagger_rounds} "
                                  f"(--dagger-rounds {self.dagger_rounds}), got {self.refresh_round}")
            check_at_least({"refresh_episodes": self.refresh_episodes}, 1)
        stages = self.stages()
        if self.ship_stage and self.ship_stage not in stages:
            raise ConfigError(f"--ship-stage must be one of {', '.join(stages)} (with --dagger-rounds {self.dagger_rounds}), "
                              f"got {self.ship_stage!r}")

    def stages(self) -> list[str]:
        """The recipe's checkpoints in order: base, dagger_1, ..., dagger_<rounds>."""
        return ["base", *(f"dagger_{k}" for k in range(1, self.dagger_rounds + 1))]

    @property
    def shipped_stage(self) -> str:
        return self.ship_stage or self.stages()[-1]


class Experiment:
    def __init__(self, cfg: CpuScaleConfig):
        self.cfg = cfg
        self.out = Path(cfg.out).resolve()
        self.out.mkdir(parents=True, exist_ok=True)
        self.log = StepLog(self.out)
        self.mdata = bin_path("modattn-data")
        self.data = self.out / "data" / f"{cfg.robot}_all"
        self.labeled = self.out / "data" / f"{cfg.robot}_all_labeled"
        self.heldout = self.out / "data" / f"{cfg.robot}_heldout"
        self.heldout_labeled = self.out / "data" / f"{cfg.robot}_heldout_labeled"
        self.upgraded = self.data.with_name(self.data.name + "_upgraded")

    # -- bookkeeping ----------------------------------------------------------------------------
    @property
    def state(self) -> dict:
        """steps.json: what each step ran (`experiments.common.StepLog`)."""
        return self.log.state

    def run(self, name: str, cmd: list[str], done: Path | None = None, env: dict | None = None,
            full: list[str] | None = None) -> None:
        self.log.run(name, cmd, done, env, full)

    def train(self, name: str, root: Path, out_dir: Path, steps: int, init: Path | None = None,
              episodes: list[int] | None = None) -> None:
        """lerobot-train into `out_dir`, or its --resume where an interrupted one left a checkpoint."""
        full = self.train_cmd(root, out_dir, steps, init, episodes)
        self.run(name, resume_train_cmd(out_dir, steps, bin_path("lerobot-train")) or full,
                 done=self._done_training(out_dir, steps), env=TRAIN_ENV, full=full)

    def train_dir(self, stage: str = "base") -> Path:
        return self.out / "train" / stage

    def train_cmd(self, root: Path, out_dir: Path, steps: int, init: Path | None = None,
                  episodes: list[int] | None = None) -> list[str]:
        """The lerobot-train command of a training from scratch (`init` None) or from `init`, on the
        `episodes` of `root` (None: all)."""
        cmd = [bin_path("lerobot-train")]
        cmd += [f"--policy.path={init}"] if init is not None else ["--policy.type=modattn", "--policy.preset=small",
                                                                   f"--policy.image_size={self.cfg.camera_size}"]
        cmd += [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={root}", "--dataset.video_backend=pyav",
                "--policy.device=cpu", "--policy.push_to_hub=false", tracking_off(),
                "--policy.scheduler=cosine", f"--policy.optimizer_lr={self.cfg.lr}",
                f"--steps={steps}", f"--batch_size={self.cfg.batch_size}", f"--num_workers={self.cfg.num_workers}",
                f"--save_freq={min(self.cfg.save_freq, steps)}", f"--log_freq={max(1, min(200, steps // 20))}",
                f"--seed={self.cfg.seed}", f"--output_dir={out_dir}", f"--job_name=cpu_scale_{out_dir.name}"]
        if episodes is not None:
            cmd.append("--dataset.episodes=[" + ",".join(map(str, episodes)) + "]")
        if init is None:
            cmd += ["--policy.curriculum_max_steps=300", f"--policy.augment_shift={self.cfg.augment_shift}",
                    f"--policy.n_action_steps={self.cfg.n_action_steps}"]
        return cmd

    @staticmethod
    def _started(root: Path) -> bool:
        """Whether a `modattn-data record` into `root` was started (its dataset or its shards exist):
        then it is continued with --resume."""
        return root.exists() or Path(str(root) + ".shards").exists()

    @staticmethod
    def _done_training(out_dir: Path, steps: int) -> Path:
        return out_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "config.json"

    # -- the steps ---------------------------------------------------------------------------------
    def record(self) -> None:
        c = self.cfg
        cmd = [self.mdata, "record", "--robot", c.robot, "--task", "all", "--episodes", str(c.episodes),
               "--root", str(self.data), "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
               "--workers", str(c.workers), "--seed", str(c.seed), "--noise", c.noise, "--quiet"]
        if self._started(self.data):
            cmd.append("--resume")
        done = self.data / "meta" / "info.json"
        if done.exists() and json.loads(done.read_text())["total_episodes"] < c.episodes:
            done = None  # extend it
        self.run("record", cmd, done)

    def label(self) -> None:
        self.run("label", [self.mdata, "label", "--root", str(self.data), "--out", str(self.labeled), "--preview", "4"],
                 done=self.labeled / "meta" / "info.json")

    def train_step(self) -> None:
        self.train("train", self.labeled, self.train_dir("base"), self.cfg.steps)

    def heldout_step(self) -> None:
        c = self.cfg
        self.run("heldout_record", [self.mdata, "record", "--robot", c.robot, "--task", "all",
                                    "--episodes", str(c.heldout_episodes), "--root", str(self.heldout),
                                    "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
                                    "--workers", str(c.workers), "--seed", str(c.heldout_seed),
                                    "--instructions", "eval", "--quiet"],
                 done=self.heldout / "meta" / "info.json")
        self.run("heldout_label", [self.mdata, "label", "--root", str(self.heldout), "--out", str(self.heldout_labeled)],
                 done=self.heldout_labeled / "meta" / "info.json")
        self.module_errors("base")

    def heldout_result(self, stage: str) -> Path:
        return self.out / ("heldout_module_errors.json" if stage == "base" else f"heldout_module_errors_{stage}.json")

    def module_errors(self, stage: str) -> None:
        """The module errors of `stage`'s checkpoint on the held-out recorded episodes (offline)."""
        result = self.heldout_result(stage)
        ckpt = self.train_dir(stage) / "checkpoints" / "last" / "pretrained_model"
        self.run("heldout_module_errors" + ("" if stage == "base" else f"_{stage}"),
                 [sys.executable, "-m", "modattn_data.eval.module_errors", "--policy", str(ckpt),
                  "--root", str(self.heldout_labeled), "--repo-id", REPO_ID, "--last-fraction", "1",
                  "--json", str(result)],
                 done=result)

    def dagger(self) -> None:
        c = self.cfg
        init = self.train_dir("base") / "checkpoints" / "last" / "pretrained_model"
        root = self.round_data(0)  # the recordings so far (unlabelled); merged, then labelled, each round
        for k in range(1, c.dagger_rounds + 1):
            raw = self.out / "data" / f"dagger_{k}"
            merged = self.out / "data" / f"train_round_{k}"
            lab = self.out / "data" / f"train_round_{k}_labeled"
            self.run(f"dagger_{k}_record", [self.mdata, "record", "--robot", c.robot, "--task", "all",
                                            "--episodes", str(c.dagger_episodes), "--root", str(raw),
                                            "--repo-id", REPO_ID, "--camera-size", str(c.camera_size),
                                            "--workers", str(c.workers), "--seed", str(100 + k), "--policy", str(init),
                                            "--beta", str(c.dagger_beta), "--quiet"],
                     done=raw / "meta" / "info.json")
            parts = [root, raw]
            if c.refresh_task and k == c.refresh_round:
                fresh = self.refresh_data(k)
                cmd = [self.mdata, "record", "--robot", c.robot, "--task", c.refresh_task,
                       "--episodes", str(c.refresh_episodes), "--root", str(fresh), "--repo-id", REPO_ID,
                       "--camera-size", str(c.camera_size), "--workers", str(c.workers), "--seed", str(200 + k),
                       "--noise", c.noise, "--quiet"]
                self.run(f"dagger_{k}_refresh_record", cmd + ["--resume"] if self._started(fresh) else cmd,
                         done=fresh / "meta" / "info.json", full=cmd)
                parts.append(fresh)
            if not (merged / "meta" / "info.json").exists():
                parts = [self.current(part, k) for part in parts]
            self.run(f"dagger_{k}_merge", merge_cmd(REPO_ID, merged, parts), done=merged / "meta" / "info.json")
            self.run(f"dagger_{k}_label", [self.mdata, "label", "--root", str(merged), "--out", str(lab)],
                     done=lab / "meta" / "info.json")
            out_dir = self.train_dir(f"dagger_{k}")
            self.train(f"dagger_{k}_train", lab, out_dir, c.dagger_steps, init=init, episodes=self.train_episodes(k))
            init, root = out_dir / "checkpoints" / "last" / "pretrained_model", merged

    def current(self, root: Path, k: int) -> Path:
        """`root`, or its copy in the current data contract (`modattn-data upgrade`, step
        `dagger_<k>_upgrade_<name>`; `upgrade` for the first recording) where an earlier `record`
        wrote it: only recordings of one contract merge."""
        if not needs_upgrade(json.loads((root / "meta" / "info.json").read_text())["features"]):
            return root
        out = self.upgraded if root == self.data else root.with_name(root.name + "_upgraded")
        self.run("upgrade" if root == self.data else f"dagger_{k}_upgrade_{root.name}",
                 [self.mdata, "upgrade", "--root", str(root), "--out", str(out)], done=out / "meta" / "info.json")
        return out

    def round_data(self, k: int) -> Path:
        """The recordings (unlabelled) after DAgger round `k`; 0: the first recording (upgraded where
        it had to be for merging)."""
        if k == 0:
            return self.upgraded if (self.upgraded / "meta" / "info.json").exists() else self.data
        return self.out / "data" / f"train_round_{k}"

    def refresh_data(self, k: int) -> Path:
        return self.out / "data" / f"refresh_{k}"

    def stale_episodes(self) -> list[int]:
        """The episodes of --refresh-task recorded before round --refresh-round (the same indices in
        every later round's merge, which appends)."""
        c = self.cfg
        return episodes_of_tasks(self.round_data(c.refresh_round - 1), [c.refresh_task])

    def train_episodes(self, k: int) -> list[int] | None:
        """The episodes round `k` trains on: None (all) before --refresh-round, else all but the stale ones."""
        c = self.cfg
        if not c.refresh_task or k < c.refresh_round:
            return None
        stale = set(self.stale_episodes())
        return [i for i in range(dataset_info(self.round_data(k))["total_episodes"]) if i not in stale]

    def eval_runs(self, every_ensemble: bool = False) -> list[tuple[str, str, Path, list[str]]]:
        """(step name, label, output folder, extra eval options) of the evaluations: the checkpoint of
        each stage (base, dagger_1, ...) as trained, and with --eval-ensemble the final one with ACT's
        temporal ensembling (a prediction every step, ENSEMBLE_COEFF); `every_ensemble`: the
        ensembling runs of every stage (the report shows those that were run)."""
        c = self.cfg
        stages = c.stages()
        runs = []
        for st in stages:
            runs.append(("eval" if st == "base" else f"eval_{st}", st, self.out / "eval" / ("final" if st == "base" else st), []))
            if every_ensemble or (c.eval_ensemble and st == stages[-1]):
                runs.append((f"eval_{st}_ensemble", f"{st}, temporal ensembling", self.out / "eval" / f"{st}_ensemble",
                             ["--n-action-steps", "1", "--temporal-ensemble-coeff", str(ENSEMBLE_COEFF)]))
        return runs

    def eval(self) -> None:
        c = self.cfg
        for k in range(1, c.dagger_rounds + 1):
            self.module_errors(f"dagger_{k}")
        for name, stage, out, extra in self.eval_runs():
            if not extra and not c.eval_chunks:
                continue
            ckpt = self.train_dir(stage.split(",")[0]) / "checkpoints" / "last" / "pretrained_model"
            self.run(name, [self.mdata, "eval", "--policy", str(ckpt), "--robot", c.robot,
                            "--episodes-per-task", str(c.eval_episodes_per_task), "--seed", str(c.eval_seed),
                            "--instructions", "eval", *extra, "--workers", str(c.workers), "--resume",
                            "--out", str(out), "--quiet"],
                     done=out / "results.json")
            self.state[name]["results"] = str(out / "results.json")
            self.log.save()

    def report(self) -> None:
        md, js = write_report(self, Path(self.cfg.results))
        echo(f"wrote {md} and {js}")

    def ship(self) -> None:
        src = self.train_dir(self.cfg.shipped_stage) / "checkpoints" / "last" / "pretrained_model"
        if not (src / "config.json").exists():
            raise ConfigError(f"no checkpoint of {self.cfg.shipped_stage} at {src}; run the train (and dagger) steps first")
        dst = Path(self.cfg.ship_to)
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("eval"))
        if self.cfg.ship_ensemble:  # what `modattn-data eval --policy <ship_to>` and lerobot-eval then play
            config_file = dst / "config.json"
            config = json.loads(config_file.read_text())
            config.update(n_action_steps=1, temporal_ensemble_coeff=ENSEMBLE_COEFF)
            config_file.write_text(json.dumps(config, indent=4) + "\n")
        write_checkpoint_readme(self, dst)
        echo(f"copied {src} to {dst}")


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def collect(exp: Experiment) -> dict:
    """Every figure of the run, from the files its steps wrote."""
    info = _read_json(exp.data / "meta" / "info.json") or {}
    runs = exp.eval_runs(every_ensemble=True)
    # The final stage's evaluation: as trained, else with temporal ensembling (--eval-chunks false);
    # `shipped`: the shipped stage's, with the action execution `ship` writes into the checkpoint.
    def of_stage(stage: str) -> dict:
        return {("ensemble" in name): _read_json(out / "results.json") for name, label, out, _ in runs
                if label.split(",")[0] == stage}

    finals = of_stage(exp.cfg.stages()[-1])
    ev = finals.get(False) or finals.get(True)
    shipped = of_stage(exp.cfg.shipped_stage).get(bool(exp.cfg.ship_ensemble))
    stages = []
    for name, label, out, extra in runs:
        res = _read_json(out / "results.json")
        if res:
            stages.append({"step": name, "checkpoint": label, "command": exp.state.get(name, {}).get("command"),
                           "action_execution": res["summary"].get("action_execution"),
                           **{k: res["summary"].get(k) for k in ("episodes", "successes", "success_rate", "success_ci95",
                                                                 "failures", "TAR3D_cm", "EE3D_cm", "DISP_cm", "seconds")},
                           "tasks": {t: {k: g[k] for k in ("episodes", "successes", "success_rate", "success_ci95")}
                                     for t, g in res["summary"]["tasks"].items()}})
    rounds = exp.cfg.dagger_rounds
    offline = _read_json(exp.heldout_result(f"dagger_{rounds}" if rounds else "base"))
    summary = ev["summary"] if ev else None
    closed = {k: summary.get(k) for k in ("TAR3D_cm", "EE3D_cm", "DISP_cm", "LANG_acc")} if summary else {}
    off_cm = {k: 100 * offline[f"{k}_err_m"] for k in ("TAR3D", "EE3D", "DISP") if offline and f"{k}_err_m" in offline}
    return {
        "config": {k: v for k, v in vars(exp.cfg).items() if k not in ("ship_to", "results", "step", "out")},
        "commit": git_commit(),
        "machine": machine(),
        "steps": exp.state,
        "recording": {"episodes": info.get("total_episodes"), "frames": info.get("total_frames"),
                      "camera_size": exp.cfg.camera_size, "noise": exp.cfg.noise},
        "eval": summary,
        "shipped_stage": exp.cfg.shipped_stage,
        "shipped_eval": shipped["summary"] if shipped else None,
        "eval_stages": stages,
        "offline_heldout": offline,
        "closed_vs_offline_TAR3D": (closed.get("TAR3D_cm") / off_cm["TAR3D"]) if closed.get("TAR3D_cm") and off_cm.get("TAR3D") else None,
        "offline_cm": off_cm,
        "refresh": refresh_facts(exp),
    }


def refresh_facts(exp: Experiment) -> dict | None:
    """What --refresh-task replaced: the task, the round, the stale episodes left out from then on,
    the new demonstrations recorded."""
    c = exp.cfg
    if not c.refresh_task or dataset_info(exp.round_data(c.refresh_round - 1)) is None:
        return None
    fresh = dataset_info(exp.refresh_data(c.refresh_round))
    return {"task": c.refresh_task, "round": c.refresh_round, "stale_episodes_left_out": len(exp.stale_episodes()),
            "new_demonstrations": fresh["total_episodes"] if fresh else None}


def refresh_lines(refresh: dict | None) -> list[str]:
    """The report's sentence on --refresh-task (none without it)."""
    if not refresh:
        return []
    return [f"Round {refresh['round']} replaced the {refresh['stale_episodes_left_out']} {refresh['task']} episodes recorded "
            f"before it (labelled by an earlier expert) with {refresh['new_demonstrations']} new demonstrations "
            f"(`--refresh-task {refresh['task']} --refresh-round {refresh['round']}`); from that round on training leaves "
            "the old ones out (`--dataset.episodes`)."]


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def write_report(exp: Experiment, results_dir: Path) -> tuple[Path, Path]:
    data = collect(exp)
    results_dir.mkdir(parents=True, exist_ok=True)
    js = results_dir / "cpu_scale.json"
    js.write_text(json.dumps(data, indent=2) + "\n")
    c, ev = exp.cfg, data["eval"]
    cm = lambda v: "n/a" if v is None else f"{v:.2f} cm"  # noqa: E731
    lines = [
        "# Closed loop at CPU scale: Panda, small preset",
        "",
        f"Written by `python experiments/cpu_scale.py --step report` (commit {data['commit']}, {data['machine']}).",
        f"Recording: {data['recording']['episodes']} episodes, {data['recording']['frames']} frames at "
        f"{c.camera_size} px, `--noise {c.noise}`, seed {c.seed}. Training: ModAttn small preset, {c.steps} steps of "
        f"batch {c.batch_size}, cosine schedule from lr {c.lr}. DAgger rounds: {c.dagger_rounds}.",
        *refresh_lines(data.get("refresh")),
        "",
        "## Steps",
        "",
        "| step | wall time | code (commit) | command |",
        "| --- | --- | --- | --- |",
    ]
    for name, st in data["steps"].items():
        secs = st.get("seconds")
        lines.append(f"| {name} | {'n/a' if secs is None else f'{secs / 60:.1f} min'} | {st.get('commit', 'n/a')} | "
                     f"`{shown(st.get('command', ''))}` |")
    if ev:
        lo, hi = ev["success_ci95"]
        lines += ["", f"## Closed loop ({ev['episodes']} episodes: new layouts, held-out phrasings, eval seed {c.eval_seed})", "",
                  "| task | success | 95% interval | failures | TAR3D | EE3D | DISP |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for task, g in ev["tasks"].items():
            fails = ", ".join(f"{k} {v}" for k, v in g["failures"].items() if v) or "none"
            lines.append(f"| {task} | {g['successes']}/{g['episodes']} ({_pct(g['success_rate'])}) | "
                         f"{_pct(g['success_ci95'][0])}–{_pct(g['success_ci95'][1])} | {fails} | "
                         f"{cm(g.get('TAR3D_cm'))} | {cm(g.get('EE3D_cm'))} | {cm(g.get('DISP_cm'))} |")
        fails = ", ".join(f"{k} {v}" for k, v in ev["failures"].items() if v) or "none"
        lines.append(f"| **all** | **{ev['successes']}/{ev['episodes']} ({_pct(ev['success_rate'])})** | {_pct(lo)}–{_pct(hi)} | "
                     f"{fails} | {cm(ev.get('TAR3D_cm'))} | {cm(ev.get('EE3D_cm'))} | {cm(ev.get('DISP_cm'))} |")
        lines += ["", "Targets: overall ≥ 60%, each task ≥ 40% (the paper: 82.4% with 1600 demonstrations on a GPU)."]
    if len(data["eval_stages"]) > 1:
        lines += ["", "## Recipe stages (the same evaluation episodes)", "",
                  "| checkpoint | action execution | success | 95% interval | pick | push | putdown | TAR3D |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for st in data["eval_stages"]:
            ae = st.get("action_execution") or {}
            how = (f"ensemble, coeff {ae['temporal_ensemble_coeff']}" if ae.get("temporal_ensemble_coeff") is not None
                   else f"chunks of {ae.get('n_action_steps')}")
            per = [f"{st['tasks'][t]['successes']}/{st['tasks'][t]['episodes']}" if t in st["tasks"] else "–"
                   for t in ("pick", "push", "putdown")]
            lines.append(f"| {st['checkpoint']} | {how} | {st['successes']}/{st['episodes']} ({_pct(st['success_rate'])}) | "
                         f"{_pct(st['success_ci95'][0])}–{_pct(st['success_ci95'][1])} | " + " | ".join(per)
                         + f" | {cm(st.get('TAR3D_cm'))} |")
        lines += ["", "Commands: the eval rows of the steps table."]
    sh = data["shipped_eval"]
    lines += ["", f"Shipped by the `ship` step: the {data['shipped_stage']} checkpoint"
              + (" with temporal ensembling in its config.json" if c.ship_ensemble else "")
              + (f", {sh['successes']}/{sh['episodes']} ({_pct(sh['success_rate'])}) above" if sh else "") + "."]
    off = data["offline_cm"]
    if off:
        lines += ["", f"## Module errors: closed loop against held-out recorded frames ({c.heldout_episodes} new episodes)", "",
                  "| module | held-out recorded frames | closed loop |", "| --- | --- | --- |"]
        for k in ("TAR3D", "EE3D", "DISP"):
            lines.append(f"| {k} | {cm(off.get(k))} | {cm(ev.get(f'{k}_cm') if ev else None)} |")
        if data["closed_vs_offline_TAR3D"]:
            lines.append(f"\nClosed-loop TAR3D is {data['closed_vs_offline_TAR3D']:.1f}× the held-out figure (target: within 2×).")
    md = results_dir / "cpu_scale.md"
    md.write_text("\n".join(lines) + "\n")
    return md, js


def write_checkpoint_readme(exp: Experiment, dst: Path) -> None:
    data = collect(exp)
    c, ev = exp.cfg, data["shipped_eval"]
    step_commit = lambda name: exp.state.get(name, {}).get("commit", "n/a")  # noqa: E731
    lines = [
        "# panda_small: ModAttn, small preset, trained on the CPU",
        "",
        f"Trained by `python experiments/cpu_scale.py --out runs/cpu_scale` on {data['recording']['episodes']} "
        f"Panda demonstrations of all three tasks ({data['recording']['frames']} frames, {c.camera_size} px, "
        f"`--noise {c.noise}`, recording seed {c.seed}), recorded (code of commit {step_commit('record')}) and "
        f"labelled (commit {step_commit('label')}) by:",
        "",
        "    " + shown(exp.state.get("record", {}).get("command", "n/a")),
        "    " + shown(exp.state.get("label", {}).get("command", "n/a")),
        "",
        f"and trained (commit {step_commit('train')}) with:",
        "",
        "    " + shown(exp.state.get("train", {}).get("command", "n/a")),
        "",
    ]
    for k in range(1, c.stages().index(c.shipped_stage) + 1):  # the rounds up to the shipped stage
        upgrades = sorted(n for n in exp.state if n.startswith(f"dagger_{k}_upgrade_"))
        names = [f"dagger_{k}_record", f"dagger_{k}_refresh_record", "upgrade" if k == 1 else None, *upgrades,
                 f"dagger_{k}_merge", f"dagger_{k}_label", f"dagger_{k}_train"]
        cmds = [shown(exp.state[n]["command"]) for n in names if n and "command" in exp.state.get(n, {})]
        refresh = data.get("refresh")
        lines += [f"DAgger round {k} (commit {step_commit(f'dagger_{k}_record')}): the previous checkpoint drove "
                  f"{c.dagger_episodes} episodes with the expert labelling every frame (beta {c.dagger_beta}); "
                  "they were merged into the recordings so far, labelled, and training went on:", "",
                  *(refresh_lines(refresh) + [""] if refresh and k == refresh["round"] else []),
                  *("    " + cmd for cmd in cmds), ""]
    if c.ship_ensemble:
        lines += [f"Its config.json plays the actions with ACT's temporal ensembling (`n_action_steps` 1, "
                  f"`temporal_ensemble_coeff` {ENSEMBLE_COEFF}); it was trained with chunks of {c.n_action_steps}, "
                  f"which `--n-action-steps {c.n_action_steps}` restores for one evaluation.", ""]
    lines += [
        "Evaluate it on layouts of your own (any `--seed`):",
        "",
        "    modattn-data eval --policy checkpoints/panda_small --robot panda --seed 7",
        "",
    ]
    if ev:
        lo, hi = ev["success_ci95"]
        lines += [f"On {ev['episodes']} evaluation episodes (eval seed {c.eval_seed}, held-out phrasings), as shipped, it succeeded in "
                  f"{ev['successes']} ({_pct(ev['success_rate'])}, 95% interval {_pct(lo)}–{_pct(hi)}); per task: "
                  + ", ".join(f"{t} {g['successes']}/{g['episodes']}" for t, g in ev["tasks"].items())
                  + ". docs/results/cpu_scale.md has the full table.", ""]
    (dst / "README.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(CpuScaleConfig, argv, prog="python experiments/cpu_scale.py")
    cfg.validate()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    exp = Experiment(cfg)
    steps = STEPS if cfg.step == "all" else (cfg.step,)
    for name in steps:
        if name == "dagger" and cfg.dagger_rounds == 0:
            continue
        getattr(exp, f"{name}_step" if name in ("heldout", "train") else name)()
    return 0


if __name__ == "__main__":
    sys.exit(run_command("python experiments/cpu_scale.py", main))
