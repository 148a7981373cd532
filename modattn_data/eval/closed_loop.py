"""`modattn-data eval`: roll a trained LeRobot policy out in the simulated scene.

Works with any LeRobot policy trained on a modattn recording (ModAttn, or a baseline such as ACT):
the checkpoint is loaded with LeRobot's own `from_pretrained` and processor pipelines, fed the
scene's camera image, joint state and a fresh instruction, and its absolute end-effector goals are
sent to the same OSC controller the experts use. Episodes are drawn like the recorder's (seeded
layouts, targets, instructions, by default from the held-out `eval` phrasings) but with seeds that
recording never uses.

Reported: success rate per task and overall; for policies that expose their modules (ModAttn's
`select_action_with_modules`), the paper's module errors in cm — TAR3D, EE3D and DISP against the
simulator's truth — averaged over all steps.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from modattn_data.cli import echo
from modattn_data.config import parse_config
from modattn_data.errors import ConfigError
from modattn_data.eval.rollout import EvalEpisode, Rollout, draw_eval_episode
from modattn_data.sim.options import check_scene_options
from modattn_data.sim.tasks import TASK_NAMES

logger = logging.getLogger(__name__)

@dataclass
class EvalConfig:
    """Roll a policy out in the simulated scene and report success rates and module errors."""

    # Checkpoint folder (…/checkpoints/last/pretrained_model) or any folder saved by save_pretrained.
    policy: str = ""
    robot: str = "panda"
    # pick, push, putdown or all.
    task: str = "all"
    episodes: int = 10
    seed: int = 0
    # Instruction phrasings: eval (held out from training), train or all.
    instructions: str = "eval"
    # Where to write results.json (and videos when --video).
    out: str = ""
    # Save an mp4 per episode.
    video: bool = False
    device: str = "cpu"
    # Cap on control steps per episode (default: per task, 200-320 steps = 10-16 s).
    max_steps: int | None = None
    # Anti-aliasing samples per pixel (0, 2, 4, 8); use what the training data was recorded with
    # (`render.samples` in the dataset's meta/modattn_recording.json).
    render_samples: int = 0
    quiet: bool = False

    def validate(self) -> None:
        if not self.policy:
            raise ConfigError("--policy is required: a checkpoint folder (e.g. outputs/train/…/checkpoints/last/pretrained_model)")
        p = Path(self.policy)
        if not (p / "config.json").exists():
            raise ConfigError(f"{p} is not a saved LeRobot policy (no config.json); pass the pretrained_model folder")
        self.robot = check_scene_options(self.robot, self.task, self.episodes, self.instructions, self.render_samples)

    @property
    def tasks(self) -> tuple[str, ...]:
        return TASK_NAMES if self.task == "all" else (self.task,)


def load_policy(path: str, device: str):
    """A LeRobot policy and its pre/post-processors from a checkpoint folder."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import modattn_train  # noqa: F401  (registers the `modattn` policy type)

    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def _camera_setup(policy) -> tuple[list[str], int]:
    cams, size = [], None
    for key, ft in policy.config.input_features.items():
        if key.startswith("observation.images."):
            cams.append(key.split(".", 2)[2])
            size = int(ft.shape[-1])
    if not cams:
        raise ConfigError("the policy takes no camera image; nothing in the scene can drive it")
    return cams, size


def _policy_batch(rollout: Rollout, cams: list[str], instruction: str) -> dict:
    """The rollout's observation as a LeRobot batch of one (images float in [0, 1], CHW)."""
    import torch

    images = rollout.images()
    batch = {f"observation.images.{c}": torch.from_numpy(images[c]).permute(2, 0, 1)[None].float() / 255.0 for c in cams}
    batch["observation.state"] = torch.from_numpy(rollout.state())[None]
    batch["task"] = [instruction]
    return batch


def run_episode(rollout: Rollout, episode: EvalEpisode, policy, pre, post, cams: list[str], frames: list | None = None) -> dict:
    """Roll `policy` out for one evaluation episode; module errors (cm) against the simulator's truth
    for policies that expose their modules (`select_action_with_modules`)."""
    import torch

    rollout.reset(episode)
    policy.reset()
    errs = {"TAR3D": [], "EE3D": [], "DISP": []}
    with_modules = hasattr(policy, "select_action_with_modules")
    while not rollout.done:
        batch = pre(_policy_batch(rollout, cams, episode.instruction))
        with torch.inference_mode():
            if with_modules:
                action, modules = policy.select_action_with_modules(batch)
            else:
                action, modules = policy.select_action(batch), {}
        goal = post(action)[0].detach().cpu().numpy().astype(np.float64)
        ee, tgt = rollout.ground_truth()
        for name, truth in (("TAR3D", tgt), ("EE3D", ee), ("DISP", tgt - ee)):
            value = modules.get(name)
            if isinstance(value, dict):  # ModAttn: {"value": metres, "attention_image": ...}
                value = value.get("value")
            if value is not None:
                pred = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
                errs[name].append(float(np.linalg.norm(pred.reshape(-1)[:3] - truth)))
        if frames is not None:
            frames.append(rollout.images()[cams[0]].copy())
        rollout.step(goal)
    return {
        "task": episode.task,
        "target": episode.target,
        "instruction": episode.instruction,
        "seed": episode.layout_seed,
        "success": rollout.success,
        "steps": rollout.steps,
        **{f"{k}_cm": (100 * float(np.mean(v)) if v else None) for k, v in errs.items()},
    }


def evaluate(cfg: EvalConfig) -> dict:
    from modattn_data.sim.scene import make_env

    cfg.validate()
    policy, pre, post = load_policy(cfg.policy, cfg.device)
    cams, size = _camera_setup(policy)
    env = make_env(cfg.robot, camera_size=size, cameras=tuple(cams), render_samples=cfg.render_samples)
    n_state = policy.config.input_features["observation.state"].shape[0]
    if n_state != len(env.arm_joint_names()) + 1:
        raise ConfigError(
            f"the policy expects a {n_state}-long observation.state, but {cfg.robot} gives "
            f"{len(env.arm_joint_names()) + 1} (joints + gripper): it was trained on another robot; "
            "fine-tune it on this robot's data first"
        )
    out = Path(cfg.out) if cfg.out else Path(cfg.policy) / "eval" / cfg.robot
    out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.time()
    rollout = Rollout(env, cams, cfg.max_steps)
    for i in tqdm(range(cfg.episodes), desc=f"eval {cfg.robot}", unit="ep", disable=cfg.quiet):
        episode = draw_eval_episode(cfg.seed, i, cfg.tasks, cfg.instructions)
        frames = [] if cfg.video else None
        results.append(run_episode(rollout, episode, policy, pre, post, cams, frames))
        if frames:
            _write_video(out / f"episode_{i:03d}.mp4", frames, int(env.control_freq))
    env.close()
    summary = summarise(results)
    summary.update(policy=cfg.policy, robot=cfg.robot, episodes=cfg.episodes, seconds=round(time.time() - t0, 1))
    (out / "results.json").write_text(json.dumps({"summary": summary, "episodes": results}, indent=2) + "\n")
    summary["results_file"] = str(out / "results.json")
    return summary


def summarise(results: list[dict]) -> dict:
    s = {"success_rate": float(np.mean([r["success"] for r in results]))}
    for task in TASK_NAMES:
        rs = [r["success"] for r in results if r["task"] == task]
        if rs:
            s[f"success_{task}"] = float(np.mean(rs))
    for k in ("TAR3D_cm", "EE3D_cm", "DISP_cm"):
        vals = [r[k] for r in results if r[k] is not None]
        s[k] = float(np.mean(vals)) if vals else None
    return s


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


def format_summary(s: dict) -> str:
    lines = [f"success rate: {100 * s['success_rate']:.1f}% over {s['episodes']} episodes ({s['robot']})"]
    for task in TASK_NAMES:
        if f"success_{task}" in s:
            lines.append(f"  {task:8s} {100 * s[f'success_{task}']:.1f}%")
    errs = [f"{k[:-3]} {s[k]:.2f} cm" for k in ("TAR3D_cm", "EE3D_cm", "DISP_cm") if s.get(k) is not None]
    if errs:
        lines.append("module errors: " + ", ".join(errs))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(EvalConfig, argv, prog="modattn-data eval")
    summary = evaluate(cfg)
    echo(format_summary(summary))
    echo(f"results: {summary['results_file']}")
    return 0


if __name__ == "__main__":
    import sys

    from modattn_data.cli import run_command

    sys.exit(run_command("modattn-data eval", main))
