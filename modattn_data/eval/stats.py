"""Confidence intervals for the success rates `modattn-data eval` reports.

``wilson_interval(successes, episodes)`` is the Wilson score interval of a binomial proportion
(Wilson 1927): unlike the normal-approximation interval ``p ± z·sqrt(p(1-p)/n)`` it stays inside
[0, 1] and does not collapse to a point at 0/n or n/n, which matters for the few dozen episodes an
evaluation runs. `Z95` is the two-sided 95% normal quantile.
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # two-sided 95%: Phi^-1(0.975)


def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) Wilson score interval of `successes` out of `episodes` trials (95% by default)."""
    if episodes < 1:
        raise ValueError(f"a success-rate interval needs at least one episode, got {episodes}")
    if not 0 <= successes <= episodes:
        raise ValueError(f"successes must be between 0 and {episodes}, got {successes}")
    p = successes / episodes
    z2n = z * z / episodes
    centre = (p + z2n / 2) / (1 + z2n)
    half = z * math.sqrt(p * (1 - p) / episodes + z2n / (4 * episodes)) / (1 + z2n)
    # At 0/n and n/n one bound is exactly 0 / 1 (without the rounding error of the formula).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == episodes else min(1.0, centre + half)
    return lo, hi
