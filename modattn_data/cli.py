"""`modattn-data`: one console script, one sub-command per job.

Each sub-command lives in its own module, which exposes ``main(argv: list[str]) -> int`` and parses
its options into a dataclass config with `modattn_data.config.parse_config`; modules are imported
lazily so that `modattn-data --help` is instant. Library code raises the project's exceptions
(`modattn_data.errors`); this module alone turns them into a one-line message and an exit code:
`ModAttnError` -> ``<prog>: error: <message>`` on stderr and exit 2, Ctrl-C -> exit 130.
"""

from __future__ import annotations

import importlib
import logging
import sys
from collections.abc import Callable

from modattn_data.errors import ModAttnError

COMMANDS = {
    "record": ("modattn_data.record.recorder", "record scripted demonstrations in the simulated scene"),
    "calibrate": ("modattn_data.label.calibrate", "write a camera calibration (simulated camera or checkerboard images)"),
    "label": ("modattn_data.label.labeler", "add attention-supervision labels to a LeRobot dataset"),
    "eval": ("modattn_data.eval.closed_loop", "roll out a trained policy in the simulated scene"),
    "render": ("modattn_data.eval.overlay", "render an episode with the policy's module outputs overlaid"),
    "describe-robot": ("modattn_data.label.describe", "write a robot description (joints, units, gripper) for a dataset and a URDF/MJCF model"),
    "view": ("modattn_data.label.view", "write an episode of a labelled dataset as an mp4 with the label points drawn"),
    "upgrade": ("modattn_data.record.upgrade", "copy a recording of an earlier version into the current data contract"),
}


def echo(message: str = "") -> None:
    """A command's result for the person at the terminal (stdout). Progress and diagnostics go
    through `logging`; library code never prints."""
    print(message, flush=True)


def run_command(prog: str, main: Callable[[list[str]], int | None], argv: list[str] | None = None) -> int:
    """Run a command's `main(argv)` and turn the project's errors into a message and an exit code
    (also for the modules run with `python -m`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(main(argv) or 0)
    except ModAttnError as e:
        print(f"{prog}: error: {e}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        return 130


def _usage() -> str:
    lines = ["usage: modattn-data COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`modattn-data COMMAND --help` shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in ("-h", "--help"):
        echo(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"modattn-data: unknown command {name!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return run_command(f"modattn-data {name}", module.main, rest)


if __name__ == "__main__":
    sys.exit(main())
