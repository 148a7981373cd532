"""Hierarchical modularity (paper Alg. 1): which module losses are active, and when to add the next.

Stage k trains the sum of the losses of the first k+1 modules of the curriculum (the hierarchy spec's
order, controller last). A stage ends when its validation loss has plateaued — no improvement over
the best value larger than both ``min_delta`` (relative) and ``min_delta_abs`` (absolute) for
``patience`` consecutive rounds, and not before ``min_steps`` steps in the stage — or when its step
budget ``max_steps`` is spent. The last stage never ends. The state lives in buffers, so it is saved with the checkpoint.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import nn

logger = logging.getLogger(__name__)


class Curriculum(nn.Module):
    def __init__(
        self,
        stages: list[str],
        patience: int = 3,
        min_delta: float = 0.01,
        min_steps: int = 0,
        max_steps: int = 3000,
        enabled: bool = True,
        start_stage: int = 0,
        min_delta_abs: float = 1e-3,
    ):
        super().__init__()
        if not stages:
            raise ValueError("a curriculum needs at least one stage")
        self.stages = list(stages)
        self.patience = patience
        self.min_delta = min_delta
        self.min_delta_abs = min_delta_abs
        self.min_steps = min_steps
        self.max_steps = max_steps
        self.enabled = enabled
        self.register_buffer("stage", torch.tensor(start_stage if enabled else len(stages) - 1))
        self.register_buffer("steps_in_stage", torch.tensor(0))
        self.register_buffer("best", torch.tensor(math.inf))
        self.register_buffer("bad_rounds", torch.tensor(0))
        self.history: list[dict] = []  # (stage, reason, step) log of this process

    @property
    def index(self) -> int:
        return int(self.stage.item())

    @property
    def is_last(self) -> bool:
        return self.index >= len(self.stages) - 1

    def active(self) -> list[str]:
        """Names of the modules whose losses are summed in the current stage."""
        return self.stages[: self.index + 1]

    def reset(self, start_stage: int = 0) -> None:
        self.stage.fill_(start_stage if self.enabled else len(self.stages) - 1)
        self._new_stage()

    def _new_stage(self) -> None:
        self.steps_in_stage.zero_()
        self.best.fill_(math.inf)
        self.bad_rounds.zero_()

    def _advance(self, reason: str) -> None:
        old = self.stages[self.index]
        self.stage += 1
        self.history.append({"stage": self.index, "module": self.stages[self.index], "reason": reason})
        logger.info(
            "curriculum: stage %d (%s) done (%s); stage %d adds %s; active losses: %s",
            self.index - 1, old, reason, self.index, self.stages[self.index], ", ".join(self.active()),
        )
        self._new_stage()

    def step(self) -> bool:
        """Count one training step; advance when the stage's step budget is spent. Returns True on advance."""
        if not self.enabled or self.is_last:
            return False
        self.steps_in_stage += 1
        if int(self.steps_in_stage) >= self.max_steps:
            self._advance(f"step budget {self.max_steps} spent")
            return True
        return False

    def observe(self, val_loss: float, source: str = "validation") -> bool:
        """Feed one round's loss of the current stage (held-out validation, or a training-loss window).
        Returns True when the stage advanced."""
        if not self.enabled or self.is_last or not math.isfinite(val_loss):
            return False
        best = float(self.best)
        if not math.isfinite(best) or val_loss < best - max(best * self.min_delta, self.min_delta_abs):
            self.best.fill_(val_loss)
            self.bad_rounds.zero_()
            return False
        self.best.fill_(min(best, val_loss))
        self.bad_rounds += 1
        if int(self.bad_rounds) >= self.patience and int(self.steps_in_stage) >= self.min_steps:
            self._advance(f"{source} loss plateaued at {best:.4g} for {int(self.bad_rounds)} rounds")
            return True
        return False
