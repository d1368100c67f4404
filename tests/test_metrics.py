"""Tests of cascade_ilc.metrics: SAE (50), RMSE, IAE."""

import numpy as np
import pytest

from cascade_ilc.exceptions import SimulationError
from cascade_ilc.metrics import iae, rmse, sae


class TestSae:
    def test_by_hand(self):
        # (50): SAE = sum_{t=1..T} |e(t)|; e(0) = 100 is not counted.
        assert sae(np.array([100.0, -1.0, 2.0, -3.0])) == 6.0

    def test_batch_axis(self):
        e = np.array([[0.0, 1.0, 1.0], [5.0, -2.0, 0.5]])
        np.testing.assert_array_equal(sae(e), [2.0, 2.5])

    def test_ensemble_axis(self):
        e = np.ones((4, 3, 11))
        assert sae(e).shape == (4, 3)
        np.testing.assert_array_equal(sae(e), 10.0)  # ten samples t = 1..10 of |1|


class TestRmse:
    def test_by_hand(self):
        # sqrt((3^2 + 4^2) / 2) = sqrt(12.5)
        assert rmse(np.array([9.0, 3.0, -4.0])) == pytest.approx(np.sqrt(12.5))


class TestIae:
    def test_sample_time(self):
        e = np.array([0.0, 1.0, -1.0])
        assert iae(e) == sae(e) == 2.0
        assert iae(e, sample_time=0.01) == pytest.approx(0.02)


class TestValidation:
    @pytest.mark.parametrize("fn", [sae, rmse, iae])
    def test_needs_one_sample_after_t0(self, fn):
        with pytest.raises(SimulationError, match=r"T >= 1, got shape \(2, 1\)"):
            fn(np.zeros((2, 1)))

    def test_lists_are_accepted(self):
        assert sae([0.0, 1.0, -2.0]) == 3.0

    def test_strings_are_refused(self):
        with pytest.raises(SimulationError, match="error must be an array of numbers"):
            rmse(["a", "b"])

    @pytest.mark.parametrize("dt", [0.0, -1.0, np.nan, True, "x", [1.0]])
    def test_sample_time(self, dt):
        with pytest.raises(SimulationError, match="sample_time must be a positive number"):
            iae(np.zeros(3), dt)
