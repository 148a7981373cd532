"""Transfer to another robot (paper Fig. "transfer"): ModAttn trained on Kinova3, fine-tuned on UR5e
(and Panda) with k demonstrations, against BC-Z fine-tuned the same way and ModAttn from scratch.

    python experiments/transfer.py --out runs/transfer                    # every step, cpu scale
    python experiments/transfer.py --dry-run                              # the commands, and the time estimate
    python experiments/transfer.py --step finetune --targets ur5e --demos 80 160
    python experiments/transfer.py --targets ur5e,panda --demos 80,160,240,320   # the paper's grid
    python experiments/transfer.py --scale paper --out runs/transfer_paper       # GPU
    python experiments/transfer.py --demos 240 --source-modattn checkpoints/kinova3_modattn_small \
        --source-bcz checkpoints/kinova3_bcz_small                                # the shipped sources

Methods (``--methods``, default all three), for each target robot and each k of ``--demos``:

* ``modattn_finetune`` — the source ModAttn checkpoint (``--policy.path``) fine-tuned on the first k
  target demonstrations with LANG, TAR2D and TAR3D frozen, as the paper does
  (``--policy.freeze_modules=["LANG","TAR2D","TAR3D"]``); EE2D, EE3D, DISP, CTRL, the image and
  language encoders and the joint encoder (PROPRIO) are trained. The curriculum restarts at its
  first module that is not frozen.
* ``bcz_finetune`` — the source BC-Z checkpoint fine-tuned on the same demonstrations, the whole
  network trained (BC-Z has no modules to freeze).
* ``modattn_scratch`` — ModAttn trained from a fresh initialisation on the same demonstrations (no
  freeze or re-initialisation flags).

The joint encoder: by default both fine-tunes pass ``--policy.reinit_modules=["PROPRIO"]``, so the
target robot's joint encoder starts from a fresh initialisation also when its joint count equals the
source's (Kinova3 → Panda, 7 joints each: the same size, other joints). ``--keep-proprio`` drops the
flag: the source's joint encoder is then kept where the sizes match. Where they differ (Kinova3 →
UR5e, 8 → 7 state entries, joints + gripper) the encoder is re-created for the new size whatever the
option (the policies do that when ``observation.state`` changes size).

Steps (``--step``: record, label, source, finetune, scratch, eval, report or all; and ship), each a real
command whose output goes to ``<out>/logs/<name>.log`` and whose command line, wall time and commit
go to ``<out>/steps.json``; a step whose result exists is skipped, an interrupted one continues
(``record --resume``, ``lerobot-train --config_path=…/train_config.json --resume=true``,
``modattn-data eval --resume``):

* record   — ``modattn-data record --task all --noise dart``: ``--episodes`` source demonstrations
             (seed ``--seed``) and ``--target-episodes`` per target robot (seed ``--target-seed``);
             the k-demonstration sets are the first k episodes of the target recording
             (``lerobot-train --dataset.episodes=[0,…,k-1]``), so the smaller sets are inside the larger;
             a larger ``--demos`` later extends the recording (``--resume``);
* label    — ``modattn-data label`` of each recording (again, when the recording was extended);
* source   — ``lerobot-train`` of ModAttn and BC-Z on the source recording (``--steps``);
* finetune — per target and k: the two fine-tunes (``--finetune-steps``);
* scratch  — per target and k: ModAttn from scratch (``--scratch-steps``);
* eval     — ``modattn-data eval`` of every checkpoint on its robot, ``--eval-episodes-per-task`` per
             task, held-out phrasings, seed ``--eval-seed`` (every method on a robot plays the same
             episodes), ``--eval-workers`` processes; with ``--eval-source`` (default) also the two
             source policies on the source robot, the reference for the fine-tunes;
* report   — ``transfer.md``, ``transfer.json`` and ``transfer.png`` in ``--results`` (default
             docs/results): per (method, robot, k) the success with its Wilson 95% interval, per
             task, the module errors (TAR3D, EE3D, DISP in cm; ModAttn only), failure categories; the
             commands, commit and machine; the figure: success against demonstrations, one line per
             method, one panel per target robot, the intervals as bars. Written only from results
             files that exist; otherwise an error names the missing files and the commands that make
             them;
* ship     — (not part of ``all``) copies the source checkpoints this run trained to ``--ship-to``
             (default the repository's ``checkpoints/``) as ``<source>_<type>_<preset>``, e.g.
             ``checkpoints/kinova3_modattn_small``, each with a README naming the recording, labelling
             and training commands, their commits and the source evaluation.

With ``all`` the steps run point by point (the trainings of a (robot, k), then their evaluations), so
an interrupted run has whole points to report.

Source checkpoints given (``--source-modattn PATH``, ``--source-bcz PATH``: a ``pretrained_model``
folder of that policy type trained on the source robot, such as the shipped
``checkpoints/kinova3_modattn_small`` and ``checkpoints/kinova3_bcz_small``, which this script's
source step trained) are fine-tuned from as they are: their source training is not run, nor the
source recording and labelling when every source the chosen methods need is given. The source
evaluations still run, on the given checkpoints.

A curve in several runs: the report keeps the points of the ``transfer.json`` already in
``--results`` that the run does not have itself, where that report's settings are this run's (the
recordings' seeds and sizes, the training and evaluation settings; ``POINT_SETTINGS``) and its source
checkpoints are the same files (their SHA-256). The report names the run and commit each kept point
comes from. ``--keep-previous false`` writes this run's points alone.

Scales (every number can be overridden by its option):

===================== ============================== ==========================================
                      ``--scale cpu`` (default)      ``--scale paper``
===================== ============================== ==========================================
presets, image size   small, 128 px                  paper, 224 px
source demonstrations 400 DART episodes              1600 (the paper trained on 1600)
target robots         ur5e                           ur5e, panda
target demonstrations 320 recorded; k = 80, 160,     400 recorded (the paper's); k = 80, 160,
                      240, 320                       240, 320
training steps        source 4000, fine-tune 1500,   source 30000, fine-tune 10000, scratch
                      scratch 4000 (batch 32)        30000 (batch 32)
curriculum stage      300 steps at most              1000 steps at most
evaluation            15 episodes per task           50 episodes per task
device                cpu                            cuda
===================== ============================== ==========================================

Both scales: cosine schedule from lr ``--lr`` (``--finetune-lr`` for the fine-tunes), images shifted
at random by up to ``--augment-shift`` of their side and ``--n-action-steps`` actions of each chunk
played per prediction (set at the source and scratch trainings; a fine-tune keeps its source's).
The evaluations play those chunks; ``--eval-ensemble-coeff 0.01`` plays every evaluated policy's
actions with ACT's temporal ensembling instead (into ``…_ensemble0.01`` evaluation folders; what it
changed on Panda: docs/results/README.md, transfer section).
The paper does not give its step counts or evaluation sizes; the paper scale's are this script's
choice.

What the cpu scale cuts, to fit about ten hours on 2 CPU cores: the Panda target (the paper's
second; ``--targets ur5e,panda`` restores it — UR5e is kept as the case where the joint count
changes), the source recording (400 demonstrations for the paper's 1600), the evaluation (15 episodes
per task and point, 45 per point, so the intervals are wide), and the fine-tunes'
length (1500 steps, against 4000 for the source and the scratch trainings). ``--dry-run`` prints the
time of each step estimated from rates measured on 2 otherwise idle cores (recording ≈ 3.5 s an
episode with 2 workers; 4000 training steps at batch 32 in ≈ 22 min for ModAttn's small preset and
≈ 20 min for BC-Z's; evaluation of 90 episodes ≈ 8 min with 2 workers), with no allowance for
labelling. For the defaults it prints 4.8 hours (record 0.7 h, source 0.7 h,
finetune 1.0 h, scratch 1.5 h, eval 0.9 h); for the full grid (``--targets ur5e,panda``)
8.4 hours. Beside other work the same steps took up to twice as long (the Panda recording 43 min,
a ModAttn training 32 min, in experiments/cpu_scale.py's run). The paper
scale's time is not estimated (the rates are the CPU's).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shlex
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))

from experiments.common import (  # noqa: E402
    MODULES, TASKS, TRAIN_ENV, ScaledConfig, StepLog, check_at_least, check_results, dataset_info, eval_cmd, git_commit,
    json_list, machine, resume_train_cmd, shown, shown_steps, tracking_off,
)
from modattn_data.cli import echo, run_command  # noqa: E402
from modattn_data.config import parse_config  # noqa: E402
from modattn_data.errors import ConfigError  # noqa: E402
from modattn_data.runner import bin_path  # noqa: E402

logger = logging.getLogger("modattn.experiments.transfer")

STEPS = ("record", "label", "source", "finetune", "scratch", "eval", "report", "ship")
# The modules a ModAttn fine-tune freezes, following the paper.
FROZEN = ("LANG", "TAR2D", "TAR3D")
# The joint encoder's name for reinit_modules (ModAttn: configuration_modattn.ENCODER_GROUPS; BC-Z:
# configuration_bcz.REINIT_GROUPS).
PROPRIO = "PROPRIO"
LIST_OPTIONS = ("targets", "demos", "methods")
# The settings that make two runs' points of one curve: a point of an earlier report is kept beside
# this run's only where the earlier run had these settings too (workers and paths may differ).
POINT_SETTINGS = ("scale", "source", "noise", "camera_size", "episodes", "seed", "target_seed", "steps", "finetune_steps",
                  "scratch_steps", "batch_size", "lr", "finetune_lr", "curriculum_max_steps", "augment_shift",
                  "n_action_steps", "keep_proprio", "train_seed", "eval_seed", "eval_episodes_per_task", "max_steps",
                  "eval_ensemble_coeff")

# Rates measured on 2 otherwise idle CPU cores at the cpu scale (the Panda run of
# `python experiments/compare.py --out runs/compare`, its steps.json), for --dry-run's estimate.
RECORD_S_PER_EPISODE = 1404 / 400  # 400 DART episodes in 1404 s with 2 workers (39779 frames, ≈ 28 frames/s)
TRAIN_STEPS_PER_S = {"modattn": 4000 / 1309, "bcz": 4000 / 1196}  # small presets, batch 32, 128 px, start-up included
EVAL_S_PER_EPISODE = 470 / 90  # 90 episodes in 455–487 s with 2 workers (most fail and run to the step cap)


@dataclass(frozen=True)
class Method:
    title: str
    policy_type: str
    # the source checkpoint it starts from (a policy type trained on the source robot), or None
    init: str | None


METHODS: dict[str, Method] = {
    "modattn_finetune": Method("ModAttn, fine-tuned", "modattn", "modattn"),
    "bcz_finetune": Method("BC-Z, fine-tuned", "bcz", "bcz"),
    "modattn_scratch": Method("ModAttn, from scratch", "modattn", None),
}
SOURCE_TITLES = {"modattn": "ModAttn", "bcz": "BC-Z"}

SCALES: dict[str, dict] = {
    "cpu": {"preset": "small", "camera_size": 128, "episodes": 400, "target_episodes": None, "targets": ["ur5e"],
            "demos": [80, 160, 240, 320], "steps": 4000, "finetune_steps": 1500, "scratch_steps": 4000,
            "batch_size": 32, "num_workers": 2, "save_freq": 1000, "curriculum_max_steps": 300,
            "eval_episodes_per_task": 15, "device": "cpu"},
    "paper": {"preset": "paper", "camera_size": 224, "episodes": 1600, "target_episodes": 400,
              "targets": ["ur5e", "panda"], "demos": [80, 160, 240, 320], "steps": 30000, "finetune_steps": 10000,
              "scratch_steps": 30000, "batch_size": 32, "num_workers": 8, "save_freq": 5000,
              "curriculum_max_steps": 1000, "eval_episodes_per_task": 50, "device": "cuda"},
}
SCALED = tuple(SCALES["cpu"])


@dataclass
class TransferConfig(ScaledConfig):
    """Train on one robot, fine-tune onto others with few demonstrations; see the module docstring.
    The report goes to --results (transfer.md, transfer.json, transfer.png); --step: all, record,
    label, source, finetune, scratch, eval or report; --dry-run also prints the time estimate.
    --steps and --episodes: the source trainings and the source recording."""

    out: str = "runs/transfer"
    # The robot the source policies are trained on.
    source: str = "kinova3"
    # Robots to transfer to (default: the scale's): ur5e, panda, ... (space- or comma-separated).
    targets: list[str] | None = None
    # Target demonstrations per fine-tune (default: the scale's): the first k episodes of the target recording.
    demos: list[int] | None = None
    # A subset of modattn_finetune, bcz_finetune, modattn_scratch (default: all three).
    methods: list[str] | None = None
    # Keep the source's joint encoder where the joint counts match (default: re-initialise it).
    keep_proprio: bool = False
    # Evaluate the source policies on the source robot too (the reference of the figure).
    eval_source: bool = True
    # Override the scale's numbers (None: the scale's).
    finetune_steps: int | None = None
    scratch_steps: int | None = None  # default: the scale's (= the source's)
    target_episodes: int | None = None  # per target robot (cpu default: the largest --demos)
    seed: int = 0  # the source recording's
    target_seed: int = 1  # the target recordings'
    train_seed: int = 0  # lerobot-train --seed
    eval_seed: int = 0
    # Play the evaluated policies' actions with ACT's temporal ensembling at this coefficient
    # (`modattn-data eval --n-action-steps 1 --temporal-ensemble-coeff X`; 0.01 is what
    # checkpoints/panda_small ships with) instead of the chunks each checkpoint was trained with.
    eval_ensemble_coeff: float | None = None
    finetune_lr: float | None = None  # default: --lr
    # Fine-tune from these source checkpoints (pretrained_model folders trained on --source) instead
    # of training them; e.g. checkpoints/kinova3_modattn_small and checkpoints/kinova3_bcz_small.
    source_modattn: str | None = None
    source_bcz: str | None = None
    # The report keeps the earlier points of the transfer.json in --results made with the same settings.
    keep_previous: bool = True
    # Where --step ship puts the source checkpoints (<source>_<type>_<preset> folders).
    ship_to: str = str(ROOT / "checkpoints")

    def resolve(self) -> TransferConfig:
        """A copy with every option checked and every None filled from the scale."""
        from modattn_data.sim.robots import supported_robot

        self.check_scale_and_step(STEPS, SCALES)
        scale = SCALES[self.scale]
        filled = {k: scale[k] if getattr(self, k) is None else getattr(self, k) for k in SCALED if k != "preset"}
        source = supported_robot(self.source).name
        targets = [supported_robot(t).name for t in filled["targets"]]
        if not targets:
            raise ConfigError("--targets needs at least one robot (e.g. --targets ur5e)")
        if len(set(targets)) != len(targets):
            raise ConfigError(f"--targets names a robot twice: {' '.join(targets)}")
        if source in targets:
            raise ConfigError(f"--targets names the source robot {source}: the policies are transferred onto other robots")
        methods = list(METHODS) if self.methods is None else list(self.methods)
        unknown = [m for m in methods if m not in METHODS]
        if unknown or not methods:
            raise ConfigError(f"unknown method{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                              f"valid methods: {', '.join(METHODS)}" if unknown else
                              f"--methods needs at least one method; valid methods: {', '.join(METHODS)}")
        if len(set(methods)) != len(methods):
            raise ConfigError(f"--methods names a method twice: {' '.join(methods)}")
        demos = list(filled["demos"])
        if not demos:
            raise ConfigError("--demos needs at least one number of target demonstrations (e.g. --demos 80 160)")
        if any(k < 1 for k in demos) or len(set(demos)) != len(demos):
            raise ConfigError(f"--demos must be distinct numbers >= 1, got {' '.join(map(str, demos))}")
        demos.sort()
        if filled["target_episodes"] is None:
            filled["target_episodes"] = demos[-1]
        if demos[-1] > filled["target_episodes"]:
            raise ConfigError(f"--demos {demos[-1]} is more than the {filled['target_episodes']} demonstrations recorded "
                              f"per target robot (--target-episodes): pass --target-episodes {demos[-1]} or smaller --demos")
        check_at_least({k: filled[k] for k in ("steps", "finetune_steps", "scratch_steps", "batch_size", "save_freq",
                                               "curriculum_max_steps", "camera_size", "episodes", "target_episodes",
                                               "eval_episodes_per_task")}, 1)
        check_at_least({"num_workers": filled["num_workers"]}, 0)
        check_at_least({k: getattr(self, k) for k in ("workers", "eval_workers", "max_steps")}, 1)
        if self.eval_ensemble_coeff is not None and not self.eval_ensemble_coeff >= 0:
            raise ConfigError(f"--eval-ensemble-coeff must be >= 0 (ACT's temporal ensembling weight), "
                              f"got {self.eval_ensemble_coeff}")
        for name in ("lr", "finetune_lr"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value}")
        filled.update(targets=targets, demos=demos)
        given = {f"source_{t}": given_source(getattr(self, f"source_{t}"), t, source)
                 for t in SOURCE_TITLES if getattr(self, f"source_{t}") is not None}
        return dataclasses.replace(self, source=source, methods=methods,
                                   finetune_lr=self.lr if self.finetune_lr is None else self.finetune_lr, **given, **filled)


def given_source(path: str, policy_type: str, robot: str) -> str:
    """The absolute path of a source checkpoint given with --source-<type>, checked: a pretrained_model
    folder of that policy type whose observation.state is the source robot's."""
    option = f"--source-{policy_type}"
    folder = Path(path).expanduser().resolve()
    config = folder / "config.json"
    if not config.is_file():
        raise ConfigError(f"{option} {path}: no config.json there; give a pretrained_model folder (e.g. "
                          f"checkpoints/{robot}_{policy_type}_small, or <training output>/checkpoints/last/pretrained_model)")
    cfg = json.loads(config.read_text())
    if cfg.get("type") != policy_type:
        raise ConfigError(f"{option} {path} is a {cfg.get('type')!r} checkpoint; {option} takes a {policy_type} one")
    state = cfg.get("input_features", {}).get("observation.state", {}).get("shape")
    if state is not None and list(state) != [state_size(robot)]:
        raise ConfigError(f"{option} {path} was trained on {state[0]} state entries; the source robot {robot} has "
                          f"{state_size(robot)} (its joints + the gripper): give a checkpoint trained on {robot}, "
                          "or pass --source with the robot it was trained on")
    return str(folder)


def file_sha256(path: Path) -> str | None:
    """The SHA-256 of a file (None where there is none)."""
    import hashlib

    if not path.is_file():
        return None
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass
class Job:
    kind: str  # the step it belongs to (record, label, source, finetune, scratch, eval)
    name: str  # its log's name and its key in steps.json
    done: Path  # its result: the job is skipped when this exists
    robot: str
    method: str | None = None  # finetune / scratch / eval: a METHODS key, or "source_<type>"
    demos: int | None = None
    env: dict | None = None


def recorded_episodes(root: Path) -> int:
    info = dataset_info(root)
    return int(info["total_episodes"]) if info else 0


def robot_title(name: str) -> str:
    from modattn_data.sim.robots import robot_info

    return robot_info(name).robosuite_name


def state_size(name: str) -> int:
    """observation.state entries of a robot: its arm joints + the gripper."""
    from modattn_data.sim.robots import robot_info

    return robot_info(name).arm_dof + 1


class Transfer:
    """The paths and commands of a transfer run (nothing is written until `run` is called)."""

    def __init__(self, cfg: TransferConfig, argv: list[str] | None = None):
        self.cfg = cfg  # resolved
        self.argv = list(argv) if argv is not None else None
        self.out = Path(cfg.out).resolve()
        self.mdata = bin_path("modattn-data")
        self.log = StepLog(self.out)

    @property
    def state(self) -> dict:
        """steps.json: what each step ran."""
        return self.log.state

    # -- paths ----------------------------------------------------------------------------------------
    def role(self, robot: str) -> str:
        return "source" if robot == self.cfg.source else "target"

    def raw(self, robot: str) -> Path:
        return self.out / "data" / f"{robot}_{self.role(robot)}"

    def labeled(self, robot: str) -> Path:
        return self.out / "data" / f"{robot}_{self.role(robot)}_labeled"

    def repo_id(self, robot: str) -> str:
        return f"modattn/{robot}_{self.role(robot)}"

    def wanted_episodes(self, robot: str) -> int:
        return self.cfg.episodes if robot == self.cfg.source else self.cfg.target_episodes

    def train_dir(self, robot: str, method: str, demos: int | None = None) -> Path:
        if method.startswith("source_"):
            return self.out / "train" / "source" / method.removeprefix("source_")
        return self.out / "train" / robot / method / f"k{demos}"

    def steps_of(self, method: str) -> int:
        c = self.cfg
        if method.startswith("source_"):
            return c.steps
        return c.scratch_steps if METHODS[method].init is None else c.finetune_steps

    @staticmethod
    def policy_type_of(method: str) -> str:
        """The policy type a job of `method` trains (source_<type> or a METHODS key)."""
        return method.removeprefix("source_") if method.startswith("source_") else METHODS[method].policy_type

    def given(self, method: str) -> Path | None:
        """The checkpoint given for source method `method` (source_<type>), or None where it is trained here."""
        path = getattr(self.cfg, method, None) if method.startswith("source_") else None
        return Path(path) if path else None

    def checkpoint(self, robot: str, method: str, demos: int | None = None) -> Path:
        if (given := self.given(method)) is not None:
            return given
        steps = self.steps_of(method)
        return self.train_dir(robot, method, demos) / "checkpoints" / f"{steps:06d}" / "pretrained_model"

    def execution_suffix(self) -> str:
        """``_ensemble<coeff>`` when --eval-ensemble-coeff is set, else nothing: appended to each
        evaluation's folder and step name, so that an evaluation with the checkpoints' chunks is
        never taken for an ensembled one (nor its log and step record overwritten by one)."""
        coeff = self.cfg.eval_ensemble_coeff
        return "" if coeff is None else f"_ensemble{coeff:g}"

    def eval_dir(self, robot: str, method: str, demos: int | None = None) -> Path:
        """<out>/eval/<robot>/<method>[/k<demos>] and the execution suffix."""
        if method.startswith("source_"):
            return self.out / "eval" / robot / f"{method}{self.execution_suffix()}"
        return self.out / "eval" / robot / method / f"k{demos}{self.execution_suffix()}"

    def eval_step(self, robot: str, method: str, demos: int | None = None) -> str:
        """The evaluation's step name (steps.json, its log): eval_<robot>_<method>[_k<demos>] and the
        execution suffix."""
        k = "" if demos is None else f"_k{demos}"
        return f"eval_{robot}_{method}{k}{self.execution_suffix()}"

    def results_file(self, robot: str, method: str, demos: int | None = None) -> Path:
        return self.eval_dir(robot, method, demos) / "results.json"

    def source_types(self) -> list[str]:
        """The policy types trained on the source robot: those a chosen fine-tune starts from."""
        return [t for t in ("modattn", "bcz") if any(METHODS[m].init == t for m in self.cfg.methods)]

    # -- commands -------------------------------------------------------------------------------------
    def record_cmd(self, robot: str) -> list[str]:
        c = self.cfg
        raw = self.raw(robot)
        seed = c.seed if robot == c.source else c.target_seed
        cmd = [self.mdata, "record", "--robot", robot, "--task", "all", "--episodes", str(self.wanted_episodes(robot)),
               "--root", str(raw), "--repo-id", self.repo_id(robot), "--camera-size", str(c.camera_size),
               "--noise", c.noise, "--workers", str(c.workers), "--seed", str(seed), "--quiet"]
        if raw.exists() or Path(str(raw) + ".shards").exists():
            cmd.append("--resume")  # keep the finished episodes (or extend a smaller recording)
        return cmd

    def label_cmd(self, robot: str) -> list[str]:
        return [self.mdata, "label", "--root", str(self.raw(robot)), "--out", str(self.labeled(robot))]

    def train_cmd(self, robot: str, method: str, demos: int | None = None) -> list[str]:
        """The full lerobot-train command of a training (source, fine-tune or scratch)."""
        c = self.cfg
        steps = self.steps_of(method)
        out_dir = self.train_dir(robot, method, demos)
        policy_type = self.policy_type_of(method)
        init = None if method.startswith("source_") else METHODS[method].init
        cmd = [bin_path("lerobot-train")]
        if init is None:
            cmd += [f"--policy.type={policy_type}", f"--policy.preset={SCALES[c.scale]['preset']}",
                    f"--policy.image_size={c.camera_size}", f"--policy.augment_shift={c.augment_shift}",
                    f"--policy.n_action_steps={c.n_action_steps}"]
        else:
            cmd.append(f"--policy.path={self.checkpoint(c.source, f'source_{init}')}")
            if policy_type == "modattn":
                cmd.append(f"--policy.freeze_modules={json_list(FROZEN)}")
            if not c.keep_proprio:
                cmd.append(f"--policy.reinit_modules={json_list([PROPRIO])}")
        cmd += [f"--dataset.repo_id={self.repo_id(robot)}", f"--dataset.root={self.labeled(robot)}"]
        if demos is not None:
            cmd.append(f"--dataset.episodes=[{','.join(str(i) for i in range(demos))}]")
        lr = c.lr if init is None else c.finetune_lr
        cmd += ["--dataset.video_backend=pyav", f"--policy.device={c.device}", "--policy.push_to_hub=false",
                tracking_off(), "--policy.scheduler=cosine", f"--policy.optimizer_lr={lr}"]
        if policy_type == "modattn":
            cmd.append(f"--policy.curriculum_max_steps={c.curriculum_max_steps}")
        job = method if demos is None else f"{robot}_{method}_k{demos}"
        cmd += [f"--steps={steps}", f"--batch_size={c.batch_size}", f"--num_workers={c.num_workers}",
                f"--save_freq={min(c.save_freq, steps)}", f"--log_freq={max(1, min(200, steps // 20))}",
                f"--seed={c.train_seed}", f"--output_dir={out_dir}", f"--job_name=transfer_{job}"]
        return cmd

    def resume_cmd(self, robot: str, method: str, demos: int | None = None) -> list[str] | None:
        """lerobot-train --resume when the training's output folder holds a checkpoint, else None."""
        return resume_train_cmd(self.train_dir(robot, method, demos), self.steps_of(method), bin_path("lerobot-train"))

    def eval_cmd(self, robot: str, method: str, demos: int | None = None) -> list[str]:
        c = self.cfg
        return eval_cmd(self.mdata, self.checkpoint(robot, method, demos), robot,
                        episodes_per_task=c.eval_episodes_per_task, seed=c.eval_seed, workers=c.eval_workers,
                        device=c.device, out=self.eval_dir(robot, method, demos), max_steps=c.max_steps,
                        extra=self.execution_options())

    def execution_options(self) -> tuple[str, ...]:
        """`modattn-data eval`'s action-execution options: none (each checkpoint's own chunks) or
        temporal ensembling with --eval-ensemble-coeff."""
        coeff = self.cfg.eval_ensemble_coeff
        return () if coeff is None else ("--n-action-steps", "1", "--temporal-ensemble-coeff", str(coeff))

    def command(self, job: Job) -> list[str]:
        """The command of `job` as of now (a resume where there is something to resume)."""
        if job.kind == "record":
            return self.record_cmd(job.robot)
        if job.kind == "label":
            return self.label_cmd(job.robot)
        if job.kind == "eval":
            return self.eval_cmd(job.robot, job.method, job.demos)
        return self.resume_cmd(job.robot, job.method, job.demos) or self.train_cmd(job.robot, job.method, job.demos)

    # -- the plan -------------------------------------------------------------------------------------
    def plan(self, step: str) -> list[Job]:
        """Every job `step` runs, in order."""
        c = self.cfg
        sources = [f"source_{t}" for t in self.source_types()]
        trained = [m for m in sources if self.given(m) is None]
        # the source recording is needed only to train a source here
        robots = [c.source, *c.targets] if trained else list(c.targets)
        jobs: list[Job] = []
        if step in ("all", "record"):
            jobs += [Job("record", f"record_{r}", self.raw(r) / "meta" / "info.json", r) for r in robots]
        if step in ("all", "label"):
            jobs += [Job("label", f"label_{r}", self.labeled(r) / "meta" / "info.json", r) for r in robots]
        if step in ("all", "source"):
            jobs += [Job("source", f"train_{m}", self.checkpoint(c.source, m) / "config.json", c.source, m, env=TRAIN_ENV)
                     for m in trained]
        if step in ("all", "eval") and c.eval_source:
            jobs += [Job("eval", self.eval_step(c.source, m), self.results_file(c.source, m), c.source, m)
                     for m in sources]
        for robot in c.targets:
            for k in c.demos:
                for m in c.methods:
                    kind = "finetune" if METHODS[m].init else "scratch"
                    if step in ("all", kind):
                        jobs.append(Job(kind, f"train_{robot}_{m}_k{k}", self.checkpoint(robot, m, k) / "config.json",
                                        robot, m, k, env=TRAIN_ENV))
                if step in ("all", "eval"):
                    jobs += [Job("eval", self.eval_step(robot, m, k), self.results_file(robot, m, k), robot, m, k)
                             for m in c.methods]
        return jobs

    def is_done(self, job: Job) -> bool:
        if job.kind == "record":
            return recorded_episodes(self.raw(job.robot)) >= self.wanted_episodes(job.robot)
        if job.kind == "label":  # a recording extended since (or to be extended by the record step): relabelled
            lab = recorded_episodes(self.labeled(job.robot))
            return lab > 0 and lab >= max(recorded_episodes(self.raw(job.robot)), self.wanted_episodes(job.robot))
        return job.done.exists()

    def _label_is_stale(self, robot: str) -> bool:
        """Whether the labelled copy is of fewer episodes than the recording holds now (the
        recording was extended for a larger --demos or --episodes)."""
        lab = recorded_episodes(self.labeled(robot))
        return 0 < lab < recorded_episodes(self.raw(robot))

    def estimate_s(self, job: Job) -> float:
        """Seconds `job` takes at the rates measured on 2 CPU cores (0 for labelling)."""
        c = self.cfg
        if job.kind == "record":
            return RECORD_S_PER_EPISODE * self.wanted_episodes(job.robot)
        if job.kind == "label":
            return 0.0
        if job.kind == "eval":
            return EVAL_S_PER_EPISODE * c.eval_episodes_per_task * len(TASKS)
        return self.steps_of(job.method) / TRAIN_STEPS_PER_S[self.policy_type_of(job.method)]

    # -- running --------------------------------------------------------------------------------------
    def dry_run(self) -> list[str]:
        jobs = self.plan(self.cfg.step)
        lines = []
        for job in jobs:
            prefix = " ".join(f"{k}={v}" for k, v in (job.env or {}).items())
            lines.append(f"{job.name}{' (done: skipped)' if self.is_done(job) else ''}: "
                         f"{prefix + ' ' if prefix else ''}{shlex.join(self.command(job))}")
        if self.cfg.step in ("all", "report"):
            lines.append(f"report: writes transfer.md, transfer.json and transfer.png in {self.cfg.results}")
        if self.cfg.scale == "cpu":
            lines += ["", "estimated time on 2 idle CPU cores (measured rates; labelling not counted):"]
            by_kind: dict[str, float] = {}
            for job in jobs:
                by_kind[job.kind] = by_kind.get(job.kind, 0.0) + self.estimate_s(job)
            for kind in STEPS:
                if by_kind.get(kind):
                    lines.append(f"  {kind}: {by_kind[kind] / 3600:.1f} h")
            lines.append(f"  all: {sum(by_kind.values()) / 3600:.1f} h")
        return lines

    def run(self) -> list[Path]:
        """Run the jobs of cfg.step; the report's files when it wrote them."""
        c = self.cfg
        for job in self.plan(c.step):
            self._check_inputs(job)
            if job.kind == "label" and self._label_is_stale(job.robot):
                logger.info("%s holds %d episodes, the recording %d: labelling it again", self.labeled(job.robot),
                            recorded_episodes(self.labeled(job.robot)), recorded_episodes(self.raw(job.robot)))
                shutil.rmtree(self.labeled(job.robot))
            # the command is made now: an earlier job may have made what it resumes from
            cmd = self.command(job)
            if job.kind in ("source", "finetune", "scratch"):
                full = self.train_cmd(job.robot, job.method, job.demos)
            else:  # a recording or an evaluation that continues is the same command with --resume
                full = [a for a in cmd if a != "--resume"]
            done = None if (job.kind == "record" and not self.is_done(job)) else job.done
            self.log.run(job.name, cmd, done, job.env, full)
        if c.step in ("all", "report"):
            return list(write_report(collect(self), Path(c.results)))
        if c.step == "ship":
            return self.ship()
        return []

    def ship(self) -> list[Path]:
        """Copy the source checkpoints trained by this run to --ship-to, each with its README."""
        c = self.cfg
        shipped = []
        for t in self.source_types():
            method = f"source_{t}"
            if self.given(method) is not None:
                raise ConfigError(f"the {SOURCE_TITLES[t]} source was given (--source-{t}), not trained by this run: "
                                  "there is nothing of it to ship")
            src = self.checkpoint(c.source, method)
            if not (src / "config.json").exists():
                raise ConfigError(f"no {SOURCE_TITLES[t]} source checkpoint at {src}: run --step source first")
            dst = Path(c.ship_to) / f"{c.source}_{t}_{SCALES[c.scale]['preset']}"
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(src, dst)
            (dst / "README.md").write_text(self.checkpoint_readme(t, dst))
            shipped.append(dst)
        return shipped

    def checkpoint_readme(self, policy_type: str, dst: Path) -> str:
        """What a shipped source checkpoint is: its data, the commands that made it, its evaluation."""
        c = self.cfg
        method, title, robot = f"source_{policy_type}", SOURCE_TITLES[policy_type], robot_title(c.source)
        st = self.state
        info = dataset_info(self.raw(c.source)) or {}
        cmd = lambda name: shown(st.get(name, {}).get("command", "n/a"))  # noqa: E731
        commit = lambda name: st.get(name, {}).get("commit", "n/a")  # noqa: E731
        here = shown(str(dst))
        preset = SCALES[c.scale]["preset"]
        other = [f"--source-{t} {shown(str(Path(c.ship_to) / f'{c.source}_{t}_{preset}'))}"
                 for t in self.source_types() if t != policy_type]
        lines = [
            f"# {dst.name}: {title}, {preset} preset, trained on {robot}",
            "",
            f"The source policy of `experiments/transfer.py`: trained by its source step "
            f"(`python experiments/transfer.py --out {shown(str(self.out))}`) on {_n(info.get('total_episodes'))} {robot} "
            f"demonstrations of all three tasks ({_n(info.get('total_frames'))} frames, {c.camera_size} px, "
            f"`--noise {c.noise}`, recording seed {c.seed}), recorded (commit {commit(f'record_{c.source}')}) and "
            f"labelled (commit {commit(f'label_{c.source}')}) by:",
            "",
            "    " + cmd(f"record_{c.source}"),
            "    " + cmd(f"label_{c.source}"),
            "",
            f"and trained (commit {commit(f'train_{method}')}) with:",
            "",
            "    " + cmd(f"train_{method}"),
            "",
            f"`model.safetensors` SHA-256: {file_sha256(dst / 'model.safetensors')}.",
            "",
            "Fine-tune it onto another robot as the transfer experiment does (the target robot is recorded, "
            f"labelled and trained on; {robot} is not):",
            "",
            f"    python experiments/transfer.py --out runs/transfer --demos 160 --source-{policy_type} {here} "
            + " ".join(other),
            "",
        ]
        results = self.results_file(c.source, method)
        if results.exists():
            s = json.loads(results.read_text())["summary"]
            lo, hi = s["success_ci95"]
            lines += [f"On {s['episodes']} {robot} evaluation episodes (eval seed {c.eval_seed}, held-out phrasings) it "
                      f"succeeded in {s['successes']} ({_pct(s['success_rate'])}, 95% interval {_pct(lo)}–{_pct(hi)}); "
                      "per task: " + ", ".join(f"{t} {g['successes']}/{g['episodes']}" for t, g in s["tasks"].items())
                      + f"; by (commit {commit(self.eval_step(c.source, method))}):", "", "    " + cmd(self.eval_step(c.source, method)), ""]
        return "\n".join(lines)

    def _check_inputs(self, job: Job) -> None:
        """ConfigError when `job` cannot run (or its existing result is of another run)."""
        if job.kind == "label":
            self._check_label(job.robot)
        elif job.kind == "eval":
            if job.done.exists():
                check_results(job.done, self.expected(job.robot), "transfer")
            elif not (self.checkpoint(job.robot, job.method, job.demos) / "config.json").exists():
                raise ConfigError(f"no checkpoint at {self.checkpoint(job.robot, job.method, job.demos)}: "
                                  f"run --step {self._trained_by(job)} first")
        elif job.kind != "record" and not job.done.exists():
            self._check_training_inputs(job)

    def _trained_by(self, job: Job) -> str:
        if job.method.startswith("source_"):
            return "source"
        return "finetune" if METHODS[job.method].init else "scratch"

    def _check_label(self, robot: str) -> None:
        lab, raw = recorded_episodes(self.labeled(robot)), recorded_episodes(self.raw(robot))
        if not raw:
            raise ConfigError(f"no {robot} recording at {self.raw(robot)}: run --step record first")
        if lab > raw:
            raise ConfigError(f"the labelled {robot} recording {self.labeled(robot)} has {lab} episodes, the recording "
                              f"{raw}: delete {self.labeled(robot)} and run --step label again")

    def _check_training_inputs(self, job: Job) -> None:
        c = self.cfg
        lab = self.labeled(job.robot)
        have = recorded_episodes(lab)
        if not have:
            raise ConfigError(f"no labelled {job.robot} recording at {lab}: run --step record and --step label first")
        wanted = job.demos if job.demos is not None else c.episodes
        if have < wanted:
            what = f"--demos {wanted}" if job.demos is not None else f"--episodes {wanted}"
            raise ConfigError(f"the labelled {job.robot} recording {lab} has {have} episode{'s' if have != 1 else ''}; "
                              f"{what} needs {wanted}: record more (--step record with "
                              f"--{'target-' if job.demos is not None else ''}episodes {wanted}), then --step label")
        if job.kind == "finetune":
            src = self.checkpoint(c.source, f"source_{METHODS[job.method].init}")
            if not (src / "config.json").exists():
                raise ConfigError(f"no source checkpoint at {src}: run --step source first")

    def expected(self, robot: str) -> dict:
        """What a results.json of this run's evaluation on `robot` says about itself."""
        c = self.cfg
        return {"robot": robot, "seed": c.eval_seed, "episodes_per_task": c.eval_episodes_per_task,
                "max_steps": c.max_steps, "instructions": "eval"}


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def point(summary: dict) -> dict:
    """The figures of one evaluation: success with its Wilson 95% interval, per task, module errors."""
    keep = ("episodes", "successes", "success_rate", "success_ci95")
    return {**{k: summary[k] for k in keep},
            "tasks": {t: {k: g[k] for k in keep} for t, g in summary["tasks"].items()},
            **{m: summary.get(m) for m in (*MODULES, "LANG_acc")},
            "failures": {k: v for k, v in summary.get("failures", {}).items() if v},
            "seconds": summary.get("seconds")}


def previous_report(tr: Transfer) -> tuple[dict | None, str | None]:
    """The transfer.json already in --results whose points the report keeps, and, where there is one
    that is not kept, why (None, None: none there, or --keep-previous false)."""
    c = tr.cfg
    path = Path(c.results) / "transfer.json"
    if not c.keep_previous or not path.exists():
        return None, None
    prev = json.loads(path.read_text())
    pc = prev.get("config", {})
    ours = dataclasses.asdict(c)
    diff = [f"{k} {pc.get(k)!r} (this run: {ours[k]!r})" for k in POINT_SETTINGS if pc.get(k) != ours[k]]
    for t, s in prev.get("source", {}).items():
        sha = file_sha256(tr.checkpoint(c.source, f"source_{t}") / "model.safetensors")
        if s.get("sha256") and sha and s["sha256"] != sha:
            diff.append(f"the {SOURCE_TITLES.get(t, t)} source checkpoint (another model.safetensors)")
    if diff:
        return None, f"{path} was made with other settings: {', '.join(diff)}"
    return prev, None


def _run_of(data: dict) -> dict:
    return {"invocation": data["invocation"], "commit": data["commit"]}


def collect(tr: Transfer) -> dict:
    """Every figure of the run, from the results files, with the points an earlier report of the same
    settings has and this run has not (`previous_report`); ConfigError naming the missing ones."""
    c = tr.cfg
    prev, not_kept = previous_report(tr)
    if not_kept:
        logger.info("not keeping the earlier points: %s", not_kept)
    prev_points = {(p["robot"], p["method"], p["demos"]): p for p in (prev or {}).get("points", [])}
    prev_source = (prev or {}).get("source", {})
    prev_run = _run_of(prev) if prev else None
    wanted = [(c.source, f"source_{t}", None) for t in tr.source_types()] if c.eval_source else []
    wanted += [(r, m, k) for r in c.targets for k in c.demos for m in c.methods]
    missing = []
    for robot, method, k in wanted:
        path = tr.results_file(robot, method, k)
        kept = prev_source.get(method.removeprefix("source_")) if k is None else prev_points.get((robot, method, k))
        if path.exists() or kept is not None:
            continue
        line = f"  {path}\n    made by: {shown(shlex.join(tr.eval_cmd(robot, method, k)))}"
        ckpt = tr.checkpoint(robot, method, k)
        if not (ckpt / "config.json").exists():
            env = " ".join(f"{a}={b}" for a, b in TRAIN_ENV.items())
            line += f"\n    which needs the checkpoint {ckpt}, made by: {env} {shown(shlex.join(tr.train_cmd(robot, method, k)))}"
        missing.append(line)
    if missing:
        raise ConfigError(f"cannot write the report: {len(missing)} results file{'s are' if len(missing) > 1 else ' is'} "
                          "missing:\n" + "\n".join(missing)
                          + f"\n(`python experiments/transfer.py --out {shown(str(tr.out))} --step all` with this run's "
                            "options runs what is missing)")
    invocation = (f"python experiments/transfer.py {shlex.join(tr.argv)}" if tr.argv is not None
                  else f"python experiments/transfer.py --scale {c.scale} --out {shown(str(tr.out))}")
    this_run = {"invocation": invocation, "commit": git_commit()}
    source = {}
    for robot, method, k in wanted:
        if k is not None:
            continue
        t = method.removeprefix("source_")
        ckpt = tr.checkpoint(robot, method)
        if tr.results_file(robot, method).exists():
            s = check_results(tr.results_file(robot, method), tr.expected(robot), "transfer")
            source[t] = {"title": SOURCE_TITLES[t], "robot": robot, **point(s), "results": str(tr.results_file(robot, method)),
                         "checkpoint": str(ckpt), "sha256": file_sha256(ckpt / "model.safetensors"), "run": this_run}
    source.update({t: {"run": prev_run, **s} for t, s in prev_source.items() if t not in source})
    points = []
    for robot, method, k in wanted:
        if k is None:
            continue
        if not tr.results_file(robot, method, k).exists():
            continue  # kept from the earlier report, below
        s = check_results(tr.results_file(robot, method, k), tr.expected(robot), "transfer")
        points.append({"method": method, "title": METHODS[method].title, "robot": robot, "demos": k, **point(s),
                       "results": str(tr.results_file(robot, method, k)),
                       "checkpoint": str(tr.checkpoint(robot, method, k)), "run": this_run})
    here = {(p["robot"], p["method"], p["demos"]) for p in points}
    points += [{"run": prev_run, **p} for key, p in prev_points.items() if key not in here]
    points.sort(key=lambda p: (p["robot"], p["demos"], list(METHODS).index(p["method"])))
    targets = list(dict.fromkeys([*c.targets, *(prev["config"]["targets"] if prev else [])]))
    demos = sorted({*c.demos, *(p["demos"] for p in points)})
    recordings = {}
    for robot in (c.source, *targets):
        info = dataset_info(tr.raw(robot))
        if info is None and prev and robot in prev.get("recordings", {}):
            recordings[robot] = {**prev["recordings"][robot], "run": prev_run}
            continue
        info = info or {}
        recordings[robot] = {"role": tr.role(robot), "root": str(tr.raw(robot)), "episodes": info.get("total_episodes"),
                             "frames": info.get("total_frames"), "state_size": state_size(robot),
                             "seed": c.seed if robot == c.source else c.target_seed, "run": this_run}
    steps = dict((prev or {}).get("steps", {}))
    steps.update(shown_steps(tr.state, {job.name for job in tr.plan("all")}))
    resolved = {k: v for k, v in dataclasses.asdict(c).items() if k not in ("dry_run", "step", "results")}
    resolved.update(targets=targets, demos=demos)
    return {
        "config": resolved,
        **this_run,
        "machine": machine(),
        "recordings": recordings,
        "training": {"preset": SCALES[c.scale]["preset"], "image_size": c.camera_size, "source_steps": c.steps,
                     "finetune_steps": c.finetune_steps, "scratch_steps": c.scratch_steps, "batch_size": c.batch_size,
                     "lr": c.lr, "finetune_lr": c.finetune_lr, "scheduler": "cosine",
                     "curriculum_max_steps": c.curriculum_max_steps, "device": c.device,
                     "frozen_modattn": list(FROZEN), "reinit": [] if c.keep_proprio else [PROPRIO]},
        "evaluation": {"episodes_per_task": c.eval_episodes_per_task, "max_steps": c.max_steps,
                       "instructions": "eval", "seed": c.eval_seed, "workers": c.eval_workers,
                       "ensemble_coeff": c.eval_ensemble_coeff},
        "source": source,
        "points": points,
        "steps": steps,
    }


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _ci(g: dict) -> str:
    lo, hi = g["success_ci95"]
    return f"{_pct(lo)}–{_pct(hi)}"


def _execution(ev: dict, cfg: dict) -> str:
    """How the evaluations played the predicted actions (reports without the key: the chunks)."""
    coeff = ev.get("ensemble_coeff")
    if coeff is None:
        return (f"Actions: each checkpoint's own chunks (`n_action_steps`: {cfg.get('n_action_steps')} for the policies "
                "this script trains; a fine-tune keeps its source's).")
    return (f"Actions: ACT's temporal ensembling of the predicted chunks (`--n-action-steps 1 --temporal-ensemble-coeff "
            f"{coeff:g}`), for every policy.")


def _n(x: int | None) -> str:
    return "n/a" if x is None else str(x)


def _cm(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def write_report(data: dict, results_dir: Path) -> tuple[Path, Path, Path]:
    """transfer.json, transfer.md and transfer.png in `results_dir`."""
    results_dir.mkdir(parents=True, exist_ok=True)
    js = results_dir / "transfer.json"
    js.write_text(json.dumps(data, indent=2) + "\n")
    png = write_plot(data, results_dir / "transfer.png")
    cfg, tr, ev = data["config"], data["training"], data["evaluation"]
    src = data["recordings"][cfg["source"]]
    methods = list(dict.fromkeys(p["method"] for p in data["points"]))
    reinit = ("the joint encoder (PROPRIO) re-initialised (`--policy.reinit_modules=[\"PROPRIO\"]`)" if tr["reinit"]
              else "the source's joint encoder kept where the joint counts match (`--keep-proprio`)")
    if src["episodes"] is None and cfg.get("source_modattn"):  # fine-tunes of given checkpoints, no source recording
        given = ", ".join(f"{name} `{shown(cfg[key])}`" for name, key in (("ModAttn", "source_modattn"), ("BC-Z", "source_bcz"))
                          if cfg.get(key))
        source = (f"Source: the given {robot_title(cfg['source'])} checkpoints {given} (the README next to each names "
                  "the recording and training that made it).")
    else:
        source = (f"Source: {_n(src['episodes'])} {robot_title(cfg['source'])} demonstrations ({_n(src['frames'])} frames, "
                  f"{tr['image_size']} px, `--noise {cfg['noise']}`, seed {src['seed']}); ModAttn and BC-Z, {tr['preset']} "
                  f"preset, {tr['source_steps']} steps of batch {tr['batch_size']}, cosine schedule from lr {tr['lr']}.")
    lines = [
        f"# Transfer: {robot_title(cfg['source'])} → {', '.join(robot_title(r) for r in cfg['targets'])}",
        "",
        f"Written by `{data['invocation']}` (commit {data['commit']}, {data['machine']}).",
        "",
        source,
        f"Fine-tuning ({tr['finetune_steps']} steps, lr {tr['finetune_lr']}) on the first k demonstrations of each target "
        f"robot: ModAttn with {', '.join(tr['frozen_modattn'])} frozen; BC-Z with every tensor trained; both with {reinit}. "
        f"From scratch: ModAttn on the same k demonstrations, {tr['scratch_steps']} steps.",
        f"Evaluation: `modattn-data eval`, {ev['episodes_per_task']} episodes per task ({3 * ev['episodes_per_task']} per "
        f"point), new layouts, held-out phrasings, seed {ev['seed']}: on a robot every policy plays the same episodes. "
        "Intervals: Wilson score, 95%. Module errors (cm): ModAttn's TAR3D / EE3D / DISP against the simulator, mean over "
        "the episodes (BC-Z has no modules). " + _execution(ev, cfg),
        "",
        "![success against target demonstrations](transfer.png)",
    ]
    for robot in cfg["targets"]:
        rec = data["recordings"][robot]
        rows = [p for p in data["points"] if p["robot"] == robot]
        lines += ["", f"## {robot_title(robot)} ({rec['state_size'] - 1} joints; {_n(rec['episodes'])} demonstrations recorded, "
                      f"seed {rec['seed']})", "",
                  "| demonstrations | " + " | ".join(METHODS[m].title for m in methods) + " |",
                  "| --- | " + " | ".join("---" for _ in methods) + " |"]
        for k in cfg["demos"]:
            cells = []
            for m in methods:
                p = next((p for p in rows if p["method"] == m and p["demos"] == k), None)
                cells.append("–" if p is None else f"{p['successes']}/{p['episodes']} ({_pct(p['success_rate'])}; {_ci(p)})")
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
        lines += ["", "| method | k | pick | push | put down | TAR3D | EE3D | DISP | failures |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for p in rows:
            tasks = [f"{p['tasks'][t]['successes']}/{p['tasks'][t]['episodes']}" for t in TASKS]
            fails = ", ".join(f"{k} {v}" for k, v in p["failures"].items()) or "none"
            lines.append(f"| {p['title']} | {p['demos']} | " + " | ".join(tasks) + f" | {_cm(p['TAR3D_cm'])} | "
                         f"{_cm(p['EE3D_cm'])} | {_cm(p['DISP_cm'])} | {fails} |")
    if data["source"]:
        lines += ["", f"## The source policies on {robot_title(cfg['source'])} (reference)", "",
                  "| policy | success | 95% interval | pick | push | put down | TAR3D | EE3D | DISP |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for s in data["source"].values():
            tasks = [f"{s['tasks'][t]['successes']}/{s['tasks'][t]['episodes']}" for t in TASKS]
            lines.append(f"| {s['title']} | {s['successes']}/{s['episodes']} ({_pct(s['success_rate'])}) | {_ci(s)} | "
                         + " | ".join(tasks) + f" | {_cm(s['TAR3D_cm'])} | {_cm(s['EE3D_cm'])} | {_cm(s['DISP_cm'])} |")
    runs: dict[tuple, list[str]] = {}
    for s in data["source"].values():
        runs.setdefault(_run_key(s, data), []).append(f"{s['title']} on {robot_title(s['robot'])} (source)")
    for p in data["points"]:
        runs.setdefault(_run_key(p, data), []).append(f"{robot_title(p['robot'])} k = {p['demos']} {p['title']}")
    lines += ["", "## Runs", "", "The points come from these runs of this script, all with the same settings "
              "(a later run keeps the earlier report's points it does not make itself):", ""]
    for (invocation, commit), what in runs.items():
        lines.append(f"- `{invocation}` (commit {commit}): {'; '.join(what)}")
    given = [f"{SOURCE_TITLES[t]} `{shown(cfg[f'source_{t}'])}`" for t in SOURCE_TITLES if cfg.get(f"source_{t}")]
    if given:
        lines += ["", f"The last run fine-tuned the given source checkpoints {', '.join(given)} (not trained by it)."]
    lines += ["", "## Steps", "", "| step | wall time | code (commit) | command |", "| --- | --- | --- | --- |"]
    for name, st in data["steps"].items():
        secs = st.get("seconds")
        resumed = f" (resumed {len(st['resumed'])}×)" if st.get("resumed") else ""
        lines.append(f"| {name} | {'n/a' if secs is None else f'{secs / 60:.1f} min'}{resumed} | {st.get('commit', 'n/a')} | "
                     f"`{st['shown']}` |")
    md = results_dir / "transfer.md"
    md.write_text("\n".join(lines) + "\n")
    return md, js, png


def _run_key(entry: dict, data: dict) -> tuple[str, str | None]:
    run = entry.get("run") or _run_of(data)
    return run["invocation"], run["commit"]


def write_plot(data: dict, path: Path) -> Path:
    """Success against target demonstrations: one panel per target robot, one line per method, the
    Wilson 95% intervals as bars; the source policies on the source robot as dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = data["config"]
    targets = cfg["targets"]
    methods = list(dict.fromkeys(p["method"] for p in data["points"]))
    colours = {"modattn_finetune": "tab:blue", "bcz_finetune": "tab:orange", "modattn_scratch": "tab:green"}
    source_colours = {"modattn": "tab:blue", "bcz": "tab:orange"}
    fig, axes = plt.subplots(1, len(targets), figsize=(5.2 * len(targets), 4.0), sharey=True, squeeze=False)
    demos = cfg["demos"]
    step = (min(b - a for a, b in zip(demos, demos[1:], strict=False)) if len(demos) > 1 else max(demos[0], 1)) * 0.04
    for ax, robot in zip(axes[0], targets, strict=True):
        for i, m in enumerate(methods):
            rows = sorted((p for p in data["points"] if p["robot"] == robot and p["method"] == m), key=lambda p: p["demos"])
            if not rows:
                continue
            x = [p["demos"] + (i - (len(methods) - 1) / 2) * step for p in rows]
            y = [100 * p["success_rate"] for p in rows]
            err = [[100 * (p["success_rate"] - p["success_ci95"][0]) for p in rows],
                   [100 * (p["success_ci95"][1] - p["success_rate"]) for p in rows]]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, color=colours.get(m), label=METHODS[m].title)
        for t, s in data["source"].items():
            ax.axhline(100 * s["success_rate"], ls=":", color=source_colours.get(t, "grey"),
                       label=f"{s['title']} on {robot_title(s['robot'])} (source)")
        ax.set_title(f"{robot_title(cfg['source'])} → {robot_title(robot)}")
        ax.set_xlabel("target-robot demonstrations")
        ax.set_xticks(demos)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success (%), 95% interval")
    axes[0][-1].legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _comma_lists(argv: list[str]) -> list[str]:
    """``--targets=ur5e,panda`` (and --demos, --methods) as ``--targets ur5e,panda``, which the parser splits."""
    out = []
    for arg in argv:
        key, eq, value = arg.partition("=")
        if eq and key.lstrip("-").replace("-", "_") in LIST_OPTIONS and not value.startswith("["):
            out += [key, value]
        else:
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_config(TransferConfig, _comma_lists(argv), prog="python experiments/transfer.py").resolve()
    tr = Transfer(cfg, argv)
    if cfg.dry_run:
        for line in tr.dry_run():
            echo(line)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    for path in tr.run():
        echo(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command("python experiments/transfer.py", main))
