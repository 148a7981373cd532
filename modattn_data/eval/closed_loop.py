"""`modattn-data eval`: roll a trained LeRobot policy out in the simulated scene.

Works with any LeRobot policy trained on a modattn recording (ModAttn, or a baseline such as ACT):
the checkpoint is loaded with LeRobot's own `from_pretrained` and processor pipelines, fed the
scene's camera image, joint state and a fresh instruction, and its absolute end-effector goals are
sent to the same OSC controller the experts use. Episodes are drawn like the recorder's (seeded
layouts, targets, instructions, by default from the held-out `eval` phrasings) but with seeds that
recording never uses: episode ``i`` is `draw_eval_episode(seed, i, tasks, instructions)` (the tasks
cycle with ``i``), so every result is reproducible from (seed, index). By default
``--episodes-per-task 30`` (90 episodes for ``--task all``); ``--episodes N`` sets the total instead.

Language tests (file formats: `modattn_data.eval.language`):

* ``--instructions-file FILE`` (``task<TAB>target<TAB>sentence`` lines): the file decides the
  episodes — episode ``i`` plays line ``i`` (task, target and sentence, the sentence given to the
  policy unchanged) in the layout of evaluation episode ``i`` of ``--seed``; with
  ``--instructions-file-repeats K`` the file is played K times over (episode ``i`` plays line
  ``i mod lines``, each pass in new layouts). ``--task``, ``--episodes``, ``--episodes-per-task`` and
  ``--synonyms`` are refused with it; ``--instructions`` is not used.
* ``--synonyms FILE`` (``object<TAB>synonym`` lines): the generated instructions name the target by
  one of its synonyms (drawn from (seed, index)) instead of the template's object phrase; episodes,
  layouts and the rest of each sentence are those of the same run without ``--synonyms``.

Reported: success per task and overall with its 95% Wilson score interval
(`modattn_data.eval.stats`); for every failed episode one failure category computed from the
simulator state (`modattn_data.eval.failures`); for policies that expose their modules (ModAttn's
`select_action_with_modules`), the paper's module errors in cm — TAR3D, EE3D and DISP against the
simulator's truth — averaged over all steps, LANG's accuracy (the fraction of steps it names the
target) and LANG's mean softmax probability of the target (``LANG_p``: how sure it is; a
``class_readers`` module reads that softmax). ``--video`` writes an mp4 per episode with the
`modattn-data render` overlay drawn live (TAR2D's attention, LANG's object, TAR3D / EE3D projected
with the scene camera's calibration, |DISP|); a policy without modules gets the plain frames.

Output folder (``--out``, default ``<policy>/eval/<robot>``):

* ``results.json`` — ``{"summary": ..., "episodes": [...]}``. Each episode: ``index``, ``task``,
  ``target``, ``instruction``, ``seed`` (layout seed), ``success``, ``failure`` (a category of
  `FAILURE_CATEGORIES`, None on success), ``steps``, ``end_state`` (the task predicate's terms at
  the last step, `Rollout.end_state`: which one failed), ``TAR3D_cm`` / ``EE3D_cm`` / ``DISP_cm`` /
  ``LANG_acc`` / ``LANG_p`` (None for a policy without that module); ``line`` (the instructions file's line
  number) with ``--instructions-file``, ``synonym`` (the target's name in the instruction, None for
  an object without synonyms) with ``--synonyms``. The summary::

      episodes, successes, success_rate, success_ci95: [lo, hi]      all episodes
      failures: {category: count}                                    every category, zeros included
      TAR3D_cm, EE3D_cm, DISP_cm, LANG_acc, LANG_p                   mean over episodes (or None)
      tasks: {task: {episodes, successes, success_rate, success_ci95, failures,
                     TAR3D_cm, EE3D_cm, DISP_cm, LANG_acc, LANG_p}}  each task evaluated
      policy, robot, seed, instructions, episodes_per_task (both None when not used), max_steps,
      render_samples, camera_view, device, action_execution: {n_action_steps, temporal_ensemble_coeff}, seconds
      run: {argv, git_commit, git_dirty, machine: {platform, python, cpu_count}}
      instructions_file: {path, sha256, entries, repeats}            with --instructions-file
      per_instruction: [{task, target, instruction, lines, episodes, successes, success_rate,
                         success_ci95}]                              with --instructions-file: one
                                                                     per distinct (task, target, sentence)
      synonyms: {path, sha256, entries, objects: {object: [synonym, ...]}}   with --synonyms

  ``run.argv`` is the command as given; ``git_commit`` / ``git_dirty`` describe the checkout the
  package was run from (None outside a git checkout).
* ``results.md`` — the same per task as a markdown table, LANG's accuracy and probability of the target
  included (and per sentence with ``--instructions-file``).
* ``episode_NNN.mp4`` — with ``--video``.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.contract import DEFAULT_CAMERA_VIEW
from modattn_data.errors import ConfigError
from modattn_data.eval.failures import FAILURE_CATEGORIES
from modattn_data.eval.rollout import EvalEpisode, Rollout, draw_eval_episode, file_episode
from modattn_data.eval.stats import wilson_interval
from modattn_data.sim.options import check_scene_options
from modattn_data.sim.tasks import TASK_NAMES

logger = logging.getLogger(__name__)

MODULE_METRICS = ("TAR3D_cm", "EE3D_cm", "DISP_cm", "LANG_acc", "LANG_p")
ATTENTION_MODULE = "TAR2D"  # whose image attention the --video overlay draws
DEFAULT_EPISODES_PER_TASK = 30


@dataclass
class EvalConfig:
    """Roll a policy out in the simulated scene and report success rates and module errors."""

    # Checkpoint folder (…/checkpoints/last/pretrained_model) or any folder saved by save_pretrained.
    policy: str = ""
    robot: str = "panda"
    # pick, push, putdown or all.
    task: str = "all"
    # Episodes of each task (episode i plays task i mod the number of tasks); default 30.
    episodes_per_task: int | None = None
    # Total number of episodes instead (overrides --episodes-per-task).
    episodes: int | None = None
    seed: int = 0
    # Instruction phrasings: eval (held out from training), train or all.
    instructions: str = "eval"
    # Tab-separated lines task<TAB>target object<TAB>sentence, one per episode, in order: the file
    # decides the episodes (not with --task, --episodes, --episodes-per-task or --synonyms); each
    # sentence goes to the policy as written. Layouts are those of the same episode index without it.
    instructions_file: str = ""
    # --instructions-file: play the file this many times (each pass in new layouts).
    instructions_file_repeats: int = 1
    # Tab-separated lines object<TAB>synonym (several per object allowed): the generated instructions
    # name the target by one of its synonyms instead of the template's name (the synonym test).
    synonyms: str = ""
    # Where to write results.json, results.md (and videos when --video); default <policy>/eval/<robot>.
    out: str = ""
    # Save an mp4 per episode, with the module overlay for policies that expose their modules.
    video: bool = False
    # --video: frame size in pixels (even).
    video_size: int = 448
    device: str = "cpu"
    # Cap on control steps per episode (default: per task, 200-320 steps = 10-16 s).
    max_steps: int | None = None
    # Anti-aliasing samples per pixel (0, 2, 4, 8); use what the training data was recorded with
    # (`render.samples` of the recording metadata in the dataset's meta/info.json, see docs/data_contract.md).
    render_samples: int = 0
    # Pose of the workspace camera, framed or wide: use the view the training data was recorded with
    # (`camera_view` of the recording metadata; recordings without it used framed).
    camera_view: str = DEFAULT_CAMERA_VIEW
    # Action execution, overriding the checkpoint's (for policies with these options, e.g. ModAttn, ACT):
    # actions of each predicted chunk played before predicting again, and ACT's temporal ensembling
    # coefficient (needs --n-action-steps 1).
    n_action_steps: int | None = None
    temporal_ensemble_coeff: float | None = None
    # Processes playing episodes at once (each loads the policy and builds its own scene); the
    # results do not depend on it.
    workers: int = 1
    # Keep the finished episodes of an interrupted run of the same evaluation in --out and play the rest.
    resume: bool = False
    quiet: bool = False

    def validate(self) -> None:
        if not self.policy:
            raise ConfigError("--policy is required: a checkpoint folder (e.g. outputs/train/…/checkpoints/last/pretrained_model)")
        check_policy_folder(self.policy)
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.episodes_per_task is not None and self.episodes_per_task < 1:
            raise ConfigError(f"--episodes-per-task must be >= 1, got {self.episodes_per_task}")
        self._check_language_files()
        self.robot = check_scene_options(self.robot, self.task, self.n_episodes, self.instructions, self.render_samples,
                                         self.camera_view)
        if self.video and (self.video_size < 64 or self.video_size % 2):
            raise ConfigError(f"--video-size must be an even number of pixels >= 64, got {self.video_size}")

    def _check_language_files(self) -> None:
        from modattn_data.eval.language import read_instructions_file, read_synonyms_file

        self._lines = self._synonyms = None
        if self.instructions_file_repeats < 1:
            raise ConfigError(f"--instructions-file-repeats must be >= 1, got {self.instructions_file_repeats}")
        if self.instructions_file:
            clash = [opt for opt, given in (("--task", self.task != "all"), ("--episodes", self.episodes is not None),
                                            ("--episodes-per-task", self.episodes_per_task is not None),
                                            ("--synonyms", bool(self.synonyms))) if given]
            if clash:
                raise ConfigError(f"--instructions-file decides the episodes (one per line, with its task): leave "
                                  f"{', '.join(clash)} out, or drop --instructions-file")
            self._lines = read_instructions_file(self.instructions_file)
        elif self.instructions_file_repeats != 1:
            raise ConfigError("--instructions-file-repeats needs --instructions-file")
        if self.synonyms:
            self._synonyms = read_synonyms_file(self.synonyms)

    def plan(self) -> list[EvalEpisode]:
        """The episodes to play, in order (validate() first)."""
        if self._lines:
            lines = self._lines
            return [file_episode(self.seed, i, lines[i % len(lines)].task, lines[i % len(lines)].target,
                                 lines[i % len(lines)].sentence) for i in range(self.n_episodes)]
        return [draw_eval_episode(self.seed, i, self.tasks, self.instructions, self._synonyms) for i in range(self.n_episodes)]

    @property
    def output_dir(self) -> str:
        """--out, default <policy>/eval/<robot>."""
        return self.out or str(Path(self.policy) / "eval" / self.robot)

    @property
    def tasks(self) -> tuple[str, ...]:
        return TASK_NAMES if self.task == "all" else (self.task,)

    @property
    def action_overrides(self) -> dict:
        """The checkpoint config fields this evaluation sets (--n-action-steps, --temporal-ensemble-coeff)."""
        keys = ("n_action_steps", "temporal_ensemble_coeff")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}

    @property
    def per_task(self) -> int:
        """--episodes-per-task, 30 when not given."""
        return DEFAULT_EPISODES_PER_TASK if self.episodes_per_task is None else self.episodes_per_task

    @property
    def n_episodes(self) -> int:
        """The instructions file's lines (times its repeats), else --episodes when given, else
        --episodes-per-task for each task."""
        if getattr(self, "_lines", None):
            return len(self._lines) * self.instructions_file_repeats
        return self.episodes if self.episodes is not None else self.per_task * len(self.tasks)


def check_policy_folder(path: str, option: str = "--policy") -> None:
    """Refuse a folder that is not a saved LeRobot policy (no config.json)."""
    p = Path(path)
    if not (p / "config.json").exists():
        raise ConfigError(f"{option} {p} is not a saved LeRobot policy (no config.json); pass the pretrained_model folder")


def load_policy_config(path: str):
    """The policy's `PreTrainedConfig` (config.json only, no weights)."""
    from lerobot.configs.policies import PreTrainedConfig

    import modattn_train  # noqa: F401  (registers the `modattn` policy type)

    return PreTrainedConfig.from_pretrained(path)


def load_policy(path: str, device: str, overrides: dict | None = None):
    """A LeRobot policy and its pre/post-processors from a checkpoint folder; `overrides` sets config
    fields (e.g. n_action_steps) before the policy is built, and must name fields the config has."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = load_policy_config(path)
    cfg.device = device
    for key, value in (overrides or {}).items():
        if not hasattr(cfg, key):
            raise ConfigError(f"the {cfg.type} policy at {path} has no option {key!r}; leave --{key.replace('_', '-')} out")
        setattr(cfg, key, value)
    if overrides and hasattr(cfg, "validate_action_execution"):
        try:
            cfg.validate_action_execution()
        except ValueError as e:
            raise ConfigError(str(e).replace("--policy.n_action_steps=1", "--n-action-steps 1")) from None
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def policy_inputs(config) -> tuple[list[str], int, int | None]:
    """(cameras, camera image size, observation.state length or None) a policy config takes."""
    cams, size = [], None
    for key, ft in config.input_features.items():
        if key.startswith("observation.images."):
            cams.append(key.split(".", 2)[2])
            size = int(ft.shape[-1])
    if not cams:
        raise ConfigError("the policy takes no camera image; nothing in the scene can drive it")
    state = config.input_features.get("observation.state")
    return cams, size, (int(state.shape[0]) if state is not None else None)


def state_size_error(n_state: int, robot: str, robot_state: int) -> ConfigError:
    return ConfigError(
        f"the policy expects a {n_state}-long observation.state, but {robot} gives "
        f"{robot_state} (joints + gripper): it was trained on another robot; "
        "fine-tune it on this robot's data first"
    )


def _camera_setup(policy) -> tuple[list[str], int]:
    cams, size, _ = policy_inputs(policy.config)
    return cams, size


def _policy_batch(rollout: Rollout, cams: list[str], instruction: str) -> dict:
    """The rollout's observation as a LeRobot batch of one (images float in [0, 1], CHW)."""
    import torch

    images = rollout.images()
    batch = {f"observation.images.{c}": torch.from_numpy(images[c]).permute(2, 0, 1)[None].float() / 255.0 for c in cams}
    batch["observation.state"] = torch.from_numpy(rollout.state())[None]
    batch["task"] = [instruction]
    return batch


def policy_goal(rollout: Rollout, policy, pre, post, cams: list[str], instruction: str,
                with_modules: bool = False) -> tuple[np.ndarray, dict]:
    """One query of `policy` on the rollout's current observation: (its absolute goal, float64 (7,);
    its modules, {} unless `with_modules` and the policy exposes them)."""
    import torch

    batch = pre(_policy_batch(rollout, cams, instruction))
    with torch.inference_mode():
        if with_modules:
            action, modules = policy.select_action_with_modules(batch)
        else:
            action, modules = policy.select_action(batch), {}
    return post(action)[0].detach().cpu().numpy().astype(np.float64), modules


def run_episode(rollout: Rollout, episode: EvalEpisode, policy, pre, post, cams: list[str], frames: list | None = None,
                draw=None) -> dict:
    """Roll `policy` out for one evaluation episode; module errors (cm) against the simulator's truth
    for policies that expose their modules (`select_action_with_modules`). With `frames`, each
    step's camera image is appended — through `draw(image, modules)` when given."""
    rollout.reset(episode)
    policy.reset()
    errs = {"TAR3D": [], "EE3D": [], "DISP": []}
    lang: list[bool] = []
    lang_p: list[float] = []  # LANG's softmax probability of the episode's target, per step
    target_names = list(getattr(policy.config, "target_names", None) or [])
    with_modules = hasattr(policy, "select_action_with_modules")
    while not rollout.done:
        goal, modules = policy_goal(rollout, policy, pre, post, cams, episode.instruction, with_modules)
        ee, tgt = rollout.ground_truth()
        for name, truth in (("TAR3D", tgt), ("EE3D", ee), ("DISP", tgt - ee)):
            value = modules.get(name)
            if isinstance(value, dict):  # ModAttn: {"value": metres, "attention_image": ...}
                value = value.get("value")
            if value is not None:
                pred = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
                errs[name].append(float(np.linalg.norm(pred.reshape(-1)[:3] - truth)))
        names = modules.get("LANG", {}).get("names") if isinstance(modules.get("LANG"), dict) else None
        if names:
            lang.append(names[0] == episode.target)
            if episode.target in target_names:
                lang_p.append(float(modules["LANG"]["probs"][0, target_names.index(episode.target)]))
        if frames is not None:
            image = rollout.images()[cams[0]]
            frames.append(draw(image, modules) if draw is not None else image.copy())
        rollout.step(goal)
    return {
        "task": episode.task,
        "target": episode.target,
        "instruction": episode.instruction,
        "seed": episode.layout_seed,
        "success": rollout.success,
        "failure": rollout.failure,
        "steps": rollout.steps,
        "end_state": rollout.end_state,
        **{f"{k}_cm": (100 * float(np.mean(v)) if v else None) for k, v in errs.items()},
        "LANG_acc": float(np.mean(lang)) if lang else None,
        "LANG_p": float(np.mean(lang_p)) if lang_p else None,
    }


def _frame_drawer(size: int, project):
    """draw(image, modules) -> the `modattn-data render` overlay as an RGB (size, size, 3) frame."""
    from modattn_data.eval.overlay import draw_frame

    def draw(image: np.ndarray, modules: dict) -> np.ndarray:
        return np.ascontiguousarray(draw_frame(image, modules, 0, size, ATTENTION_MODULE, project)[..., ::-1])

    return draw


def _scene_projector(env, camera: str, size: int, robot: str):
    """The overlay's projection with the scene camera's exact calibration (`calibrate --sim`)."""
    from modattn_data.eval.overlay import calibration_projector
    from modattn_data.label.calibrate import calibration_from_sim

    env.sim.forward()
    return calibration_projector(calibration_from_sim(env.sim, camera, size, size, robot))


class _Evaluator:
    """One process's policy, scene and rollout; plays episodes of the plan by index and writes each
    result to `episode_file` (and its video) as soon as it is done."""

    def __init__(self, cfg: EvalConfig, threads: int):
        import torch

        from modattn_data.record.recorder import llvmpipe_threads
        from modattn_data.sim.scene import make_env

        torch.set_num_threads(threads)
        self.cfg, self.out = cfg, Path(cfg.output_dir)
        self.policy, self.pre, self.post = load_policy(cfg.policy, cfg.device, cfg.action_overrides)
        self.cams, size = _camera_setup(self.policy)
        with llvmpipe_threads(threads):
            self.env = make_env(cfg.robot, camera_size=size, cameras=tuple(self.cams), render_samples=cfg.render_samples,
                                camera_view=cfg.camera_view)
        n_state = self.policy.config.input_features["observation.state"].shape[0]
        if n_state != len(self.env.arm_joint_names()) + 1:
            self.env.close()
            raise state_size_error(n_state, cfg.robot, len(self.env.arm_joint_names()) + 1)
        self.draw = None
        if cfg.video:
            with_modules = hasattr(self.policy, "select_action_with_modules")
            project = _scene_projector(self.env, self.cams[0], size, cfg.robot) if with_modules else None
            self.draw = _frame_drawer(cfg.video_size, project)
        self.rollout = Rollout(self.env, self.cams, cfg.max_steps)

    def run(self, i: int, episode: EvalEpisode) -> dict:
        cfg = self.cfg
        frames = [] if cfg.video else None
        result = {"index": i, **run_episode(self.rollout, episode, self.policy, self.pre, self.post, self.cams,
                                             frames, self.draw)}
        if cfg._lines:
            result["line"] = cfg._lines[i % len(cfg._lines)].line
        if cfg._synonyms is not None:
            result["synonym"] = episode.synonym
        if frames:
            _write_video(self.out / f"episode_{i:03d}.mp4", frames, int(self.env.control_freq))
        path = episode_file(self.out, i)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(result) + "\n")
        os.replace(tmp, path)  # an episode's file exists only once it is complete
        return result

    def close(self) -> None:
        self.env.close()


_WORKER: _Evaluator | None = None  # the evaluator of a --workers process


def _init_worker(cfg: EvalConfig, threads: int) -> None:
    global _WORKER
    logging.getLogger().setLevel(logging.WARNING)
    _WORKER = _Evaluator(cfg, threads)


def _run_in_worker(i: int, episode: EvalEpisode) -> dict:
    return _WORKER.run(i, episode)


EPISODES_DIR = "episodes"  # <out>/episodes/: plan.json and one NNNN.json per finished episode


def episode_file(out: Path, i: int) -> Path:
    return out / EPISODES_DIR / f"{i:04d}.json"


def _plan_record(cfg: EvalConfig, episodes: list[EvalEpisode]) -> dict:
    """What decides the episodes' results: the checkpoint's files, the settings and the episodes."""
    import hashlib

    folder = Path(cfg.policy)
    files = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(folder.iterdir())
             if f.is_file() and f.suffix in (".json", ".safetensors")}
    return {
        "policy": str(folder.resolve()), "policy_files": files, "robot": cfg.robot, "device": cfg.device,
        "max_steps": cfg.max_steps, "render_samples": cfg.render_samples, "action_overrides": cfg.action_overrides,
        "episodes": [[e.task, e.target, e.instruction, e.layout_seed] for e in episodes],
        **({"camera_view": cfg.camera_view} if cfg.camera_view != DEFAULT_CAMERA_VIEW else {}),
    }


def _prepare_output(cfg: EvalConfig, episodes: list[EvalEpisode]) -> dict[int, dict]:
    """Create <out>/episodes/ with plan.json; returns the finished episodes' results of an earlier
    run of the same plan with --resume (else clears them)."""
    folder = Path(cfg.output_dir) / EPISODES_DIR
    plan, plan_file = _plan_record(cfg, episodes), folder / "plan.json"
    done: dict[int, dict] = {}
    if cfg.resume and plan_file.is_file():
        old = json.loads(plan_file.read_text())
        diff = sorted(k for k in {*plan, *old} if old.get(k) != plan.get(k))
        if diff:
            raise ConfigError(f"--resume: {folder} holds episodes of another evaluation (it differs in "
                              f"{', '.join(diff)}); drop --resume to start over, or choose another --out")
        for f in folder.glob("[0-9]*.json"):
            r = json.loads(f.read_text())
            done[int(r["index"])] = r
        logger.info("--resume: %d of %d episodes are done", len(done), len(episodes))
    elif folder.exists():
        for f in folder.iterdir():
            f.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    plan_file.write_text(json.dumps(plan, indent=1) + "\n")
    return done


def _play(cfg: EvalConfig, todo: list[tuple[int, EvalEpisode]], bar) -> list[dict]:
    """Play `todo` with cfg.workers processes (in this one when 1); results in completion order."""
    results = []
    if not todo:
        return results
    workers = min(cfg.workers, len(todo))
    threads = max(1, (os.cpu_count() or 1) // workers)
    if workers == 1:
        evaluator = _Evaluator(cfg, threads)
        try:
            for i, episode in todo:
                results.append(evaluator.run(i, episode))
                bar.update(1)
        finally:
            evaluator.close()
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg, threads)) as pool:
        futures = [pool.submit(_run_in_worker, i, episode) for i, episode in todo]
        try:
            for future in as_completed(futures):
                results.append(future.result())
                bar.update(1)
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return results


def evaluate(cfg: EvalConfig, argv: list[str] | None = None) -> dict:
    """Run the evaluation `cfg`; writes results.json and results.md (see the module doc) and returns
    the summary (plus ``results_file``). `argv`: the command line, recorded in the summary."""
    from modattn_data.sim.robots import robot_info

    cfg.validate()
    episodes = cfg.plan()
    config = load_policy_config(cfg.policy)
    _, _, n_state = policy_inputs(config)
    robot_state = robot_info(cfg.robot).arm_dof + 1
    if n_state is not None and n_state != robot_state:
        raise state_size_error(n_state, cfg.robot, robot_state)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = _prepare_output(cfg, episodes)
    todo = [(i, e) for i, e in enumerate(episodes) if i not in done]
    t0 = time.time()
    with tqdm(total=len(episodes), initial=len(done), desc=f"eval {cfg.robot}", unit="ep", disable=cfg.quiet) as bar:
        played = _play(cfg, todo, bar)
    results = sorted([*done.values(), *played], key=lambda r: r["index"])
    summary = summarise(results)
    for key, value in cfg.action_overrides.items():
        setattr(config, key, value)
    summary.update(
        policy=cfg.policy, robot=cfg.robot, seed=cfg.seed, instructions=None if cfg._lines else cfg.instructions,
        episodes_per_task=None if cfg.episodes is not None or cfg._lines else cfg.per_task,
        max_steps=cfg.max_steps, render_samples=cfg.render_samples, camera_view=cfg.camera_view, device=cfg.device,
        action_execution={k: getattr(config, k, None) for k in ("n_action_steps", "temporal_ensemble_coeff")},
        workers=cfg.workers, seconds=round(time.time() - t0, 1), resumed_episodes=len(done), run=run_info(argv),
    )
    summary.update(language_summary(cfg, results))
    (out / "results.json").write_text(json.dumps({"summary": summary, "episodes": results}, indent=2) + "\n")
    (out / "results.md").write_text(results_markdown(summary))
    summary["results_file"] = str(out / "results.json")
    return summary


def language_summary(cfg: EvalConfig, results: list[dict]) -> dict:
    """The summary entries of --instructions-file (the file, per_instruction) and --synonyms (the file)."""
    from modattn_data.eval.language import file_record

    out = {}
    if cfg._lines:
        out["instructions_file"] = {**file_record(cfg.instructions_file, len(cfg._lines)),
                                    "repeats": cfg.instructions_file_repeats}
        out["per_instruction"] = per_instruction(results)
    if cfg._synonyms is not None:
        n = sum(len(v) for v in cfg._synonyms.values())
        out["synonyms"] = {**file_record(cfg.synonyms, n), "objects": {k: list(v) for k, v in cfg._synonyms.items()}}
    return out


def per_instruction(results: list[dict]) -> list[dict]:
    """Success per distinct (task, target, sentence), in the order of first appearance."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["task"], r["target"], r["instruction"]), []).append(r)
    rows = []
    for (task, target, sentence), rs in groups.items():
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        rows.append({"task": task, "target": target, "instruction": sentence,
                     "lines": sorted({r["line"] for r in rs if r.get("line") is not None}),
                     "episodes": n, "successes": k, "success_rate": k / n, "success_ci95": list(wilson_interval(k, n))})
    return rows


def run_info(argv: list[str] | None) -> dict:
    """What reproduces a run: the command line, the package's git commit, the machine."""
    return {
        "argv": list(sys.argv if argv is None else argv),
        **_git_state(Path(__file__).resolve().parent),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count()},
    }


def _git_state(folder: Path) -> dict:
    def git(*args: str) -> str | None:
        try:
            proc = subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return proc.stdout.strip() if proc.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"git_commit": commit, "git_dirty": None if status is None else bool(status)}


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _group(results: list[dict]) -> dict:
    """episodes, successes, success_rate, success_ci95, failures and module metrics of `results`."""
    n, k = len(results), sum(bool(r["success"]) for r in results)
    lo, hi = wilson_interval(k, n)
    failures = dict.fromkeys(FAILURE_CATEGORIES, 0)
    for r in results:
        if not r["success"]:
            failures[r["failure"]] += 1
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci95": [lo, hi],
        "failures": failures,
        **{m: _mean([r.get(m) for r in results]) for m in MODULE_METRICS},
    }


def summarise(results: list[dict]) -> dict:
    """The summary of per-episode results (schema: the module doc), without the run's settings."""
    if not results:
        raise ConfigError("no episodes to summarise")
    s = _group(results)
    s["tasks"] = {t: _group([r for r in results if r["task"] == t]) for t in TASK_NAMES if any(r["task"] == t for r in results)}
    return s


def _pct(rate: float) -> str:
    return f"{100 * rate:.1f}"


def results_markdown(s: dict) -> str:
    """results.md: a table with a row per task and one for all episodes."""
    cols = ["task", "episodes", "successes", "success % [95% CI]", *FAILURE_CATEGORIES, "TAR3D cm", "EE3D cm", "DISP cm",
            "LANG correct %", "LANG p(target)"]
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731

    def row(name: str, g: dict) -> str:
        lo, hi = g["success_ci95"]
        lang = [("n/a" if g.get("LANG_acc") is None else _pct(g["LANG_acc"])),
                ("n/a" if g.get("LANG_p") is None else f"{g['LANG_p']:.4f}")]
        cells = [name, str(g["episodes"]), str(g["successes"]), f"{_pct(g['success_rate'])} [{_pct(lo)}, {_pct(hi)}]",
                 *(str(g["failures"][c]) for c in FAILURE_CATEGORIES), *(fmt(g[m]) for m in MODULE_METRICS[:3]), *lang]
        return "| " + " | ".join(cells) + " |"

    run = s.get("run", {})
    ifile, syn = s.get("instructions_file"), s.get("synonyms")
    source = (f"instructions from {ifile['path']}" + (f" (played {ifile['repeats']} times)" if ifile.get("repeats", 1) > 1 else "")
              if ifile else f"{s.get('instructions')} instructions")
    lines = [
        f"# modattn-data eval: {s.get('policy', '')}",
        "",
        f"Robot {s.get('robot')}, seed {s.get('seed')}, {source}, {s['episodes']} episodes"
        + (f", commit {run['git_commit']}{' (modified)' if run.get('git_dirty') else ''}" if run.get("git_commit") else "")
        + ".",
        "",
    ]
    if ifile:
        lines += [f"Instructions file: `{ifile['path']}` ({ifile['entries']} lines, sha256 {ifile['sha256']}).", ""]
    if syn:
        lines += [f"Synonyms file: `{syn['path']}` ({syn['entries']} synonyms, sha256 {syn['sha256']}); the generated "
                  "instructions name the target by a synonym.", ""]
    if run.get("argv"):
        lines += ["    " + " ".join(run["argv"]), ""]
    lines += ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += [row(t, g) for t, g in s["tasks"].items()]
    if len(s["tasks"]) > 1:
        lines.append(row("all", s))
    if s.get("per_instruction"):
        lines += ["", "| line | task | target | instruction | episodes | successes | success % [95% CI] |",
                  "|---|---|---|---|---|---|---|"]
        for g in s["per_instruction"]:
            lo, hi = g["success_ci95"]
            text = g["instruction"].replace("|", "\\|")
            lines.append(f"| {', '.join(map(str, g['lines']))} | {g['task']} | {g['target']} | {text} | {g['episodes']} | "
                         f"{g['successes']} | {_pct(g['success_rate'])} [{_pct(lo)}, {_pct(hi)}] |")
    lines += ["", "Failure categories: modattn_data/eval/failures.py; intervals: Wilson score, 95%.", ""]
    return "\n".join(lines)


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _failure_text(failures: dict) -> str:
    return ", ".join(f"{c} {n}" for c, n in failures.items() if n) or "none"


def format_summary(s: dict) -> str:
    lo, hi = s["success_ci95"]
    lines = [f"success rate: {_pct(s['success_rate'])}% [95% CI {_pct(lo)}-{_pct(hi)}%] over {s['episodes']} episodes ({s['robot']})"]
    for task, g in s["tasks"].items():
        lo, hi = g["success_ci95"]
        lines.append(f"  {task:8s} {g['successes']}/{g['episodes']} {_pct(g['success_rate'])}% [{_pct(lo)}-{_pct(hi)}%]"
                     f"  failures: {_failure_text(g['failures'])}")
    errs = [f"{k[:-3]} {s[k]:.2f} cm" for k in MODULE_METRICS[:3] if s.get(k) is not None]
    if s.get("LANG_acc") is not None:
        errs.append(f"LANG {_pct(s['LANG_acc'])}% correct"
                    + (f" (target probability {s['LANG_p']:.3f})" if s.get("LANG_p") is not None else ""))
    if errs:
        lines.append("module errors: " + ", ".join(errs))
    if s.get("instructions_file"):
        n = len(s["per_instruction"])
        lines.append(f"instructions: {s['instructions_file']['path']} ({n} sentence{'s' if n != 1 else ''}; "
                     "success per sentence in results.md)")
    if s.get("synonyms"):
        lines.append(f"synonyms: {s['synonyms']['path']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_config(EvalConfig, argv, prog="modattn-data eval")
    summary = evaluate(cfg, ["modattn-data", "eval", *argv])
    echo(format_summary(summary))
    echo(f"results: {summary['results_file']}")
    return 0


if __name__ == "__main__":
    from modattn_data.cli import run_command

    sys.exit(run_command("modattn-data eval", main))
