"""Tests of cascade_ilc.memory: the two batches of signals a controller keeps."""

import numpy as np

from cascade_ilc.memory import SignalMemory


def memory():
    """Two rows, T = 3, two zero columns before t = 0; previous batch [1, 2, 3, 4] and u 10.."""
    mem = SignalMemory(2, 3, 2)
    mem.prev[0, 2:] = [1.0, 2.0, 3.0, 4.0]
    mem.prev[1, 2:] = [10.0, 20.0, 30.0, 40.0]
    mem.reload()
    mem.clear()
    return mem


class TestSignalMemory:
    def test_set_writes_arrays_lists_and_increments(self):
        mem = memory()
        mem.set(0, 1, 5.0)  # y(1) = 5 against y(1, k-1) = 2: Δk = 3
        assert mem.cur[0, 3] == 5.0 and mem.cl[0][3] == 5.0 and mem.dk[0][3] == 3.0
        # a sample not yet given: Δk = 0 - prev
        assert mem.dk[0][4] == -3.0
        mem.unset(0, 1)
        assert mem.cur[0, 3] == 0.0 and mem.dk[0][3] == -2.0

    def test_windows(self):
        mem = memory()
        for t, x in enumerate([2.0, 4.0]):
            mem.set(0, t, x)
        # Δk y(-1..1) = [0 - 0, 2 - 1, 4 - 2]; before t = 0 every signal is zero
        np.testing.assert_array_equal(mem.dk_window(0, 1, 3), [0.0, 1.0, 2.0])
        # ΔkΔt y(0..1) = diff of [0, 1, 2]
        np.testing.assert_array_equal(mem.dkdt(0, 1, 2), [1.0, 1.0])
        np.testing.assert_array_equal(mem.held(1, 2), [10, 20, 30, 40, 40, 40])

    def test_swap_and_splice(self):
        mem = memory()
        for t in range(4):
            mem.set(0, t, 7.0 + t)
        mem.splice(2)  # samples 0, 1 of this batch replace the previous batch's
        np.testing.assert_array_equal(mem.prev[0, 2:], [7.0, 8.0, 3.0, 4.0])
        assert mem.pl[0][2:] == [7.0, 8.0, 3.0, 4.0]
        mem.swap()
        np.testing.assert_array_equal(mem.prev[0, 2:], [7.0, 8.0, 9.0, 10.0])
        mem.clear()
        assert mem.dk[0][2:] == [-7.0, -8.0, -9.0, -10.0] and not mem.cur.any()

    def test_lazy_arrays(self):
        # eager=False: the lists are written at once, the array when it is read
        mem = SignalMemory(2, 3, 2, eager=False)
        mem.set(1, 2, 6.0)
        assert mem.cl[1][4] == 6.0 and mem._cur[1, 4] == 0.0  # not yet written
        assert mem.cur[1, 4] == 6.0  # brought up to date by reading it
