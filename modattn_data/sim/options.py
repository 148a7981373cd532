"""The options every command that plays episodes in the scene shares (`record`, `eval`), checked in
one place so that both say the same thing about the same mistake."""

from __future__ import annotations

from modattn_data.contract import CAMERA_VIEWS, DEFAULT_CAMERA_VIEW, INSTRUCTION_SPLITS, RENDER_SAMPLES, TASK_NAMES
from modattn_data.errors import ConfigError
from modattn_data.sim.robots import supported_robot


def check_scene_options(robot: str, task: str, episodes: int, instructions: str, render_samples: int,
                        camera_view: str = DEFAULT_CAMERA_VIEW) -> str:
    """Raise ConfigError for a robot, task, episode count, instruction split, render setting or
    camera view that cannot work; returns the robot's short name (aliases resolved)."""
    name = supported_robot(robot).name
    if task not in (*TASK_NAMES, "all"):
        raise ConfigError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}, all")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if instructions not in INSTRUCTION_SPLITS:
        raise ConfigError(f"--instructions must be one of {', '.join(INSTRUCTION_SPLITS)}, got {instructions!r}")
    if render_samples not in RENDER_SAMPLES:
        raise ConfigError(f"--render-samples must be one of {', '.join(map(str, RENDER_SAMPLES))}, got {render_samples}")
    check_camera_view(camera_view)
    return name


def check_camera_view(camera_view: str) -> None:
    if camera_view not in CAMERA_VIEWS:
        raise ConfigError(f"unknown --camera-view {camera_view!r}; valid views: {', '.join(CAMERA_VIEWS)} "
                          "(use the view the policy's training data was recorded with: `camera_view` of its "
                          "recording metadata, docs/data_contract.md)")
