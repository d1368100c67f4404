"""Tests of cascade_ilc.metrics: SAE (50), RMSE, IAE."""

import numpy as np
import pytest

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
