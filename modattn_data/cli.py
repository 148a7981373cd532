"""`modattn-data`: one console script, one sub-command per job.

Each sub-command lives in its own module, which exposes ``main(argv: list[str]) -> int``;
modules are imported lazily so that `modattn-data --help` is instant.
"""

from __future__ import annotations

import importlib
import logging
import sys

from modattn_data.errors import ModAttnError

COMMANDS = {
    "record": ("modattn_data.record.recorder", "record scripted demonstrations in the simulated scene"),
    "calibrate": ("modattn_data.label.calibrate", "write a camera calibration (simulated camera or checkerboard images)"),
    "label": ("modattn_data.label.labeler", "add attention-supervision labels to a LeRobot dataset"),
    "eval": ("modattn_data.eval.closed_loop", "roll out a trained policy in the simulated scene"),
    "render": ("modattn_data.eval.overlay", "render an episode with the policy's module outputs overlaid"),
}


def echo(message: str = "") -> None:
    """A command's result for the person at the terminal (stdout). Progress and diagnostics go
    through `logging`; library code never prints."""
    print(message, flush=True)


def _usage() -> str:
    lines = ["usage: modattn-data COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`modattn-data COMMAND --help` shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"modattn-data: unknown command {name!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.main(rest) or 0)
    except ModAttnError as e:
        print(f"modattn-data {name}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
