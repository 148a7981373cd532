"""`modattn-data record`: scripted demonstrations in the simulated scene, as a LeRobot dataset.

How it stays safe and parallel:

* Every successful episode is written as its own small, finalised LeRobot dataset (a *part*) in
  `<root>.parts/`, under a temporary name that is renamed once complete. An interrupted run loses at
  most the episode in progress; `--resume` records only the missing episodes.
* Episode `i` depends only on `(seed, i)`: its task, target, instruction and layout seeds are
  derived from them, so `--workers K` gives the same episodes whatever K. Workers take episodes by
  index, the last few in the order expected to end the recording soonest (`EpisodeOrder`).
* While recording goes on, a background process merges each run of `SHARD_EPISODES` consecutive
  finished parts into a *shard* (written under a temporary name, renamed, then its parts deleted).
* When all episodes exist they are merged, in episode order, with LeRobot's dataset aggregation
  (what `merge_datasets` runs) into `<root>`; the parts and shards are then removed.

Failed expert attempts are discarded (the episode buffer is cleared) and counted; the episode is
retried on a fresh layout.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import multiprocessing.util
import os
import re
import shutil
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Executor, ProcessPoolExecutor, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import ACTION_NAMES, EPISODES_META, INSTRUCTION_SPLITS, RECORDING_META
from modattn_data.errors import ConfigError
from modattn_data.record import lerobot_speedups
from modattn_data.record.part_writer import PartWriter
from modattn_data.record.processes import helper_core, helper_init, lower_priority, process_context, thread_budget
from modattn_data.record.video_codecs import DEFAULT_VIDEO_CODEC, VIDEO_CODECS, quiet_ffmpeg_log, rgb_encoder
from modattn_data.sim.instructions import generate
from modattn_data.sim.objects import OBJECT_NAMES
from modattn_data.sim.robots import robot_info
from modattn_data.sim.scene import FLOOR_REFLECTANCE, RENDER_SAMPLES
from modattn_data.sim.tasks import TASK_NAMES

logger = logging.getLogger(__name__)

MAX_ATTEMPTS = 20
SHARD_EPISODES = 8  # finished parts (then shards) merged into one shard in the background while recording
SHARD_POLL_S = 1.0  # how often a recording with workers looks for parts to merge
PARTS_POLL_S = 0.02  # how often a recording whose workers are stopping looks for their last parts


@dataclass
class RecordConfig:
    """Record scripted demonstrations as a LeRobot v3.0 dataset."""

    # Robot short name (panda, ur5e, kinova3; also iiwa, sawyer, jaco, untested).
    robot: str = "panda"
    # Task type: pick, push, putdown, or all (episodes cycle through the three).
    task: str = "all"
    # Number of successful episodes the dataset should hold.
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
    # Anti-aliasing samples per pixel of the camera images (0, 2, 4, 8). 0 renders ~1.8x faster
    # without a GPU (benchmarks/render_threads.py, docs/record.md); 4 is MuJoCo's default.
    render_samples: int = 0
    # Video codec of the camera streams: h264 (fast to encode and decode) or libsvtav1 (LeRobot's
    # default, smaller files); see modattn_data/video_codecs.py.
    video_codec: str = DEFAULT_VIDEO_CODEC
    # Parallel recording processes.
    workers: int = 1
    # Continue an existing (or interrupted) dataset to `episodes` episodes.
    resume: bool = False
    # Which instruction phrasings to draw from: train, eval (held-out phrasings) or all.
    instructions: str = "train"
    # Disable the progress bar.
    quiet: bool = False

    def validate(self) -> None:
        try:
            robot_info(self.robot)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.robot = robot_info(self.robot).name
        if self.task not in (*TASK_NAMES, "all"):
            raise ConfigError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASK_NAMES)}, all")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        if not self.root:
            raise ConfigError("--root is required: the directory the dataset is written to")
        if not 16 <= self.camera_size <= 1024:
            raise ConfigError(f"--camera-size must be between 16 and 1024 pixels, got {self.camera_size}")
        if self.camera_size % 2:
            raise ConfigError(f"--camera-size must be even (video encoding needs it), got {self.camera_size}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.render_samples not in RENDER_SAMPLES:
            raise ConfigError(f"--render-samples must be one of {', '.join(map(str, RENDER_SAMPLES))}, got {self.render_samples}")
        if self.video_codec not in VIDEO_CODECS:
            raise ConfigError(f"--video-codec must be one of {', '.join(VIDEO_CODECS)}, got {self.video_codec!r}")
        if self.instructions not in INSTRUCTION_SPLITS:
            raise ConfigError(f"--instructions must be one of {', '.join(INSTRUCTION_SPLITS)}, got {self.instructions!r}")
        if not self.cameras:
            raise ConfigError("at least one camera is needed (--cameras workspace)")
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
    def render_meta(self) -> dict:
        return {"samples": self.render_samples, "floor_reflectance": FLOOR_REFLECTANCE}


@dataclass
class EpisodeSpec:
    """What episode `index` is, derived from (seed, index) alone."""

    index: int
    task: str
    target: str
    instruction: str

    @classmethod
    def make(cls, cfg: RecordConfig, index: int) -> "EpisodeSpec":
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index]))
        task = cfg.tasks[index % len(cfg.tasks)]
        target = OBJECT_NAMES[int(rng.integers(len(OBJECT_NAMES)))]
        return cls(index, task, target, generate(task, target, rng, split=cfg.instructions))

    def layout_seed(self, cfg: RecordConfig, attempt: int) -> int:
        return int(np.random.SeedSequence([cfg.seed, self.index, attempt]).generate_state(1)[0])


def camera_features(camera_size: int, cameras: list[str]) -> dict:
    """The recording's camera streams, one video feature per camera."""
    return {
        f"observation.images.{cam}": {
            "dtype": "video",
            "shape": (camera_size, camera_size, 3),
            "names": ["height", "width", "channels"],
        }
        for cam in cameras
    }


def dataset_features(camera_size: int, cameras: list[str], joint_names: list[str]) -> dict:
    feats = camera_features(camera_size, cameras)
    feats.update(
        {
            "observation.state": {"dtype": "float32", "shape": (len(joint_names) + 1,), "names": joint_names + ["gripper"]},
            "action": {"dtype": "float32", "shape": (7,), "names": list(ACTION_NAMES)},
            "sim.ee_pos": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
            "sim.object_pos": {
                "dtype": "float32",
                "shape": (3 * len(OBJECT_NAMES),),
                "names": [f"{o}_{a}" for o in OBJECT_NAMES for a in "xyz"],
            },
            "sim.target_pos": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
            "sim.target_index": {"dtype": "int64", "shape": (1,), "names": ["target_index"]},
            "sim.task_index": {"dtype": "int64", "shape": (1,), "names": ["task_index"]},
        }
    )
    return feats


def step_frame(env, cameras: list[str], obs: dict, goal: np.ndarray, target_index: int, task_index: int,
               instruction: str) -> dict:
    """The dataset frame (`dataset_features`) of one control step: `obs` from `env.step`, `goal` the
    expert's absolute pose target."""
    objects = env.world_to_base(env.object_pos_world())
    frame = {f"observation.images.{cam}": obs[f"{cam}_image"] for cam in cameras}
    frame.update(
        {
            "observation.state": np.concatenate([env.arm_qpos(), [env.gripper_opening()]]).astype(np.float32),
            "action": goal.astype(np.float32),
            "sim.ee_pos": env.world_to_base(env.grip_site_pos_world()).astype(np.float32),
            "sim.object_pos": objects.reshape(-1).astype(np.float32),
            "sim.target_pos": objects[target_index].astype(np.float32),
            "sim.target_index": np.array([target_index], dtype=np.int64),
            "sim.task_index": np.array([task_index], dtype=np.int64),
            "task": instruction,
        }
    )
    return frame


# ----------------------------------------------------------------------------------------------
# One episode -> one part dataset
# ----------------------------------------------------------------------------------------------
class EpisodeRecorder:
    """Owns one scene and writes episodes as part datasets; one per process."""

    def __init__(self, cfg: RecordConfig, processes: int = 1, start_helpers: Callable[[], object] | None = None):
        """`processes`: how many recorders share the machine (one per worker). `start_helpers` runs
        after the part writer has started and before the scene is built: the moment to start other
        helper processes (they can still be forked, see processes.py)."""
        import datasets

        from modattn_data.sim.scene import make_env

        datasets.disable_progress_bars()  # LeRobot's per-episode `map` bars would break up the recorder's bar
        self.cfg = cfg
        # Mesa's software rasteriser (llvmpipe, what EGL renders with on a machine without a GPU) and
        # the video encoder each start one thread per core by default. Each recorder gets its share
        # of the cores for both. With more than one core to itself, its part writer runs in the
        # background and fills the cores the renderer leaves idle while the physics runs
        # (docs/record.md: where the recorder spends its time). Alone on the machine, the writer
        # keeps to one core (processes.helper_core), and its encoder to one thread there.
        share = thread_budget(processes)
        core = helper_core() if processes == 1 and share > 1 else None
        self.encoder_threads = 1 if core is not None else share
        render_threads = share
        # Before the scene exists, so that the writer process can be forked (see processes.can_fork).
        images = {key: f["shape"] for key, f in camera_features(cfg.camera_size, cfg.cameras).items()}
        self.writer = PartWriter(background=share > 1, core=core, image_shapes=images)
        try:
            if start_helpers is not None:
                start_helpers()
            with _llvmpipe_threads(render_threads):
                self.env = make_env(cfg.robot, camera_size=cfg.camera_size, cameras=tuple(cfg.cameras),
                                    render_samples=cfg.render_samples)
                self.env.reset()
        except BaseException:
            self.writer.close()
            raise
        self.joint_names = self.env.arm_joint_names()
        self.features = dataset_features(cfg.camera_size, cfg.cameras, self.joint_names)

    def recording_meta(self) -> dict:
        env, cfg = self.env, self.cfg
        robot = env.robots[0]
        grip_site = robot.gripper["right"].important_sites["grip_site"]
        return {
            "robot": cfg.robot,
            "robosuite_robot": robot_info(cfg.robot).robosuite_name,
            "gripper": type(robot.gripper["right"]).__name__,
            "grip_site": grip_site,
            "cameras": list(cfg.cameras),
            "camera_size": [cfg.camera_size, cfg.camera_size],
            # how the images were rendered; datasets without this entry predate it (MuJoCo's 4
            # samples and robosuite's 1%-reflective floor)
            "render": cfg.render_meta,
            "video_codec": cfg.video_codec,
            "fps": int(env.control_freq),
            "tasks": list(cfg.tasks),
            "objects": list(OBJECT_NAMES),
            "instructions": cfg.instructions,
            "seed": cfg.seed,
            "action": "absolute grip-site goal [x, y, z, roll, pitch, yaw (extrinsic xyz, rad), gripper (-1 open, +1 closed)] in the robot base frame",
            "frame": "robot base (robot0_base body), metres",
        }

    def record(self, index: int, part_dir: Path) -> dict:
        """Record episode `index` into `part_dir` (atomically); returns its metadata. The part is
        written in the background: it is on disk after the next `record` or after `flush`/`close`."""
        from modattn_data.sim.episode import run_expert_episode

        cfg, env, writer = self.cfg, self.env, self.writer
        spec = EpisodeSpec.make(cfg, index)
        tmp = part_dir.with_name(part_dir.name + ".tmp")
        writer.begin(tmp, self.create_kwargs())
        target_index = OBJECT_NAMES.index(spec.target)
        task_index = TASK_NAMES.index(spec.task)

        def on_step(obs: dict, goal: np.ndarray) -> None:
            writer.add_frame(step_frame(env, cfg.cameras, obs, goal, target_index, task_index, spec.instruction))

        failed = 0
        for attempt in range(MAX_ATTEMPTS):
            seed = spec.layout_seed(cfg, attempt)
            result = run_expert_episode(env, spec.task, spec.target, seed, on_step=on_step)
            if result.success:
                break
            failed += 1
            logger.debug("episode %d attempt %d failed (%s)", index, attempt, result.final_state)
            writer.discard()
        else:
            writer.abandon(tmp)
            raise RuntimeError(
                f"the {spec.task} expert failed {MAX_ATTEMPTS} times in a row on episode {index} "
                f"({cfg.robot}, target {spec.target}); this robot may not suit the scene"
            )
        meta = {
            "episode_index": index,
            "robot": cfg.robot,
            "task": spec.task,
            "target": spec.target,
            "target_index": target_index,
            "instruction": spec.instruction,
            "seed": cfg.seed,
            "layout_seed": seed,
            "attempt": attempt,
            "failed_attempts": failed,
            "layout": result.layout,
            "expert_success": True,
            "num_frames": result.num_frames,
            "plan": result.plan_info,
        }
        writer.save(tmp, part_dir, {
            EPISODES_META: json.dumps(meta) + "\n",
            RECORDING_META: json.dumps(self.recording_meta(), indent=2) + "\n",
        })
        return meta

    def create_kwargs(self) -> dict:
        """`LeRobotDataset.create`'s arguments for one part (all but `root`)."""
        return dict(
            repo_id=self.cfg.repo_id,
            fps=int(self.env.control_freq),
            features=self.features,
            robot_type=self.cfg.robot,
            use_videos=True,
            video_backend="pyav",
            # Encode frames while the simulation runs, instead of writing PNGs and encoding them at
            # save_episode (docs/record.md: where the recorder spends its time).
            streaming_encoding=True,
            encoder_threads=self.encoder_threads,
            rgb_encoder=rgb_encoder(self.cfg.video_codec),
        )

    def flush(self) -> None:
        """Wait until every recorded episode's part is on disk."""
        self.writer.flush()

    def close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.env.close()


@contextmanager
def _llvmpipe_threads(n: int):
    """LP_NUM_THREADS=n while the scene's rendering context is created (llvmpipe reads it then),
    unless the user exported a value; restored afterwards."""
    if "LP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["LP_NUM_THREADS"] = str(n)
    try:
        yield
    finally:
        del os.environ["LP_NUM_THREADS"]


_WORKER: EpisodeRecorder | None = None


def _worker_init(cfg: RecordConfig) -> None:
    global _WORKER
    helper_init()
    _WORKER = EpisodeRecorder(cfg, processes=cfg.workers)
    # The last episode's part is still being written when the pool stops this worker: flush it first.
    # multiprocessing runs finalizers by exit priority when the worker exits; this one must run before
    # the writer queues' own (priority 10), which stop the threads that send the requests. The scene
    # is freed with the process: robosuite's `close` would run a full garbage collection of the
    # worker's heap, CPU taken from the final merge, which runs meanwhile.
    multiprocessing.util.Finalize(_WORKER, _WORKER.writer.close, exitpriority=100)


def _worker_features() -> dict:
    assert _WORKER is not None
    return _WORKER.features


def _worker_record(index: int, part_dir: str) -> dict:
    assert _WORKER is not None
    return _WORKER.record(index, Path(part_dir))


# ----------------------------------------------------------------------------------------------
# The whole recording
# ----------------------------------------------------------------------------------------------
def parts_dir_for(root: Path) -> Path:
    return root.with_name(root.name + ".parts")


def _part_name(index: int) -> str:
    return f"episode_{index:06d}"


def _existing_episodes(root: Path) -> int:
    info = root / "meta" / "info.json"
    if not info.exists():
        return 0
    return int(json.loads(info.read_text())["total_episodes"])


def _check_compatible(cfg: RecordConfig, meta_path: Path, features: dict) -> None:
    """Refuse to extend a dataset recorded with another robot, fps, cameras or features."""
    if not meta_path.exists():
        raise ConfigError(f"{meta_path.parent.parent} is not a modattn recording ({meta_path.name} missing); choose another --root")
    old = json.loads(meta_path.read_text())
    problems = []
    for check in (
        ("robot", cfg.robot),
        ("cameras", list(cfg.cameras)),
        ("camera_size", [cfg.camera_size, cfg.camera_size]),
        ("tasks", list(cfg.tasks)),
        ("seed", cfg.seed),
        ("instructions", cfg.instructions),
        ("render", cfg.render_meta),
        # recordings without this entry predate the option and were written with LeRobot's default
        ("video_codec", cfg.video_codec, "libsvtav1"),
    ):
        key, new, *missing = check
        had = old.get(key, *missing)
        if had != new:
            problems.append(f"{key}: dataset has {had!r}, this run asks for {new!r}")
    info_path = meta_path.parent / "info.json"
    if info_path.exists():
        info = json.loads(info_path.read_text())
        if info.get("fps") != 20:
            problems.append(f"fps: dataset has {info.get('fps')}, the recorder writes 20")
        old_feats = {k: (v["dtype"], tuple(v["shape"])) for k, v in info["features"].items() if k in features}
        new_feats = {k: (v["dtype"], tuple(v["shape"])) for k, v in features.items()}
        if old_feats != new_feats:
            problems.append(f"features differ: dataset has {sorted(old_feats)}, this run writes {sorted(new_feats)}")
    if problems:
        raise ConfigError(
            f"cannot resume {meta_path.parent.parent}: it was recorded with other settings ("
            + "; ".join(problems)
            + "). Use the same options as the first run, or another --root."
        )


def _shard_name(first: int, last: int) -> str:
    return f"shard_{first:06d}_{last:06d}"


def finished_units(parts: Path) -> list[tuple[int, int, Path]]:
    """The finished parts (one episode) and shards (consecutive episodes) in `parts`, as sorted
    (first episode, last episode, folder); unfinished `.tmp` folders are not listed."""
    units = []
    if parts.exists():
        for d in parts.iterdir():
            if (episodes := _unit_range(d)) is not None:
                units.append((*episodes, d))
    return sorted(units)


def _unit_range(d: Path) -> tuple[int, int] | None:
    """(first, last) episode of a part or shard folder, None for any other name."""
    m = re.fullmatch(r"episode_(\d{6})|shard_(\d{6})_(\d{6})", d.name)
    if m is None:
        return None
    return (int(m[1]), int(m[1])) if m[1] else (int(m[2]), int(m[3]))


def _drop_parts_inside_shards(parts: Path) -> None:
    """A run killed between writing a shard and deleting its sources leaves both: keep the shard
    (parts or smaller shards inside a larger shard are dropped)."""
    units = finished_units(parts)
    shards = [(a, b, d) for a, b, d in units if d.name.startswith("shard_")]
    for a, b, d in units:
        if any(lo <= a and b <= hi and s != d for lo, hi, s in shards):
            shutil.rmtree(d, ignore_errors=True)


def _aggregate(cfg: RecordConfig, sources: list[Path], out: Path, reindex: bool) -> None:
    """Write `sources` (datasets of this recording, in episode order) as one dataset at `out`."""
    # `aggregate_datasets` is what LeRobot's `merge_datasets` runs; called directly it works from the
    # sources' metadata alone, without opening every source as a LeRobotDataset and re-opening the
    # result; `appends_written_once` writes each of its files once instead of once per source
    # (docs/record.md).
    from lerobot.datasets.aggregate import aggregate_datasets

    shutil.rmtree(out, ignore_errors=True)
    if len(sources) == 1:
        shutil.copytree(sources[0], out)
    else:
        with lerobot_speedups.episode_metadata_from_arrow(), lerobot_speedups.appends_written_once():
            aggregate_datasets(
                repo_ids=[cfg.repo_id] * len(sources), aggr_repo_id=cfg.repo_id, roots=sources, aggr_root=out
            )
    episodes = []
    for p in sources:
        episodes += [json.loads(line) for line in (p / "meta" / EPISODES_META).read_text().splitlines() if line]
    if reindex:
        for new_index, ep in enumerate(episodes):
            ep["episode_index"] = new_index
    (out / "meta" / EPISODES_META).write_text("".join(json.dumps(e) + "\n" for e in episodes))
    shutil.copy(sources[-1] / "meta" / RECORDING_META, out / "meta" / RECORDING_META)


def _next_merge(units: list[tuple[int, int, Path]], final_stretch: bool) -> list[Path]:
    """The sources of the next background merge among the finished `units` (sorted), or []."""
    runs: list[list[tuple[int, int, Path]]] = []  # maximal runs of consecutive episodes
    for unit in units:
        if runs and unit[0] == runs[-1][-1][1] + 1:
            runs[-1].append(unit)
        else:
            runs.append([unit])
    if final_stretch:
        longest = max(runs, key=len, default=[])
        return [d for _, _, d in longest] if len(longest) > 1 else []
    for run in runs:
        same: list[tuple[int, int, Path]] = []  # consecutive units of one size
        for unit in run:
            if same and unit[1] - unit[0] != same[-1][1] - same[-1][0]:
                same = []
            same.append(unit)
            if len(same) == SHARD_EPISODES:
                return [d for _, _, d in same]
    return []


def make_shard(cfg: RecordConfig, sources: list[Path]) -> Path:
    """Merge consecutive finished parts and shards into one shard (atomically), then delete them.

    Run in the background while recording goes on, so that the final merge reads a few shards
    instead of one part per episode (each source costs LeRobot a metadata load and a file append;
    docs/record.md)."""
    first, last = _unit_range(sources[0])[0], _unit_range(sources[-1])[1]
    shard = sources[0].with_name(_shard_name(first, last))
    tmp = shard.with_name(shard.name + ".tmp")
    _aggregate(cfg, sources, tmp, reindex=False)
    os.replace(tmp, shard)
    for d in sources:
        shutil.rmtree(d, ignore_errors=True)
    return shard


def _await_parts(parts: Path, episodes: list[int], while_: Callable[[], bool]) -> None:
    """Wait until `parts` holds every episode of `episodes` (as parts or shards), for as long as
    `while_()` is true (the workers that write them are running)."""
    wanted = set(episodes)
    while while_():
        if wanted <= {i for a, b, _ in finished_units(parts) for i in range(a, b + 1)}:
            return
        time.sleep(PARTS_POLL_S)


def merge_parts(cfg: RecordConfig, root: Path, sources: list[Path]) -> None:
    """Merge `root` (if it holds episodes) and the parts and shards `sources` into `root`, in order."""
    sources = ([root] if _existing_episodes(root) else []) + list(sources)
    merging = root.with_name(root.name + ".merging")
    _aggregate(cfg, sources, merging, reindex=True)
    old = root.with_name(root.name + ".old")
    if root.exists():
        os.replace(root, old)
    os.replace(merging, root)
    shutil.rmtree(old, ignore_errors=True)


class ShardMaker:
    """Merges finished parts into shards in the background, one merge at a time (see `poll`). A
    failed merge only leaves its sources as they were.

    `start("process")` starts a helper process now (forked on Linux: call it before this process
    renders); `start("thread")` merges in a thread of this process, for when the recording runs in
    worker processes and this one only waits for them."""

    def __init__(self, cfg: RecordConfig, parts: Path):
        self.cfg, self.parts = cfg, parts
        self.pool: Executor | None = None
        self.future = None
        self.stretched = False  # the final-stretch merge has been considered

    def start(self, kind: str) -> "ShardMaker":
        if kind == "process":
            # beside a one-worker recording; at low priority on its writer's core, when it has one
            self.pool = ProcessPoolExecutor(1, mp_context=process_context(), initializer=_merger_init,
                                            initargs=(thread_budget(1) > 1, helper_core()))
            self.pool.submit(int).result()  # start the process now, before any rendering context exists
        elif kind == "thread":
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="modattn-shards")
        else:
            raise ValueError(f"unknown ShardMaker kind {kind!r}")
        return self

    def poll(self, final_stretch: bool = False) -> None:
        """Start the next merge, unless one is running: SHARD_EPISODES consecutive units of the same
        size (parts, then shards of 8, of 64, ...), so that a long recording ends with few sources
        for the final merge. `final_stretch` (no episode left to start): merge every consecutive
        finished unit now, while the last episodes are recorded."""
        if self.future is not None:
            if not self.future.done():
                return
            self._collect()
        # one merge of everything in the final stretch: a later one could still run at the end
        run = _next_merge(finished_units(self.parts), final_stretch and not self.stretched)
        self.stretched |= final_stretch
        if run:
            if self.pool is None:
                self.start("thread")
            self.future = self.pool.submit(make_shard, self.cfg, run)

    def _collect(self) -> None:
        try:
            logger.debug("wrote %s", self.future.result())
        except Exception as e:  # the parts stay; the final merge reads them instead
            logger.warning("could not merge parts into a shard (%s); they are merged at the end", e)
        self.future = None

    def close(self) -> None:
        """Wait for the merge in progress (if any) and stop the process."""
        if self.future is not None:
            self.future.exception()
            self._collect()
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def _merger_init(background: bool, core: int | None) -> None:
    import datasets

    datasets.disable_progress_bars()
    helper_init()
    quiet_ffmpeg_log()
    if background:
        lower_priority(core)


class EpisodeOrder:
    """Which episode a worker that is free records next.

    By index, so that consecutive parts can be merged into shards while recording goes on, except
    for the last `final_window` episodes: each worker takes the next episode when it finishes one,
    so the recording ends when the last episode does, while the other workers may have nothing left
    to do. For those, the free worker gets the first episode of the order that would end them all
    soonest (every order of the remaining ones is tried; each goes to the worker free first), given
    when the running episodes are expected to end.

    An episode's expected length in frames is the mean of this run's finished episodes of its task
    (of all finished episodes while none of that task has); seconds per frame are those of the
    finished episodes, failed attempts included. Until an episode has finished the order stays by
    index. Which worker records an episode never changes it (it depends on the seed and its index).
    """

    MAX_SEARCH = 6  # remaining episodes whose every order is tried (6! = 720)

    def __init__(self, cfg: RecordConfig, todo: list[int], final_window: int):
        self._remaining = sorted(todo)
        self._task = {i: EpisodeSpec.make(cfg, i).task for i in todo}
        self._final_window = min(final_window, self.MAX_SEARCH)
        self._frames: dict[str, list[int]] = {}
        self._seconds = 0.0  # of the finished episodes
        self._running: dict[int, float] = {}  # episode -> when it was handed out

    def __len__(self) -> int:
        return len(self._remaining)

    def finished(self, meta: dict, now: float) -> None:
        """Note that the episode of `meta` (from `EpisodeRecorder.record`) ended at time `now`."""
        self._frames.setdefault(meta["task"], []).append(meta["num_frames"])
        self._seconds += now - self._running.pop(meta["episode_index"], now)

    def expected_frames(self, index: int) -> float:
        lengths = self._frames.get(self._task[index]) or [n for ns in self._frames.values() for n in ns]
        return float(np.mean(lengths)) if lengths else 0.0

    def pop(self, now: float) -> int:
        """The episode for a worker that is free at time `now` (it counts as started then)."""
        frames = sum(n for ns in self._frames.values() for n in ns)
        if len(self._remaining) > self._final_window or not frames:
            chosen = self._remaining[0]
        else:
            per_frame = self._seconds / frames
            seconds = {i: self.expected_frames(i) * per_frame for i in self._remaining}
            # when each worker is free: this one now, the others when their episode should end
            free = [now] + [max(start + self.expected_frames(i) * per_frame, now) for i, start in self._running.items()]

            def end_of_all(order: tuple[int, ...]) -> float:
                ends = sorted(free)
                for i in order:
                    heapq.heappush(ends, heapq.heappop(ends) + seconds[i])
                return max(ends)

            # min keeps the first of equal orders: the one by index
            chosen = min(itertools.permutations(self._remaining), key=end_of_all)[0]
        self._remaining.remove(chosen)
        self._running[chosen] = now
        return chosen


def _record_episodes(cfg: RecordConfig, parts: Path, todo: list[int], recorder: EpisodeRecorder | None,
                     pool: ProcessPoolExecutor | None, shards: ShardMaker) -> dict:
    """Record the episodes `todo` as parts, in this process (`recorder`) or in the pool's workers."""
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), unit="ep", disable=cfg.quiet,
               desc=f"record {cfg.robot}/{cfg.task}", dynamic_ncols=True)
    stats = {"frames": 0, "failed": 0, "done": 0, "t0": time.time()}

    def account(meta: dict) -> None:
        stats["frames"] += meta["num_frames"]
        stats["failed"] += meta["failed_attempts"]
        stats["done"] += 1
        rate = stats["done"] / (stats["done"] + stats["failed"])
        fps = stats["frames"] / max(time.time() - stats["t0"], 1e-9)
        bar.set_postfix(success=f"{100 * rate:.0f}%", failed=stats["failed"], fps=f"{fps:.1f}")
        bar.update(1)

    try:
        if pool is None:
            for n, i in enumerate(todo):
                account(recorder.record(i, parts / _part_name(i)))
                if n < len(todo) - 1:  # after the last episode, the final merge takes over
                    shards.poll(final_stretch=n == len(todo) - 2)  # the next episode is the last
        else:
            order = EpisodeOrder(cfg, todo, final_window=2 * cfg.workers)
            pending: set = set()

            def submit() -> None:  # an episode for each free worker
                while order and len(pending) < cfg.workers:
                    i = order.pop(time.monotonic())
                    pending.add(pool.submit(_worker_record, i, str(parts / _part_name(i))))

            try:
                submit()
                while pending:
                    # parts land on disk after their episode returns: look for merges now and then
                    finished, pending = wait(pending, timeout=SHARD_POLL_S, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        meta = fut.result()
                        order.finished(meta, time.monotonic())
                        account(meta)
                    submit()
                    if pending:  # once all are done, the final merge takes over
                        shards.poll(final_stretch=not order)  # none left to start
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    finally:
        bar.close()
    return stats


def record(cfg: RecordConfig) -> Path:
    """Record `cfg.episodes` successful episodes into `cfg.root`; returns the dataset root."""
    cfg.validate()
    root = Path(cfg.root)
    parts = parts_dir_for(root)
    have = _existing_episodes(root)
    dataset_exists = (root / "meta" / "info.json").exists()
    if (dataset_exists or parts.exists()) and not cfg.resume:
        what = f"a dataset with {have} episodes" if dataset_exists else "an interrupted recording"
        raise ConfigError(
            f"{root} already holds {what}; pass --resume to continue it to {cfg.episodes} episodes, "
            "or choose another --root"
        )
    if root.exists() and not dataset_exists and any(root.iterdir()):
        raise ConfigError(f"{root} exists, is not empty and is not a LeRobot dataset; choose another --root")
    if have > cfg.episodes:
        raise ConfigError(f"{root} already holds {have} episodes, more than --episodes {cfg.episodes}")

    for tmp in parts.glob("*.tmp"):
        shutil.rmtree(tmp, ignore_errors=True)
    _drop_parts_inside_shards(parts)
    covered = {i for first, last, _ in finished_units(parts) for i in range(first, last + 1)}
    todo = [i for i in range(have, cfg.episodes) if i not in covered]
    parallel = cfg.workers > 1 and len(todo) > 1
    shards = ShardMaker(cfg, parts)

    recorder: EpisodeRecorder | None = None
    pool: ProcessPoolExecutor | None = None
    closing: threading.Thread | None = None  # the workers' pool, stopping
    try:
        # The scene's features decide compatibility with what is on disk. With workers, the first
        # worker to start reports them, so that the main process builds no scene of its own.
        if parallel:
            pool = ProcessPoolExecutor(min(cfg.workers, len(todo)), mp_context=process_context(),
                                       initializer=_worker_init, initargs=(cfg,))
            features = pool.submit(_worker_features).result()
            shards.start("thread")  # this process only waits for the workers
        else:
            # the shard merger starts before this process renders (see ShardMaker)
            start = (lambda: shards.start("process")) if len(todo) >= SHARD_EPISODES else None
            recorder = EpisodeRecorder(cfg, start_helpers=start)
            features = recorder.features
        if dataset_exists:
            _check_compatible(cfg, root / "meta" / RECORDING_META, features)
        for _, _, done in finished_units(parts):
            _check_compatible(cfg, done / "meta" / RECORDING_META, features)
        parts.mkdir(parents=True, exist_ok=True)
        logger.info(
            "recording %s/%s: %d episodes wanted, %d in the dataset, %d finished parts, %d to record",
            cfg.robot, cfg.task, cfg.episodes, have, cfg.episodes - have - len(todo), len(todo),
        )
        stats = _record_episodes(cfg, parts, todo, recorder, pool, shards)
        if pool is not None:
            # Each worker writes its last part as it stops: merge as soon as the parts are on disk,
            # while the workers go on closing their scenes and part writers.
            closing = threading.Thread(target=pool.shutdown, name="modattn-workers-stop", daemon=True)
            closing.start()
            pool = None
    except KeyboardInterrupt:
        n = sum(last - first + 1 for first, last, _ in finished_units(parts))
        logger.warning("interrupted: %d finished episodes are kept in %s; rerun with --resume to continue", have + n, parts)
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if recorder is not None:
            recorder.close()
        shards.close()

    try:
        if closing is not None:
            _await_parts(parts, todo, while_=closing.is_alive)
        units = [(a, b, d) for a, b, d in finished_units(parts) if a >= have]
        got = [i for a, b, _ in units for i in range(a, b + 1)]
        if missing := sorted(set(range(have, cfg.episodes)) - set(got)):
            raise RuntimeError(
                f"episodes {missing} were recorded but their parts are not in {parts}: a part writer failed "
                "(its error is above); rerun with --resume to record them again"
            )
        if got != list(range(have, cfg.episodes)):
            raise RuntimeError(f"internal error: {parts} holds episodes {got}, expected {have}..{cfg.episodes - 1}")
        if units:
            t = time.time()
            merge_parts(cfg, root, [d for _, _, d in units])
            logger.info("merged %d episodes (%d parts and shards) into %s in %.1fs", len(got), len(units), root,
                        time.time() - t)
        shutil.rmtree(parts, ignore_errors=True)
    finally:
        if closing is not None:
            closing.join()
    elapsed = time.time() - stats["t0"]
    logger.info(
        "%s: %d episodes (%d recorded now, %d failed attempts discarded), %d frames in %.0fs",
        root, cfg.episodes, stats["done"], stats["failed"], stats["frames"], elapsed,
    )
    return root


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(RecordConfig, argv, prog="modattn-data record")
    quiet_ffmpeg_log()  # the final merge's muxer notes
    try:
        root = record(cfg)
    except KeyboardInterrupt:
        return 130
    echo(f"dataset written to {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
