"""Noise injection into the expert's executed goals (DART; Laskey et al. 2017).

A recording with noise executes ``expert goal + perturbation`` and records the expert's *clean* goal
for the state the arm is actually in. The demonstrations then visit states off the expert's own path
— the kind a policy drifts into — and show the way back from each of them.

Two perturbations, both on the goal position only (the orientation and the gripper command are
executed as the expert gave them):

* ``pos_std`` — a Gaussian offset, drawn anew every control step (metres, per axis);
* pushes — with probability ``push_prob`` per step (when no push is running) a push starts: an
  offset of length uniform in ``push_size`` (metres) in a random horizontal direction, held for
  ``push_steps`` steps — the "arm knocked off its path" the experts must recover from.

While the grip site is within ``calm_radius`` of the target object no push starts (a running one
stops) and the Gaussian is scaled by ``calm_scale``: full noise there tips tall objects over (an
episode the recorder discards) instead of showing a recovery.

Downward offsets are limited to ``max_down`` so that a perturbation never drives the fingers into
the table. The perturbations are drawn from their own generator, seeded per episode attempt, so a
recording stays a function of ``(seed, index)``.

``NoiseSpec.parse`` reads the ``--noise`` option: ``none``, ``dart`` (the defaults below), or
comma-separated ``key=value`` pairs over ``dart``'s values, e.g. ``dart,push_prob=0.05`` or
``pos_std=0.005,push_prob=0``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from modattn_data.errors import ConfigError


@dataclass(frozen=True)
class NoiseSpec:
    pos_std: float = 0.01
    push_prob: float = 0.03
    push_size: tuple[float, float] = (0.02, 0.06)
    push_steps: int = 6
    max_down: float = 0.01
    calm_radius: float = 0.10
    calm_scale: float = 0.25

    @classmethod
    def parse(cls, text: str | None) -> NoiseSpec | None:
        """`--noise` value -> spec (None for `none` / empty); raises ConfigError on bad input."""
        text = (text or "").strip()
        if text in ("", "none", "off"):
            return None
        spec = cls()
        names = {f.name for f in fields(cls)}
        for part in (p.strip() for p in text.split(",")):
            if part in ("", "dart"):
                continue
            key, sep, value = part.partition("=")
            key = key.strip()
            if not sep or key not in names:
                raise ConfigError(
                    f"--noise: cannot read {part!r}; use none, dart, or key=value pairs with keys "
                    f"{', '.join(sorted(names))} (e.g. --noise dart,push_prob=0.05)"
                )
            try:
                if key == "push_size":
                    lo, _, hi = value.partition(":")
                    parsed = (float(lo), float(hi or lo))
                elif key == "push_steps":
                    parsed = int(value)
                else:
                    parsed = float(value)
            except ValueError:
                hint = " (push_size is LO:HI metres, e.g. 0.02:0.06)" if key == "push_size" else ""
                raise ConfigError(f"--noise: {key}={value!r} is not a number{hint}") from None
            spec = replace(spec, **{key: parsed})
        spec.validate()
        return spec

    def validate(self) -> None:
        lo, hi = self.push_size
        problems = []
        if not 0 <= self.pos_std <= 0.05:
            problems.append(f"pos_std must be in [0, 0.05] m, got {self.pos_std}")
        if not 0 <= self.push_prob <= 1:
            problems.append(f"push_prob must be in [0, 1], got {self.push_prob}")
        if not 0 <= lo <= hi <= 0.2:
            problems.append(f"push_size must be LO:HI with 0 <= LO <= HI <= 0.2 m, got {lo}:{hi}")
        if self.push_steps < 1:
            problems.append(f"push_steps must be >= 1, got {self.push_steps}")
        if self.calm_radius < 0:
            problems.append(f"calm_radius must be >= 0, got {self.calm_radius}")
        if not 0 <= self.calm_scale <= 1:
            problems.append(f"calm_scale must be in [0, 1], got {self.calm_scale}")
        if self.max_down < 0:
            problems.append(f"max_down must be >= 0, got {self.max_down}")
        if problems:
            raise ConfigError("--noise: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["push_size"] = list(self.push_size)
        return d

    @classmethod
    def from_dict(cls, d: dict | None) -> NoiseSpec | None:
        if not d:
            return None
        d = dict(d)
        d["push_size"] = tuple(d.get("push_size", cls.push_size))
        return cls(**d)


class GoalPerturbation:
    """Draws one episode attempt's perturbations; `apply(goal)` once per control step."""

    def __init__(self, spec: NoiseSpec, rng: np.random.Generator):
        self.spec, self.rng = spec, rng
        self._push = np.zeros(3)
        self._push_left = 0
        self.last = np.zeros(3)  # the offset of the latest step, metres

    def offset(self, calm: bool = False) -> np.ndarray:
        s, rng = self.spec, self.rng
        if calm:
            self._push_left = 0
        start = rng.random() < s.push_prob if s.push_prob > 0 else False  # drawn every step: same stream either way
        if self._push_left == 0 and start and not calm:
            angle = rng.uniform(0, 2 * np.pi)
            self._push = rng.uniform(*s.push_size) * np.array([np.cos(angle), np.sin(angle), 0.0])
            self._push_left = s.push_steps
        push = self._push if self._push_left > 0 else np.zeros(3)
        self._push_left = max(0, self._push_left - 1)
        std = s.pos_std * (s.calm_scale if calm else 1.0)
        off = push + (rng.normal(0.0, 1.0, 3) * std if s.pos_std > 0 else 0.0)
        off[2] = max(off[2], -s.max_down)
        return off

    def apply(self, goal: np.ndarray, calm: bool = False) -> np.ndarray:
        """The executed goal: `goal` with its position perturbed (a copy; `goal` is left as it is).
        `calm`: the grip site is near the target (no push)."""
        self.last = self.offset(calm)
        out = np.array(goal, dtype=np.float64, copy=True)
        out[:3] += self.last
        return out
