"""The shared argument checks of ``cascade_ilc._arrays``."""

import numpy as np
import pytest

from cascade_ilc._arrays import integer
from cascade_ilc.exceptions import DesignError


class TestInteger:
    @pytest.mark.parametrize("value", [0, 3, np.int64(3), np.uint8(7), 2**70])
    def test_integers_pass_as_int(self, value):
        out = integer("n", value, DesignError)
        assert type(out) is int and out == int(value)

    @pytest.mark.parametrize("value", [True, np.bool_(False), 1.0, "1", None, [1], np.array(1.0)])
    def test_non_integers_refused(self, value):
        with pytest.raises(DesignError, match=r"^n must be an integer, got "):
            integer("n", value, DesignError)

    def test_bounds_are_inclusive(self):
        assert integer("n", 1, DesignError, minimum=1, maximum=8) == 1
        assert integer("n", 8, DesignError, minimum=1, maximum=8) == 8
        with pytest.raises(DesignError, match=r"^n must be an integer in 1\.\.8, got 9$"):
            integer("n", 9, DesignError, minimum=1, maximum=8)
        with pytest.raises(DesignError, match=r"^n must be an integer >= 1, got 0$"):
            integer("n", 0, DesignError, minimum=1)
        with pytest.raises(DesignError, match=r"^n must be an integer <= 2, got 3$"):
            integer("n", 3, DesignError, maximum=2)

    def test_message_says_what_and_the_error_type(self):
        with pytest.raises(ValueError, match=r"^T must be an integer >= 1 \(a batch\), got -1$"):
            integer("T", -1, DesignError, minimum=1, what="(a batch)")

    def test_long_values_are_shortened(self):
        with pytest.raises(DesignError) as info:
            integer("n", "x" * 10_000, DesignError)
        assert len(str(info.value)) < 100


class TestSingleBlasThread:
    @staticmethod
    def blas_threads():
        from threadpoolctl import threadpool_info

        return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}

    def test_set_once_for_every_thread(self, monkeypatch):
        # analyze's main thread and its tuning-map thread both run the library: the limit
        # (process state) is set once, by the first, and kept until the last leaves
        import threading

        import threadpoolctl

        from cascade_ilc._arrays import single_blas_thread

        made = []
        real = threadpoolctl.threadpool_limits

        def counted(*args, **kwargs):
            made.append(kwargs)
            return real(*args, **kwargs)

        monkeypatch.setattr(threadpoolctl, "threadpool_limits", counted)
        entered, left, seen = threading.Event(), threading.Event(), []

        def other():
            with single_blas_thread:
                entered.set()
                left.wait(10)
                seen.append(self.blas_threads())  # after the first thread left

        with single_blas_thread:
            worker = threading.Thread(target=other)
            worker.start()
            assert entered.wait(10)
            assert self.blas_threads() == {1}
        left.set()  # the first user has left, the other is still in
        worker.join(10)
        assert made == [{"limits": 1, "user_api": "blas"}]  # one limit for both threads
        assert seen == [{1}]

    def test_nested(self):
        import scipy.linalg  # noqa: F401
        from threadpoolctl import threadpool_limits

        from cascade_ilc._arrays import one_blas_thread, single_blas_thread

        @one_blas_thread
        def inner():
            return self.blas_threads()

        with threadpool_limits(limits=2, user_api="blas"):
            with single_blas_thread:
                assert inner() == {1}
                assert self.blas_threads() == {1}  # the inner call did not lift it
            assert inner() == {1} and self.blas_threads() == {2}
