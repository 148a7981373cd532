"""`modattn-data record`: scripted demonstrations in the simulated scene, as a LeRobot dataset.

The recording is a loop over LeRobot's own writer (`LeRobotDataset.create / add_frame /
save_episode / finalize`), split into *shards*: contiguous blocks of episodes, each a datatrove
task (`RecordShard`). `--workers K` runs K shards at once with datatrove's `LocalPipelineExecutor`;
`--executor slurm` submits the same tasks with `SlurmPipelineExecutor`, and the final aggregation
as a job that depends on them. The final dataset is LeRobot's `aggregate_datasets` of the shards in
rank order.

Episode `i` depends only on `(seed, i)` (`EpisodeSpec`): its task, target, instruction and layout
seeds (and, with `--noise`, its perturbations: `modattn_data.sim.noise`), so K shards give the same
episodes as one. A failed expert attempt is discarded with
`clear_episode_buffer` and retried on the next layout seed of the episode.

While recording, `<root>.shards/` holds:

    plan.json                    the episodes being recorded (first, last) and the number of shards
    logs/                        datatrove's logging dir: completions/ (finished shards), logs/, stats/
    rank_00003/episode_000123/   one finalised LeRobot dataset per finished episode of shard 3
    shard_00003/                 shard 3, once all its episodes exist (they are aggregated into it)
    progress/00003.json          shard 3's counts this run (episodes, failed attempts, frames)
    pids/00003.json              the process recording shard 3 (local runs; `_WorkerWatch`)

Resume. A finished shard is skipped (datatrove's completion record, or its `shard_` dataset).
Inside a shard every episode is its own small dataset, written under `.tmp` and renamed once
`finalize()` has run: a kill loses at most the episode in progress, and `--resume` records only the
missing ones. (LeRobot's `LeRobotDataset.resume` reopens a *finalised* dataset; a writer that is
killed never writes its parquet footers -- LeRobot's `finalize` docstring: "otherwise ... the dataset
will be invalid" -- so one growing dataset per shard would lose the whole shard.) `--resume` on a
finished dataset with more `--episodes` records the new ones and aggregates them after the old.

The recording's settings (robot, cameras, render settings, codec, ...) and the simulated camera's
exact calibration go into the dataset as `info` of the `observation.state` feature
(`contract.with_feature_meta`), which LeRobot's tools keep; they are the same for every recording
that can be merged with this one. The parameters of each run (seed, tasks, instruction split,
noise, policy and beta) and what it produced (its episode range, the episodes' endings) go into
`meta/modattn_runs.json` (`contract.RUNS_FILE`), which `--resume` reads and LeRobot's tools drop.
Per-episode facts are per-frame features (`sim.task_index`, `sim.target_index`, `sim.layout_seed`,
`sim.episode_success`) and the frame's `task` is the instruction.

Policy in the loop (`--policy CKPT --beta B`, `modattn_data.record.dagger`): each step the expert's
goal is recorded as `action` and either it (probability B) or the policy's action is executed
(`sim.driver`); episodes are kept whether or not the task was done.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from datatrove.pipeline.base import PipelineStep

# Imported before any scene renders: on LeRobot 0.7 this loads torch's triton, which crashes the
# process when it is first loaded after Mesa's software renderer (llvmpipe) has started.
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import (
    ACTION_NAMES,
    ACTION_YAW_RANGE,
    CAMERA_SIZE_BOUNDS,
    CONTROL_FREQ,
    DEFAULT_CAMERA_VIEW,
    DRIVER_EXPERT,
    RUNS_FILE,
    GRIPPER_STATE_NAME,
    OBJECT_NAMES,
    SIM_DRIVER,
    SIM_EE_POS,
    SIM_EPISODE_SUCCESS,
    SIM_LAYOUT_SEED,
    SIM_OBJECT_POS,
    SIM_TARGET_INDEX,
    SIM_TARGET_POS,
    SIM_TASK_INDEX,
    STATE,
    TASK_NAMES,
    feature_meta,
    image_key,
    with_feature_meta,
)
from modattn_data.errors import ConfigError, ModAttnError
from modattn_data.record.video_codecs import (
    DEFAULT_VIDEO_CODEC,
    VIDEO_CODECS,
    quiet_ffmpeg_log,
    rgb_encoder,
)
from modattn_data.sim.experts import action_yaw_range, yaw_range_meta
from modattn_data.sim.instructions import generate
from modattn_data.sim.noise import NoiseSpec
from modattn_data.sim.options import check_scene_options
from modattn_data.sim.robots import robot_info
from modattn_data.sim.scene import FLOOR_REFLECTANCE

logger = logging.getLogger(__name__)

MAX_ATTEMPTS = 20  # expert attempts (layouts) per episode before the recording gives up
PROGRESS_POLL_S = 0.5
WATCH_POLL_S = 1.0  # how often a local run checks that its shards' processes are alive
ENCODER_QUEUE_FRAMES = 10_000  # frames an episode may queue for the video encoder (8 min at 20 Hz)
ENDINGS = ("done", "step_cap", "no_sound_action")  # how an episode ended (see `dagger.run_dagger_episode`)
EPISODE_COUNTS_FILE = "meta/modattn_episode.json"  # an episode dataset's counts, while it waits in its shard
ACTION_DEFINITION = ("absolute grip-site goal [x, y, z, roll, pitch, yaw (extrinsic xyz, rad; yaw in "
                     f"{ACTION_YAW_RANGE}), gripper (-1 open, +1 closed)] in the robot base frame")
# The definition before the yaw was made continuous (an Euler yaw in (-pi, pi]): `upgrade` re-wraps it.
WRAPPED_YAW_ACTION_DEFINITION = ("absolute grip-site goal [x, y, z, roll, pitch, yaw (extrinsic xyz, rad), "
                                 "gripper (-1 open, +1 closed)] in the robot base frame")
FRAME_DEFINITION = "robot base (robot0_base body), metres"


class ExpertError(ModAttnError, RuntimeError):
    """The scripted expert kept failing on one episode: the robot may not suit the scene."""


@dataclass
class RecordConfig:
    """Record scripted demonstrations as a LeRobot v3.0 dataset."""

    # Robot short name: panda, ur5e, kinova3 (tested); iiwa, sawyer also work; jaco is refused (its gripper drops the cans).
    robot: str = "panda"
    # Task type: pick, push, putdown, or all (episodes cycle through the three).
    task: str = "all"
    # Number of episodes the dataset should hold (expert recordings: successful ones; with --policy: any).
    episodes: int = 10
    # Dataset directory (the LeRobot dataset root).
    root: str = ""
    # LeRobot repo id stored in the dataset; default modattn/<robot>_<task>.
    repo_id: str | None = None
    # Base seed: episode i depends only on (seed, i).
    seed: int = 0
    # Square camera image size in pixels.
    camera_size: int = 224
    # Cameras to record (the fixed `workspace` camera; robosuite names like `frontview` also work).
    cameras: list[str] = field(default_factory=lambda: ["workspace"])
    # Anti-aliasing samples per pixel of the camera images (0, 2, 4, 8); 0 renders fastest on a CPU.
    render_samples: int = 0
    # Pose of the workspace camera: framed (the default: the placement region fills most of the
    # image) or wide (the scene's earlier, farther view); see modattn_data/sim/scene.py.
    camera_view: str = DEFAULT_CAMERA_VIEW
    # Video codec of the camera streams: h264 (fast to encode and decode) or libsvtav1 (LeRobot's
    # default, smaller files); see modattn_data/record/video_codecs.py.
    video_codec: str = DEFAULT_VIDEO_CODEC
    # Shards (datatrove tasks). Local: this many run at once, each with its share of the cores.
    workers: int = 1
    # Where the shards run: local (this machine) or slurm (one array job, plus the aggregation job).
    executor: str = "local"
    # Slurm: partition, CPUs per task, time limit per task (HH:MM:SS), memory per CPU (GB).
    slurm_partition: str | None = None
    slurm_cpus_per_task: int = 4
    slurm_time: str = "04:00:00"
    slurm_mem_per_cpu_gb: int = 2
    # Slurm: write the sbatch scripts into <root>.shards/ without submitting them.
    dry_run: bool = False
    # Continue an interrupted recording, or extend a finished dataset to `episodes` episodes.
    resume: bool = False
    # Which instruction phrasings to draw from: train, eval (held-out phrasings) or all.
    instructions: str = "train"
    # Noise injection (DART): none, dart, or key=value pairs over dart's values, e.g.
    # dart,push_prob=0.05 (keys pos_std, push_prob, push_size LO:HI, push_steps, max_down, calm_radius, calm_scale; see
    # modattn_data/sim/noise.py). The arm executes the perturbed goal; `action` is the expert's clean one.
    noise: str = "none"
    # Policy in the loop (DAgger): a LeRobot policy checkpoint folder (what `modattn-data eval`
    # loads). Each step the expert's goal is recorded as `action`; the policy's action is executed
    # unless the expert is chosen to drive (--beta); every episode is kept, done or not.
    policy: str | None = None
    # With --policy: the probability, per step, that the expert's goal is executed instead of the
    # policy's (0: the policy always drives, 1: the expert always does).
    beta: float = 0.0
    # With --policy: cap on control steps per episode (default: per task, as `modattn-data eval`).
    max_steps: int | None = None
    # With --policy: the device the policy runs on.
    device: str = "cpu"
    # Disable the progress bar.
    quiet: bool = False

    def validate(self) -> None:
        self.robot = check_scene_options(self.robot, self.task, self.episodes, self.instructions, self.render_samples,
                                         self.camera_view)
        NoiseSpec.parse(self.noise)  # refuses a bad --noise before anything runs
        if not 0.0 <= self.beta <= 1.0:
            raise ConfigError(f"--beta must be in [0, 1] (the probability that the expert drives a step), got {self.beta}")
        if self.policy:
            from modattn_data.eval.closed_loop import check_policy_folder

            check_policy_folder(self.policy)
            self.policy = str(Path(self.policy).expanduser().resolve())
            if self.noise_spec is not None:
                raise ConfigError(
                    "--noise cannot be combined with --policy: with a policy in the loop the states off the "
                    "expert's path come from the policy itself, and the executed action is the policy's or the "
                    "expert's (sim.driver), never a perturbed one; use --beta to mix the two"
                )
            if self.max_steps is not None and self.max_steps < 1:
                raise ConfigError(f"--max-steps must be >= 1, got {self.max_steps}")
        else:
            self.policy = None
            if self.beta != 0.0:
                raise ConfigError("--beta needs --policy (the policy that drives the steps the expert does not)")
            if self.max_steps is not None:
                raise ConfigError("--max-steps needs --policy (expert episodes end when the expert is done)")
        if not self.root:
            raise ConfigError("--root is required: the directory the dataset is written to")
        lo, hi = CAMERA_SIZE_BOUNDS
        if not lo <= self.camera_size <= hi:
            raise ConfigError(f"--camera-size must be between {lo} and {hi} pixels, got {self.camera_size}")
        if self.camera_size % 2:
            raise ConfigError(f"--camera-size must be even (video encoding needs it), got {self.camera_size}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.video_codec not in VIDEO_CODECS:
            raise ConfigError(f"--video-codec must be one of {', '.join(VIDEO_CODECS)}, got {self.video_codec!r}")
        if not self.cameras:
            raise ConfigError("at least one camera is needed (--cameras workspace)")
        if self.executor not in ("local", "slurm"):
            raise ConfigError(f"--executor must be local or slurm, got {self.executor!r}")
        if self.executor == "slurm" and not self.slurm_partition:
            raise ConfigError("--executor slurm needs --slurm-partition (the partition the tasks run on)")
        if self.slurm_cpus_per_task < 1:
            raise ConfigError(f"--slurm-cpus-per-task must be >= 1, got {self.slurm_cpus_per_task}")
        if self.repo_id is None:
            self.repo_id = f"modattn/{self.robot}_{self.task}"
        root = Path(self.root).expanduser().resolve()
        if root.exists() and not root.is_dir():
            raise ConfigError(f"--root {self.root} exists and is not a directory")
        try:  # the honest test of writability (permissions, read-only or virtual file systems)
            root.parent.mkdir(parents=True, exist_ok=True)
            probe = root.parent / f".modattn-write-test-{os.getpid()}"
            probe.touch()
            probe.unlink()
        except OSError as e:
            raise ConfigError(f"cannot write to {root.parent} (for --root {self.root}): {e.strerror}; choose a writable directory") from None
        self.root = str(root)

    @property
    def tasks(self) -> tuple[str, ...]:
        return TASK_NAMES if self.task == "all" else (self.task,)

    @property
    def noise_spec(self) -> NoiseSpec | None:
        return NoiseSpec.parse(self.noise)

    @property
    def noise_meta(self) -> dict | None:
        spec = self.noise_spec
        return spec.to_dict() if spec else None

    @property
    def render_meta(self) -> dict:
        return {"samples": self.render_samples, "floor_reflectance": FLOOR_REFLECTANCE}

    @property
    def run_params(self) -> dict:
        """This run's parameters (the run record's `params`; `--resume` compares them)."""
        return {
            "seed": self.seed,
            "tasks": list(self.tasks),
            "instructions": self.instructions,
            "noise": self.noise_meta,
            "policy": self.policy,
            "beta": self.beta if self.policy else None,
            "max_steps": self.max_steps if self.policy else None,
        }


@dataclass
class EpisodeSpec:
    """What episode `index` is, derived from (seed, index) alone."""

    index: int
    task: str
    target: str
    instruction: str

    @classmethod
    def make(cls, cfg: RecordConfig, index: int) -> EpisodeSpec:
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index]))
        task = cfg.tasks[index % len(cfg.tasks)]
        target = OBJECT_NAMES[int(rng.integers(len(OBJECT_NAMES)))]
        return cls(index, task, target, generate(task, target, rng, split=cfg.instructions))

    def layout_seed(self, cfg: RecordConfig, attempt: int) -> int:
        return int(np.random.SeedSequence([cfg.seed, self.index, attempt]).generate_state(1)[0])


def dataset_features(camera_size: int, cameras: list[str], joint_names: list[str]) -> dict:
    """The recording's features (docs/data_contract.md): camera videos, state, action, sim truth."""
    feats = {
        image_key(cam): {"dtype": "video", "shape": (camera_size, camera_size, 3), "names": ["height", "width", "channels"]}
        for cam in cameras
    }
    feats.update({
        STATE: {"dtype": "float32", "shape": (len(joint_names) + 1,), "names": joint_names + [GRIPPER_STATE_NAME]},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        SIM_EE_POS: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        SIM_OBJECT_POS: {"dtype": "float32", "shape": (3 * len(OBJECT_NAMES),),
                         "names": [f"{o}_{a}" for o in OBJECT_NAMES for a in "xyz"]},
        SIM_TARGET_POS: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        SIM_TARGET_INDEX: {"dtype": "int64", "shape": (1,), "names": ["target_index"]},
        SIM_TASK_INDEX: {"dtype": "int64", "shape": (1,), "names": ["task_index"]},
        SIM_LAYOUT_SEED: {"dtype": "int64", "shape": (1,), "names": ["layout_seed"]},
        SIM_DRIVER: {"dtype": "int64", "shape": (1,), "names": ["driver"]},
        SIM_EPISODE_SUCCESS: {"dtype": "int64", "shape": (1,), "names": ["episode_success"]},
    })
    return feats


@contextmanager
def llvmpipe_threads(n: int):
    """LP_NUM_THREADS=n while the scene's rendering context is created (Mesa's llvmpipe, what EGL
    renders with without a GPU, reads it then), unless the user exported a value."""
    if "LP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["LP_NUM_THREADS"] = str(n)
    try:
        yield
    finally:
        del os.environ["LP_NUM_THREADS"]


# ----------------------------------------------------------------------------------------------
# One scene, episodes -> one finalised LeRobot dataset each
# ----------------------------------------------------------------------------------------------
class EpisodeRecorder:
    """Owns one scene and writes episodes with LeRobot's writer; one per shard."""

    def __init__(self, cfg: RecordConfig, threads: int = 1, legacy_meta: dict | None = None):
        """`threads`: the cores this recorder may use, for rendering and for video encoding.
        `legacy_meta`: run parameters a dataset recorded before RUNS_FILE existed keeps in its
        feature info; extending it, the new episodes carry them too (aggregation needs equal features)."""
        import datasets

        from modattn_data.sim.scene import make_env

        datasets.disable_progress_bars()  # LeRobot's per-episode `map` bars would break up the progress bar
        quiet_ffmpeg_log()
        self.cfg, self.threads = cfg, threads
        with llvmpipe_threads(threads):
            self.env = make_env(cfg.robot, camera_size=cfg.camera_size, cameras=tuple(cfg.cameras),
                                render_samples=cfg.render_samples, camera_view=cfg.camera_view)
            self.env.reset()
        self.joint_names = self.env.arm_joint_names()
        self.features = with_feature_meta(
            dataset_features(cfg.camera_size, cfg.cameras, self.joint_names),
            recording={**self.recording_meta(), **(legacy_meta or {})}, camera_calibration=self.camera_calibration(),
        )
        self.driver = None
        if cfg.policy:
            from modattn_data.record.dagger import PolicyDriver

            try:
                self.driver = PolicyDriver.load(cfg, self.env, threads)
            except BaseException:
                self.env.close()
                raise

    def recording_meta(self) -> dict:
        """The recording's settings (contract kind "recording"): the same for every recording that
        can be merged with this one (no run parameters: those are in RUNS_FILE);
        `_check_compatible` compares them."""
        env, cfg = self.env, self.cfg
        robot = env.robots[0]
        return {
            "robot": cfg.robot,
            "robosuite_robot": robot_info(cfg.robot).robosuite_name,
            "gripper": type(robot.gripper["right"]).__name__,
            "grip_site": robot.gripper["right"].important_sites["grip_site"],
            "cameras": list(cfg.cameras),
            "camera_size": [cfg.camera_size, cfg.camera_size],
            "camera_view": cfg.camera_view,
            "render": cfg.render_meta,
            "video_codec": cfg.video_codec,
            "fps": int(env.control_freq),
            "objects": list(OBJECT_NAMES),
            "action": ACTION_DEFINITION,
            ACTION_YAW_RANGE: yaw_range_meta(action_yaw_range(env)),
            "frame": FRAME_DEFINITION,
        }

    def camera_calibration(self) -> dict:
        """camera -> its exact calibration (the calibration file's JSON), for the static cameras."""
        from modattn_data.label.calibrate import calibration_from_sim

        self.env.sim.forward()
        out = {}
        for cam in self.cfg.cameras:
            try:
                calib = calibration_from_sim(self.env.sim, cam, self.cfg.camera_size, self.cfg.camera_size, self.cfg.robot)
            except ModAttnError as e:  # e.g. a camera that moves with the arm: no fixed calibration
                logger.warning("no calibration stored for camera %s: %s", cam, e)
                continue
            # without its creation time: every shard (and a later --resume) must write the same features
            out[cam] = {k: v for k, v in calib.to_dict().items() if k != "created"}
        return out

    def create_kwargs(self) -> dict:
        """`LeRobotDataset.create`'s arguments (all but `root`)."""
        return dict(
            repo_id=self.cfg.repo_id,
            fps=int(self.env.control_freq),
            features=self.features,
            robot_type=self.cfg.robot,
            use_videos=True,
            video_backend="pyav",
            # encode while the simulation runs, instead of writing PNGs and encoding at save_episode
            # (the faster of the two on one core at 224 px)
            streaming_encoding=True,
            # LeRobot's streaming encoder drops a frame (with a warning) when its queue is full; a
            # simulation waits for nobody, so the queue holds a whole episode instead
            encoder_queue_maxsize=ENCODER_QUEUE_FRAMES,
            encoder_threads=self.threads,
            rgb_encoder=rgb_encoder(self.cfg.video_codec),
        )

    def frame(self, obs: dict, goal: np.ndarray, spec: EpisodeSpec, seed: int, driver: int) -> dict:
        """The frame of the current step: observation `obs`, recorded action `goal` (the expert's),
        simulator truth (read after `sim.forward()`), `driver` (whose action the arm executes)."""
        env, cfg = self.env, self.cfg
        target_index = OBJECT_NAMES.index(spec.target)
        objects = env.world_to_base(env.object_pos_world())
        frame = {image_key(cam): obs[f"{cam}_image"] for cam in cfg.cameras}
        frame.update({
            STATE: np.concatenate([env.arm_qpos(), [env.gripper_opening()]]).astype(np.float32),
            "action": np.asarray(goal, dtype=np.float32),
            SIM_EE_POS: env.world_to_base(env.grip_site_pos_world()).astype(np.float32),
            SIM_OBJECT_POS: objects.reshape(-1).astype(np.float32),
            SIM_TARGET_POS: objects[target_index].astype(np.float32),
            SIM_TARGET_INDEX: np.array([target_index], dtype=np.int64),
            SIM_TASK_INDEX: np.array([TASK_NAMES.index(spec.task)], dtype=np.int64),
            SIM_LAYOUT_SEED: np.array([seed], dtype=np.int64),
            SIM_DRIVER: np.array([driver], dtype=np.int64),
            SIM_EPISODE_SUCCESS: np.array([0], dtype=np.int64),  # set for the whole episode at its end
            "task": spec.instruction,
        })
        return frame

    def record(self, index: int, out: Path) -> dict:
        """Record episode `index` as a finalised dataset at `out` (written beside it, then renamed).
        Returns its counts: frames, failed attempts, how it ended (`ENDINGS`); they are also
        written into it (EPISODE_COUNTS_FILE), for its shard to sum."""
        from modattn_data.sim.episode import run_expert_episode

        cfg, env = self.cfg, self.env
        spec = EpisodeSpec.make(cfg, index)
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        dataset = LeRobotDataset.create(root=tmp, **self.create_kwargs())
        noise = cfg.noise_spec
        seed = 0

        def on_step(obs: dict, goal: np.ndarray, driver: int = DRIVER_EXPERT) -> None:
            dataset.add_frame(self.frame(obs, goal, spec, seed, driver))

        try:
            for attempt in range(MAX_ATTEMPTS):
                seed = spec.layout_seed(cfg, attempt)
                if self.driver is not None:  # policy in the loop: kept whether or not the task is done
                    result = self.driver.run_episode(spec, seed, on_step)
                    if result.frames:
                        break
                    # the expert had no sound action in the first state (nothing to record)
                    logger.debug("episode %d attempt %d: %s", index, attempt, result.ending)
                else:
                    result = run_expert_episode(env, spec.task, spec.target, seed, on_step=on_step, noise=noise)
                    if result.success:
                        break
                    logger.debug("episode %d attempt %d failed (%s)", index, attempt, result.final_state)
                dataset.clear_episode_buffer()
            else:
                who = "expert had no sound action at the start" if self.driver is not None else "expert failed"
                raise ExpertError(
                    f"the {spec.task} {who} {MAX_ATTEMPTS} times in a row on episode {index} "
                    f"({cfg.robot}, target {spec.target}); this robot may not suit the scene"
                )
            success = bool(result.success)
            _set_episode_value(dataset, SIM_EPISODE_SUCCESS, np.array([int(success)], dtype=np.int64))
            dataset.save_episode()
            dataset.finalize()
            counts = {"frames": int(dataset.meta.total_frames), "failed": attempt,
                      "ending": result.ending if self.driver is not None else "done", "success": success}
            (tmp / EPISODE_COUNTS_FILE).write_text(json.dumps(counts))
        except BaseException:
            try:
                dataset.finalize()
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        os.replace(tmp, out)
        return counts

    def close(self) -> None:
        self.env.close()


def _set_episode_value(dataset: LeRobotDataset, key: str, value: np.ndarray) -> None:
    """Give every frame of the episode being written the value `value` of feature `key`: a
    per-episode fact known only at its end (`sim.episode_success`). The frames' non-video values
    wait in the writer's episode buffer (one list per feature) until `save_episode`."""
    buffer = dataset.writer.episode_buffer
    buffer[key] = [value.copy() for _ in range(buffer["size"])]


# ----------------------------------------------------------------------------------------------
# Shards: datatrove tasks
# ----------------------------------------------------------------------------------------------
def shards_dir(root: Path) -> Path:
    return root.with_name(root.name + ".shards")


def shard_episodes(first: int, last: int, rank: int, world_size: int) -> range:
    """The contiguous block of episodes [first, last) that shard `rank` of `world_size` records."""
    n = last - first
    return range(first + n * rank // world_size, first + n * (rank + 1) // world_size)


def _episode_dir(shards: Path, rank: int, index: int) -> Path:
    return shards / f"rank_{rank:05d}" / f"episode_{index:06d}"


def _shard_dataset(shards: Path, rank: int) -> Path:
    return shards / f"shard_{rank:05d}"


def _is_dataset(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


def _episodes_in(root: Path) -> int:
    return json.loads((root / "meta" / "info.json").read_text())["total_episodes"] if _is_dataset(root) else 0


def _empty_counts() -> dict:
    return {"episodes": 0, "frames": 0, "failed_attempts": 0, "successes": 0, "endings": dict.fromkeys(ENDINGS, 0)}


def _add_counts(total: dict, episode: dict) -> dict:
    """`total` (as `_empty_counts`) plus one episode's counts (`EpisodeRecorder.record`)."""
    out = {**total, "endings": dict(total["endings"])}
    out["episodes"] += 1
    out["frames"] += int(episode["frames"])
    out["failed_attempts"] += int(episode["failed"])
    out["successes"] += int(bool(episode.get("success", True)))
    ending = episode.get("ending", "done")
    out["endings"][ending] = out["endings"].get(ending, 0) + 1
    return out


def _sum_counts(counts: list[dict]) -> dict:
    total = _empty_counts()
    for c in counts:
        total = {k: ({e: total[k].get(e, 0) + n for e, n in c[k].items()} if k == "endings" else total[k] + c[k])
                 for k in total}
    return total


def _counts_file(shards: Path, rank: int) -> Path:
    return shards / "counts" / f"{rank:05d}.json"


def read_runs(root: Path) -> list[dict]:
    """The run records of the dataset at `root` (RUNS_FILE), oldest first; [] when it has none."""
    path = root / RUNS_FILE
    if not path.is_file():
        return []
    return list(json.loads(path.read_text()).get("runs", []))


def _previous_runs(root: Path, episodes: int) -> list[dict]:
    """The run records of the dataset being extended (its `episodes` episodes); for a recording
    made before RUNS_FILE existed, one record from the run parameters in its feature info."""
    if not episodes or not _is_dataset(root):
        return []
    if runs := read_runs(root):
        return runs
    recording = feature_meta(json.loads((root / "meta" / "info.json").read_text())["features"], "recording") or {}
    params = {k: recording.get(k) for k in LEGACY_RUN_KEYS}
    return [{"params": {**params, "policy": None, "beta": None, "max_steps": None}, "episode_from": 0,
             "episode_to": episodes, "counts": None}]


def _write_runs(root: Path, runs: list[dict]) -> None:
    path = root / RUNS_FILE
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"format_version": 1, "runs": runs}, indent=2) + "\n")
    os.replace(tmp, path)


def _aggregate(repo_id: str, sources: list[Path], out: Path, concatenate_videos: bool) -> None:
    """LeRobot's `aggregate_datasets` of `sources` (in order) into `out`, written beside it and
    renamed. One source is moved, not copied."""
    from lerobot.datasets.aggregate import aggregate_datasets

    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    if len(sources) == 1:
        os.replace(sources[0], tmp)
    else:
        aggregate_datasets(repo_ids=[repo_id] * len(sources), aggr_repo_id=repo_id, roots=sources, aggr_root=tmp,
                           concatenate_videos=concatenate_videos)
    os.replace(tmp, out)


def _quiet_datatrove(cfg: RecordConfig) -> None:
    """Keep datatrove's per-task log lines (loguru, on stderr) off the progress bar of a local run;
    a failing task still raises with its traceback. Slurm runs keep them (in the job's log files)."""
    if cfg.executor == "local":
        from loguru import logger as loguru_logger

        loguru_logger.disable("datatrove")


class RecordShard(PipelineStep):
    """A datatrove task: records shard `rank`'s block of episodes, then aggregates them into
    `<root>.shards/shard_<rank>/`. Finished episodes of an interrupted run are kept."""

    name = "record shard"
    type = "modattn"

    def __init__(self, cfg: RecordConfig, first: int, last: int, threads: int, legacy_meta: dict | None = None):
        super().__init__()
        self.cfg, self.first, self.last, self.threads = cfg, first, last, threads
        self.legacy_meta = legacy_meta

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        _quiet_datatrove(self.cfg)
        shards = shards_dir(Path(self.cfg.root))
        if _is_dataset(_shard_dataset(shards, rank)):
            return
        pid_file = _pid_file(shards, rank)
        pid_file.parent.mkdir(parents=True, exist_ok=True)
        pid_file.write_text(json.dumps({"pid": os.getpid()}))
        try:
            self._record(shards, rank, world_size)
        except BaseException:
            pid_file.with_suffix(".failed").touch()  # an error the executor reports: the watch stands down
            raise
        pid_file.unlink(missing_ok=True)

    def _record(self, shards: Path, rank: int, world_size: int) -> None:
        episodes = shard_episodes(self.first, self.last, rank, world_size)
        todo = [i for i in episodes if not _is_dataset(_episode_dir(shards, rank, i))]
        progress = shards / "progress" / f"{rank:05d}.json"
        progress.parent.mkdir(parents=True, exist_ok=True)
        counts = {"episodes": 0, "failed": 0, "frames": 0}
        if todo:
            recorder = EpisodeRecorder(self.cfg, threads=self.threads, legacy_meta=self.legacy_meta)
            try:
                for i in todo:
                    got = recorder.record(i, _episode_dir(shards, rank, i))
                    counts = {"episodes": counts["episodes"] + 1, "failed": counts["failed"] + got["failed"],
                              "frames": counts["frames"] + got["frames"]}
                    progress.write_text(json.dumps(counts))
                    self.stat_update("episodes")
                    self.stat_update("failed_attempts", value=got["failed"])
                    self.stat_update("frames", value=got["frames"])
            finally:
                recorder.close()
        # the shard's counts (the run record's), from its episodes, before they are aggregated
        counts_file = _counts_file(shards, rank)
        if not counts_file.exists():  # else written already: a kill came before the aggregation
            total = _empty_counts()
            for i in episodes:
                total = _add_counts(total, json.loads((_episode_dir(shards, rank, i) / EPISODE_COUNTS_FILE).read_text()))
            counts_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = counts_file.with_name(counts_file.name + ".tmp")
            tmp.write_text(json.dumps(total))
            os.replace(tmp, counts_file)
        for i in episodes:
            (_episode_dir(shards, rank, i) / EPISODE_COUNTS_FILE).unlink(missing_ok=True)
        _aggregate(self.cfg.repo_id, [_episode_dir(shards, rank, i) for i in episodes], _shard_dataset(shards, rank),
                   concatenate_videos=True)
        shutil.rmtree(shards / f"rank_{rank:05d}", ignore_errors=True)


class AggregateShards(PipelineStep):
    """A datatrove task: the dataset at `root` (if any) and the shards, in rank order, become the
    dataset at `root`, with its run records (RUNS_FILE) and this run's appended; the shards and the
    plan are removed (datatrove's logs stay)."""

    name = "aggregate shards"
    type = "modattn"

    def __init__(self, cfg: RecordConfig, world_size: int, first: int, last: int):
        super().__init__()
        self.cfg, self.world_size, self.first, self.last = cfg, world_size, first, last

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        root = Path(self.cfg.root)
        shards = shards_dir(root)
        sources = [_shard_dataset(shards, r) for r in range(self.world_size)]
        old = root.with_name(root.name + ".old")
        runs_file = shards / "runs.json"  # the dataset's run records with this run's: written before the
        if _episodes_in(root) != self.last:  # aggregation (which drops them), moved in after it
            # else aggregated already: a kill came before the clean-up
            if missing := [s.name for s in sources if not _is_dataset(s)]:
                raise ModAttnError(f"shards {missing} are missing in {shards}; rerun with --resume to record them")
            if not runs_file.exists():
                counts = _sum_counts([json.loads(_counts_file(shards, r).read_text()) for r in range(self.world_size)])
                run = {"params": self.cfg.run_params, "episode_from": self.first, "episode_to": self.last,
                       "counts": counts}
                runs_file.write_text(json.dumps(_previous_runs(root, self.first) + [run]))
            if _is_dataset(root):  # extending a finished dataset: its episodes come first
                os.replace(root, old)
                sources.insert(0, old)
            elif root.exists():
                root.rmdir()  # an empty directory (validate refused anything else)
            # the shards are packed already: copy their video files instead of re-muxing them into one
            _aggregate(self.cfg.repo_id, sources, root, concatenate_videos=False)
        if runs_file.exists():
            _write_runs(root, json.loads(runs_file.read_text()))
            runs_file.unlink()
        shutil.rmtree(old, ignore_errors=True)
        # the shards go; datatrove's logs stay (the executor writes its completion record there)
        for shard in range(self.world_size):
            shutil.rmtree(_shard_dataset(shards, shard), ignore_errors=True)
        (shards / "plan.json").unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------------
# The whole recording
# ----------------------------------------------------------------------------------------------
def _dataset_settings(cfg: RecordConfig) -> dict:
    """The recording settings `--resume` compares with the feature info (`recording_meta`)."""
    return {
        "robot": cfg.robot,
        "cameras": list(cfg.cameras),
        "camera_size": [cfg.camera_size, cfg.camera_size],
        "camera_view": cfg.camera_view,
        "render": cfg.render_meta,
        "video_codec": cfg.video_codec,
        "fps": CONTROL_FREQ,
        "objects": list(OBJECT_NAMES),
        "action": ACTION_DEFINITION,
    }


LEGACY_RUN_KEYS = ("seed", "tasks", "instructions", "noise")  # in the feature info before RUNS_FILE existed


def _last_run_params(root: Path, recording: dict, plan: dict | None) -> dict | None:
    """The run parameters `--resume` compares: the interrupted run's (its plan), else the dataset's
    last run's (RUNS_FILE), else those a recording made before RUNS_FILE kept in its feature info."""
    if plan is not None and "params" in plan:
        return plan["params"]
    if runs := read_runs(root):
        return runs[-1]["params"]
    if all(k in recording for k in LEGACY_RUN_KEYS):
        return {**{k: recording[k] for k in LEGACY_RUN_KEYS}, "policy": None, "beta": None, "max_steps": None}
    return None


def _legacy_meta(root: Path) -> dict | None:
    """The run parameters in the feature info of a dataset recorded before RUNS_FILE existed."""
    if not _is_dataset(root):
        return None
    recording = feature_meta(json.loads((root / "meta" / "info.json").read_text())["features"], "recording") or {}
    return {k: recording[k] for k in LEGACY_RUN_KEYS if k in recording} or None


def _check_compatible(cfg: RecordConfig, root: Path, recording: dict | None, plan: dict | None = None) -> None:
    """Refuse to extend a dataset (or continue an interrupted recording) made with other settings
    or run parameters; the message lists each difference."""
    if recording is None and plan is None:
        raise ConfigError(f"{root} is not a modattn recording (no recording metadata in meta/info.json); choose another --root")
    problems = []
    if recording is not None:
        for key, new in _dataset_settings(cfg).items():
            # a recording that does not name its view is from before the option, made with the framed view
            old = recording.get(key, DEFAULT_CAMERA_VIEW if key == "camera_view" else None)
            if old != new:
                problems.append(f"{key}: dataset has {old!r}, this run asks for {new!r}")
    if plan is not None and "params" not in plan:
        params = cfg.run_params  # an interrupted recording of an earlier version: nothing to compare
    else:
        params = _last_run_params(root, recording or {}, plan)
    if params is None:
        raise ConfigError(
            f"cannot resume {root}: it has no run record ({RUNS_FILE}; LeRobot's dataset tools, e.g. a merge, "
            "drop it), so the episodes to append are unknown; record into another --root and merge the datasets"
        )
    for key, new in cfg.run_params.items():
        if params.get(key) != new:
            problems.append(f"{key}: dataset has {params.get(key)!r}, this run asks for {new!r}")
    if problems:
        raise ConfigError(
            f"cannot resume {root}: it was recorded with other settings (" + "; ".join(problems)
            + "). Use the same options as the first run, or another --root."
        )


def _plan(cfg: RecordConfig, root: Path) -> dict:
    """Which episodes this run records in how many shards; an interrupted run's plan is kept."""
    shards = shards_dir(root)
    have = _episodes_in(root)
    if (shards / "plan.json").exists():
        plan = json.loads((shards / "plan.json").read_text())
        if plan["last"] != cfg.episodes or plan["tasks"] != cfg.workers:
            raise ConfigError(
                f"{shards} holds an interrupted recording of episodes {plan['first']}..{plan['last'] - 1} in "
                f"{plan['tasks']} shards; resume it with --episodes {plan['last']} --workers {plan['tasks']} "
                f"--resume, or delete {shards}"
            )
        return plan
    if have > cfg.episodes:
        raise ConfigError(f"{root} already holds {have} episodes, more than --episodes {cfg.episodes}")
    return {"first": have, "last": cfg.episodes, "tasks": min(cfg.workers, cfg.episodes - have), "params": cfg.run_params}


def _executors(cfg: RecordConfig, plan: dict):
    """The datatrove executors of the shards and of the aggregation (which depends on them)."""
    logs = shards_dir(Path(cfg.root)) / "logs"
    record_step = RecordShard(cfg, plan["first"], plan["last"],
                              threads=_threads(cfg, plan["tasks"]), legacy_meta=_legacy_meta(Path(cfg.root)))
    aggregate_step = AggregateShards(cfg, plan["tasks"], plan["first"], plan["last"])
    if cfg.executor == "local":
        from datatrove.executor import LocalPipelineExecutor

        shards = LocalPipelineExecutor([record_step], tasks=plan["tasks"], workers=plan["tasks"],
                                       logging_dir=str(logs / "record"))
        return shards, LocalPipelineExecutor([aggregate_step], tasks=1, logging_dir=str(logs / "aggregate"),
                                             depends=shards)
    from datatrove.executor.slurm import SlurmPipelineExecutor

    common = dict(partition=cfg.slurm_partition, cpus_per_task=cfg.slurm_cpus_per_task, time=cfg.slurm_time,
                  mem_per_cpu_gb=cfg.slurm_mem_per_cpu_gb, venv_path=str(Path(sys.prefix) / "bin" / "activate"))
    shards = SlurmPipelineExecutor([record_step], tasks=plan["tasks"], job_name="modattn_record",
                                   logging_dir=str(logs / "record"), **common)
    return shards, SlurmPipelineExecutor([aggregate_step], tasks=1, job_name="modattn_aggregate", depends=shards,
                                         logging_dir=str(logs / "aggregate"), **common)


def _threads(cfg: RecordConfig, tasks: int) -> int:
    """Cores per shard: Slurm's CPUs per task, or this machine's cores shared by the shards at once."""
    if cfg.executor == "slurm":
        return cfg.slurm_cpus_per_task
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // tasks)


def write_slurm_scripts(shards_executor, aggregate_executor) -> list[Path]:
    """Dry run: the two sbatch scripts datatrove would submit (its own `get_launch_file_contents`),
    written to each executor's logging dir as launch_script.slurm; nothing is submitted."""
    paths = []
    for ex in (shards_executor, aggregate_executor):
        pickled = ex.logging_dir.resolve_paths("executor.pik")
        script = ex.get_launch_file_contents(ex.get_sbatch_args(min(ex.tasks, ex.max_array_size)),
                                             f"srun -l -n {ex.nodes_per_task} launch_pickled_pipeline {pickled}")
        with ex.logging_dir.open("launch_script.slurm", "w") as f:
            f.write(script)
        paths.append(Path(ex.logging_dir.resolve_paths("launch_script.slurm")))
    return paths


def _pid_file(shards: Path, rank: int) -> Path:
    return shards / "pids" / f"{rank:05d}.json"


def _process_ended(pid: int) -> bool:
    """Whether process `pid` is gone (or a zombie not yet reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state == "Z"


class _WorkerWatch:
    """Watches the processes that record a local run's shards (`--workers` > 1). A worker of a
    `multiprocessing` pool that is killed (the out-of-memory killer, `kill -9`) never returns its
    task, and the pool that datatrove's `LocalPipelineExecutor` waits on waits for it forever; so when
    the process of an unfinished shard is gone, this interrupts the main thread (`record` then says
    which shard died and that --resume goes on). Each shard writes its pid to `pids/<rank>.json` and
    removes it when it is done; one that fails with an error leaves `<rank>.failed`, and the watch
    stands down (datatrove raises that error)."""

    def __init__(self, shards: Path, plan: dict):
        self.shards, self.plan = shards, plan
        self.died: tuple[int, int] | None = None
        shutil.rmtree(shards / "pids", ignore_errors=True)  # the pids of an earlier run
        self.stop = threading.Event()
        self.main, self.previous = None, None
        self.thread = threading.Thread(target=self._loop, daemon=True, name="modattn-worker-watch")

    def check(self) -> tuple[int, int] | None:
        """(rank, pid) of a shard whose process ended before the shard was done, else None."""
        pids = self.shards / "pids"
        if any(pids.glob("*.failed")):
            return None
        for path in sorted(pids.glob("*.json")):
            try:
                rank, pid = int(path.stem), json.loads(path.read_text())["pid"]
            except (OSError, ValueError, KeyError):  # being written or removed: the next poll reads it
                continue
            if _process_ended(pid) and path.exists() and not any(pids.glob("*.failed")):
                return rank, pid
        return None

    def _loop(self) -> None:
        while not self.stop.wait(WATCH_POLL_S):
            if (died := self.check()) is not None and not self.stop.is_set():
                self.died = died
                signal.pthread_kill(self.main, signal.SIGINT)  # the main thread, blocked in the pool's wait
                return

    def _on_sigint(self, signum, frame):
        if self.died is None:  # the user's Ctrl-C, not the watch's: it stands down
            self.stop.set()
        raise KeyboardInterrupt

    def __enter__(self):
        # one shard runs in this process; and only the main thread can be interrupted by a signal
        if self.plan["tasks"] > 1 and threading.current_thread() is threading.main_thread():
            self.main = threading.get_ident()
            self.previous = signal.signal(signal.SIGINT, self._on_sigint)
            self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)


class _ProgressBar:
    """tqdm bar (episodes done of N, success rate, frames/s), read from what the shards write."""

    def __init__(self, cfg: RecordConfig, plan: dict):
        from tqdm import tqdm

        self.shards, self.plan = shards_dir(Path(cfg.root)), plan
        self.bar = tqdm(total=cfg.episodes, unit="ep", disable=cfg.quiet, dynamic_ncols=True,
                        desc=f"record {cfg.robot}/{cfg.task}")
        for p in (self.shards / "progress").glob("*.json"):
            p.unlink()  # counts of an earlier run
        self.t0, self.stop = time.time(), threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="modattn-progress")

    def done(self) -> int:
        n = self.plan["first"]
        for rank in range(self.plan["tasks"]):
            eps = shard_episodes(self.plan["first"], self.plan["last"], rank, self.plan["tasks"])
            if _is_dataset(_shard_dataset(self.shards, rank)):
                n += len(eps)
            else:
                n += sum(_is_dataset(_episode_dir(self.shards, rank, i)) for i in eps)
        return n

    def update(self) -> None:
        counts = [json.loads(p.read_text() or "{}") for p in (self.shards / "progress").glob("*.json")]
        eps, failed, frames = (sum(c.get(k, 0) for c in counts) for k in ("episodes", "failed", "frames"))
        if eps:
            self.bar.set_postfix(success=f"{100 * eps / (eps + failed):.0f}%", failed=failed,
                                 fps=f"{frames / max(time.time() - self.t0, 1e-9):.1f}")
        self.bar.n = self.done()
        self.bar.refresh()

    def _loop(self) -> None:
        while not self.stop.wait(PROGRESS_POLL_S):
            try:
                self.update()
            except (OSError, ValueError):  # a file being written; the next poll reads it
                pass

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        if exc[0] is None:
            self.bar.n = self.bar.total
            self.bar.refresh()
        self.bar.close()


def record(cfg: RecordConfig) -> Path:
    """Record `cfg.episodes` successful episodes into `cfg.root`; returns the dataset root (with
    `--dry-run`, the shards folder that holds the sbatch scripts)."""
    cfg.validate()
    root = Path(cfg.root)
    shards = shards_dir(root)
    old = root.with_name(root.name + ".old")
    if _is_dataset(old) and not _is_dataset(root):  # killed in the final aggregation: the dataset as it was
        shutil.rmtree(root, ignore_errors=True)
        os.replace(old, root)
    if (_is_dataset(root) or (shards / "plan.json").exists()) and not cfg.resume:
        what = "a dataset" if _is_dataset(root) else "an interrupted recording"
        raise ConfigError(f"{root} already holds {what}; pass --resume to continue it to {cfg.episodes} episodes, "
                          "or choose another --root")
    if root.exists() and not _is_dataset(root) and any(root.iterdir()):
        raise ConfigError(f"{root} exists, is not empty and is not a LeRobot dataset; choose another --root")
    interrupted = json.loads((shards / "plan.json").read_text()) if (shards / "plan.json").exists() else None
    if _is_dataset(root):
        info = json.loads((root / "meta" / "info.json").read_text())
        missing = [k for k in (SIM_DRIVER, SIM_EPISODE_SUCCESS) if k not in info["features"]]
        if missing and feature_meta(info["features"], "recording") is not None:
            raise ConfigError(f"{root} was recorded by an earlier version (it lacks {', '.join(missing)}); "
                              f"copy it into the current format with `modattn-data upgrade --root {root} --out NEW`, "
                              "then --resume NEW")
        _check_compatible(cfg, root, feature_meta(info["features"], "recording"), interrupted)
        if info["total_episodes"] == cfg.episodes and interrupted is None:
            logger.info("%s already holds %d episodes", root, cfg.episodes)
            return root
    elif interrupted is not None:
        _check_compatible(cfg, root, None, interrupted)
    if cfg.policy:
        from modattn_data.record.dagger import check_policy_fits

        check_policy_fits(cfg)
    if not (shards / "plan.json").exists():
        shutil.rmtree(shards, ignore_errors=True)  # logs of a finished run: their completion records would skip shards
    plan = _plan(cfg, root)
    shards_executor, aggregate_executor = _executors(cfg, plan)
    _quiet_datatrove(cfg)
    logger.info("recording %s/%s: episodes %d..%d in %d shards (%s)", cfg.robot, cfg.task, plan["first"],
                plan["last"] - 1, plan["tasks"], cfg.executor)
    if cfg.executor == "slurm" and cfg.dry_run:
        for path in write_slurm_scripts(shards_executor, aggregate_executor):
            logger.info("wrote %s", path)
        return shards
    shards.mkdir(parents=True, exist_ok=True)
    (shards / "plan.json").write_text(json.dumps(plan))
    if cfg.executor == "slurm":
        aggregate_executor.run()  # submits the shards first, then the aggregation as a dependent job
        logger.info("submitted; the dataset appears at %s when the aggregation job ends", root)
        return root
    t0 = time.time()
    watch = _WorkerWatch(shards, plan)
    try:
        with _ProgressBar(cfg, plan), watch:
            shards_executor.run()
    except KeyboardInterrupt:
        if watch.died is not None:
            rank, pid = watch.died
            eps = shard_episodes(plan["first"], plan["last"], rank, plan["tasks"])
            raise ModAttnError(
                f"the process recording shard {rank} (episodes {eps.start}..{eps.stop - 1}, pid {pid}) ended without "
                "finishing: it was killed (the kernel's out-of-memory killer, `kill -9`; `dmesg` tells); the other "
                f"shards were stopped. Every finished episode is kept in {shards}: rerun the same command with --resume "
                "to record the rest (fewer --workers need less memory)") from None
        logger.warning("interrupted: finished episodes are kept in %s; rerun with --resume to continue", shards)
        raise
    aggregate_executor.run()
    shutil.rmtree(shards, ignore_errors=True)
    logger.info("%s: %d episodes in %.0fs", root, cfg.episodes, time.time() - t0)
    return root


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(RecordConfig, argv, prog="modattn-data record")
    try:
        out = record(cfg)
    except KeyboardInterrupt:
        return 130
    if cfg.executor == "slurm" and cfg.dry_run:
        echo(f"sbatch scripts written to {out / 'logs'} (record/ and aggregate/launch_script.slurm); nothing submitted")
    elif cfg.executor == "slurm":
        echo(f"jobs submitted; the dataset will be written to {out}")
    else:
        echo(f"dataset written to {out}")
        if runs := read_runs(out):
            echo(format_run(runs[-1]))
    return 0


def format_run(run: dict) -> str:
    """One line on a run record: its episodes and how they ended."""
    c, p = run["counts"], run["params"]
    endings = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in c["endings"].items())
    who = f"policy {p['policy']} (beta {p['beta']})" if p.get("policy") else "expert"
    return (f"this run ({who}): episodes {run['episode_from']}..{run['episode_to'] - 1}, {c['frames']} frames, "
            f"task done in {c['successes']} of {c['episodes']}; endings: {endings}"
            + (f"; {c['failed_attempts']} failed attempts discarded" if c["failed_attempts"] else ""))


if __name__ == "__main__":
    sys.exit(main())
