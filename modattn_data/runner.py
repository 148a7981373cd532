"""Multi-step pipelines (`make demo`, the experiments): each step is a real command a user would type,
its output in `<out>/logs/<step>.log`, skipped when its result is already there."""

from __future__ import annotations

import logging
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from modattn_data.errors import ModAttnError

logger = logging.getLogger("modattn.steps")


class StepFailed(ModAttnError):
    """A step's command failed; the message holds the end of its log."""


class Step:
    """Runs named steps; `times` holds each one's wall time (0 when skipped) and `commands` its argv."""

    def __init__(self, out: Path):
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.times: dict[str, float] = {}
        self.commands: dict[str, list[str]] = {}

    def run(self, name: str, cmd: list[str], done: Path | None = None, env: dict | None = None) -> None:
        """Run `cmd` unless `done` exists; `env` adds to (or overrides) the environment."""
        self.commands[name] = list(cmd)
        if done is not None and done.exists():
            logger.info("[%s] already done (%s), skipping", name, done)
            self.times[name] = 0.0
            return
        log = self.logs / f"{name}.log"
        logger.info("[%s] %s", name, " ".join(shlex.quote(c) for c in cmd))
        t0 = time.time()
        with open(log, "w") as fh:
            proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        self.times[name] = time.time() - t0
        if proc.returncode != 0:
            tail = "".join(open(log).readlines()[-25:])
            raise StepFailed(f"step '{name}' failed (exit {proc.returncode}); last lines of {log}:\n{tail}")
        logger.info("[%s] done in %.0fs (log: %s)", name, self.times[name], log)


def bin_path(name: str) -> str:
    here = Path(sys.executable).parent
    return str(here / name) if (here / name).exists() else name
