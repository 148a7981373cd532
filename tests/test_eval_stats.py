"""The success-rate interval of `modattn-data eval` (`modattn_data.eval.stats`)."""

import pytest

from modattn_data.eval.stats import wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(3, 12)
    assert lo == pytest.approx(0.0889, abs=5e-4) and hi == pytest.approx(0.5323, abs=5e-4)
    lo, hi = wilson_interval(15, 30)
    assert lo == pytest.approx(0.3315, abs=5e-4) and hi == pytest.approx(0.6685, abs=5e-4)


def test_wilson_interval_edges():
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=5e-4))
    assert wilson_interval(10, 10) == (pytest.approx(0.7225, abs=5e-4), 1.0)
    lo, hi = wilson_interval(1, 1)
    assert 0 < lo < hi == 1.0
    with pytest.raises(ValueError, match="at least one episode"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="between 0 and 5"):
        wilson_interval(6, 5)
