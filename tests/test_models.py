"""Tests of cascade_ilc.models: CARMA sub-processes (1)-(6) and their cascade."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.signal import lfilter

from cascade_ilc.exceptions import DesignError, ModelError
from cascade_ilc.models import Cascade, SubProcess, as_coefficients

# Plant of the paper's section 5, (42)-(43).
PLANT_A0 = [1.0, -1.607, 0.6086]
PLANT_B0 = [0.0, 1.239, -0.9282]
PLANT_A1 = [1.0, -0.85]
PLANT_B1 = [1.0]
# Design models of the paper's section 5, (46)-(47).
MODEL_A0 = [1.0, -0.995]
MODEL_B0 = [0.0, 0.0, 1.0]  # q^-2
MODEL_A1 = [1.0, -0.8]
MODEL_B1 = [1.0]


def paper_model() -> Cascade:
    """Design models (46)-(47)."""
    return Cascade.of(SubProcess(MODEL_A0, MODEL_B0, "M0"), SubProcess(MODEL_A1, MODEL_B1, "M1"))


def paper_plant() -> Cascade:
    """Plant (42)-(43)."""
    return Cascade.of(SubProcess(PLANT_A0, PLANT_B0, "P0"), SubProcess(PLANT_A1, PLANT_B1, "P1"))


@pytest.fixture
def control():
    return pytest.importorskip("control")


class TestAsCoefficients:
    def test_returns_read_only_float_copy(self):
        source = [1, 2, 3]
        arr = as_coefficients("x", source)
        assert arr.dtype == np.float64
        np.testing.assert_array_equal(arr, [1.0, 2.0, 3.0])  # the input, as floats
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 5.0

    def test_copies_a_numpy_input(self):
        source = np.array([1.0, 2.0])
        arr = as_coefficients("x", source)
        source[0] = 9.0
        assert arr[0] == 1.0  # value before the caller's write
        assert source.flags.writeable  # the caller's array is left writable

    def test_error_class_is_configurable(self):
        with pytest.raises(DesignError, match="alpha must have at least one coefficient"):
            as_coefficients("alpha", [], error=DesignError)


class TestSubProcess:
    def test_paper_outer_model_46(self):
        sp = SubProcess(MODEL_A0, MODEL_B0, name="M0")
        np.testing.assert_array_equal(sp.A, [1.0, -0.995])  # (46): 1 - 0.995 q^-1
        np.testing.assert_array_equal(sp.B, [0.0, 0.0, 1.0])  # (46): q^-2
        assert sp.n == 1  # one lag in A
        assert sp.m == 2  # largest lag of B is 2
        assert sp.strictly_proper  # b_0 = 0, (4)
        assert sp.name == "M0"

    def test_paper_inner_model_47_is_not_strictly_proper(self):
        sp = SubProcess(MODEL_A1, MODEL_B1)
        assert sp.n == 1  # (47): 1 - 0.8 q^-1
        assert sp.m == 0  # (47): B1 = 1
        assert not sp.strictly_proper  # b_{1,0} = 1, (6)
        assert sp.name == "sub-process"  # the default label

    def test_arrays_are_read_only(self):
        sp = SubProcess(MODEL_A0, MODEL_B0)
        for arr in (sp.A, sp.B):
            with pytest.raises(ValueError, match="read-only"):
                arr[-1] = 0.0

    def test_input_arrays_are_copied(self):
        a = np.array(MODEL_A0)
        sp = SubProcess(a, MODEL_B0)
        a[1] = 0.0
        assert sp.A[1] == -0.995  # (46), unchanged by the caller's write

    def test_attributes_cannot_be_reassigned(self):
        sp = SubProcess(MODEL_A0, MODEL_B0)
        with pytest.raises(AttributeError):
            sp.A = np.array([1.0])

    def test_model_error_is_a_value_error(self):
        # exceptions.py: ModelError subclasses ValueError.
        with pytest.raises(ValueError, match="must be monic"):
            SubProcess([2.0, 1.0], [1.0])

    @pytest.mark.parametrize(
        ("A", "B", "message"),
        [
            # Non-monic A, (3)/(5): the message carries the value.
            (
                [2.0, 1.0],
                [1.0],
                "sub-process: A must be monic: its lag-0 coefficient is 2, expected 1",
            ),
            ([0.5, 0.1], [1.0], "A must be monic: its lag-0 coefficient is 0.5, expected 1"),
            ([-1.0], [1.0], "A must be monic: its lag-0 coefficient is -1, expected 1"),
            # Non-finite coefficients.
            ([1.0, np.nan], [1.0], "sub-process: A must have finite coefficients, got [1.0, nan]"),
            ([1.0], [0.0, np.inf], "sub-process: B must have finite coefficients, got [0.0, inf]"),
            ([1.0], [-np.inf], "B must have finite coefficients, got [-inf]"),
            # Empty.
            ([], [1.0], "A must have at least one coefficient, got none"),
            ([1.0], [], "B must have at least one coefficient, got none"),
            # Two-dimensional.
            (
                [[1.0, 0.5]],
                [1.0],
                "A must be one-dimensional (coefficients by lag), got shape (1, 2)",
            ),
            (
                [1.0],
                [[0.0], [1.0]],
                "B must be one-dimensional (coefficients by lag), got shape (2, 1)",
            ),
            # Scalars are 0-D, not a list of lags.
            (1.0, [1.0], "A must be one-dimensional (coefficients by lag), got shape ()"),
            # Strings and None.
            ("1 -0.5", [1.0], "A must be a sequence of numbers, got '1 -0.5'"),
            ([1.0], b"\x01", "B must be a sequence of numbers, got b'\\x01'"),
            (None, [1.0], "A must be a sequence of numbers, got None"),
            ([1.0], None, "B must be a sequence of numbers, got None"),
            ([1.0, "a"], [1.0], "A must be a sequence of numbers, got [1.0, 'a']"),
            ([1.0, [0.5, 0.2]], [1.0], "A must be a sequence of numbers"),  # ragged
            # All-zero B: the output would not depend on the input.
            ([1.0, -0.5], [0.0, 0.0], "B must have a non-zero coefficient, got [0.0, 0.0]"),
            ([1.0], [0.0], "the output would not depend on the input"),
        ],
    )
    def test_rejects(self, A, B, message):
        with pytest.raises(ModelError, match=re.escape(message)):
            SubProcess(A, B)

    def test_message_names_the_sub_process(self):
        with pytest.raises(ModelError, match=re.escape("valve: A must be monic")):
            SubProcess([3.0], [1.0], name="valve")

    def test_monic_check_runs_before_b_check(self):
        # A is validated first: a bad A is reported even if B is also bad.
        with pytest.raises(ModelError, match="A must be monic"):
            SubProcess([2.0], [0.0])

    def test_monic_message_shows_a_near_one_value(self):
        with pytest.raises(ModelError, match=re.escape("its lag-0 coefficient is 1.000000001")):
            SubProcess([1.000000001, -0.5], [1.0])

    @pytest.mark.parametrize("make", [lambda: SubProcess(MODEL_A0, MODEL_B0), paper_model])
    def test_models_can_be_compared_and_hashed(self, make):
        # value semantics: two models built from the same coefficients are equal, hash
        # alike (usable as dict keys), and differ from a model with other coefficients
        first, second = make(), make()
        assert first is not second and first == second and hash(first) == hash(second)
        assert {first: 1}[second] == 1
        other = SubProcess(MODEL_A1, MODEL_B1)
        assert first != other and (first == other) is False


class TestSubProcessOutput:
    def test_one_sample_by_hand(self):
        # A = 1 - 1.5 q^-1 + 0.7 q^-2, B = 0.5 + 2 q^-1 - q^-2.
        sp = SubProcess([1.0, -1.5, 0.7], [0.5, 2.0, -1.0])
        y_past = np.array([3.0, 2.0])  # y(t-1), y(t-2)
        x_recent = np.array([4.0, 1.0, -2.0])  # x(t), x(t-1), x(t-2)
        # Hand: y(t) = 1.5*3 - 0.7*2 + 0.5*4 + 2*1 - 1*(-2) + 0.25
        #            = 4.5 - 1.4 + 2 + 2 + 2 + 0.25 = 9.35
        assert sp.output(y_past, x_recent, d=0.25) == pytest.approx(9.35, rel=1e-14)
        # Without d: 9.35 - 0.25 = 9.1.
        assert sp.output(y_past, x_recent) == pytest.approx(9.1, rel=1e-14)

    def test_returns_a_python_float(self):
        sp = SubProcess([1.0, -0.5], [1.0])
        assert type(sp.output(np.array([1.0]), np.array([1.0]))) is float

    def test_strictly_proper_ignores_x_t(self):
        sp = SubProcess(MODEL_A0, MODEL_B0)  # (46)
        y_past = np.array([10.0])  # y(t-1)
        # Hand: y(t) = 0.995*10 + 1*x(t-2) = 9.95 + 3 = 12.95, whatever x(t) is.
        for x_t in (0.0, 1e6, -7.0):
            x_recent = np.array([x_t, 5.0, 3.0])  # x(t), x(t-1), x(t-2)
            assert sp.output(y_past, x_recent) == pytest.approx(12.95, rel=1e-14)

    def test_pure_gain_has_no_past(self):
        sp = SubProcess([1.0], [2.0])  # y(t) = 2 x(t)
        assert sp.output(np.zeros(0), np.array([1.5])) == 3.0  # 2 * 1.5

    @pytest.mark.parametrize(
        ("A", "B"),
        [(PLANT_A0, PLANT_B0), (PLANT_A1, PLANT_B1), ([1.0, -0.3], [0.0, 0.0, 1.0, 0.5])],
    )
    def test_recursion_matches_lfilter(self, A, B):
        # Newest-first ordering, checked against scipy's direct-form filter from rest.
        sp = SubProcess(A, B)
        x = np.random.default_rng(0).normal(size=40)
        d = np.random.default_rng(1).normal(size=40)
        y = np.zeros(40)
        for t in range(40):
            y_past = np.array([y[t - j] if t - j >= 0 else 0.0 for j in range(1, sp.n + 1)])
            x_recent = np.array([x[t - j] if t - j >= 0 else 0.0 for j in range(sp.m + 1)])
            y[t] = sp.output(y_past, x_recent, d[t])
        # A y = B x + d  <=>  y = (B/A) x + (1/A) d.
        expected = lfilter(sp.B, sp.A, x) + lfilter([1.0], sp.A, d)
        np.testing.assert_allclose(y, expected, rtol=1e-10, atol=1e-10)


class TestSteadyStateGain:
    @pytest.mark.parametrize(
        ("A", "B", "gain"),
        [
            (MODEL_A0, MODEL_B0, 200.0),  # (46): 1 / (1 - 0.995)
            (MODEL_A1, MODEL_B1, 5.0),  # (47): 1 / (1 - 0.8)
            (PLANT_A1, PLANT_B1, 1.0 / 0.15),  # (43): 1 / (1 - 0.85)
            # (42): (1.239 - 0.9282) / (1 - 1.607 + 0.6086) = 0.3108 / 0.0016 = 194.25
            (PLANT_A0, PLANT_B0, 194.25),
            ([1.0], [-2.0, 0.5], -1.5),  # static: B(1) = -2 + 0.5
        ],
    )
    def test_gain(self, A, B, gain):
        assert SubProcess(A, B).steady_state_gain() == pytest.approx(gain, rel=1e-9)

    def test_integrator_has_infinite_gain(self):
        # A = 1 - q^-1 has a root at 1: A(1) = 0.
        assert SubProcess([1.0, -1.0], [0.0, 1.0]).steady_state_gain() == float("inf")
        # The sign follows B(1): B = -q^-1 gives -inf.
        assert SubProcess([1.0, -1.0], [0.0, -1.0]).steady_state_gain() == float("-inf")

    def test_zero_over_zero_gain_is_refused(self):
        # A = 1 - q^-1 and B = q^-1 - q^-2 both vanish at q = 1.
        with pytest.raises(ModelError, match="A\\(1\\) = B\\(1\\) = 0"):
            SubProcess([1.0, -1.0], [0.0, 1.0, -1.0]).steady_state_gain()

    def test_series_gain_is_the_product(self):
        # (48): 200 * 5 = 1000 (gains of (46) and (47)).
        assert paper_model().series().steady_state_gain() == pytest.approx(1000.0, rel=1e-9)


# (A, B) by lag, of several orders, used for the transfer-function round trip.
TF_CASES = [
    (MODEL_A0, MODEL_B0),  # (46): strictly proper, delay 2, m > n
    (MODEL_A1, MODEL_B1),  # (47): b_0 != 0, m < n
    (PLANT_A0, PLANT_B0),  # (42): strictly proper, n = m = 2
    ([1.0, -1.5, 0.5], [0.0, 1.0]),  # strictly proper, m < n
    ([1.0], [2.0]),  # static gain
    ([1.0, 0.2, -0.1, 0.05], [0.5, 0.25, 0.0, 0.1]),  # third order, b_0 != 0
]


def _lag_eval(poly, z):
    return sum(c * z ** (-j) for j, c in enumerate(poly))


def _trim_back(arr):
    return np.trim_zeros(np.asarray(arr, dtype=float), "b")


class TestToTransferFunction:
    @pytest.mark.parametrize(("A", "B"), TF_CASES)
    def test_same_frequency_response(self, control, A, B):
        sp = SubProcess(A, B)
        tf = sp.to_transfer_function()
        assert tf.dt is True  # unspecified sampling time by default
        for z in (0.3 + 1.1j, -2.0 + 0.5j, np.exp(0.7j)):
            # B(z^-1) / A(z^-1), evaluated directly from the lag coefficients.
            assert complex(tf(z)) == pytest.approx(_lag_eval(B, z) / _lag_eval(A, z), rel=1e-12)

    def test_paper_model_46_in_powers_of_z(self, control):
        # q^-2 / (1 - 0.995 q^-1) = 1 / (z^2 - 0.995 z).
        tf = SubProcess(MODEL_A0, MODEL_B0).to_transfer_function(dt=0.1)
        assert tf.dt == 0.1
        np.testing.assert_allclose(np.trim_zeros(tf.num[0][0], "f"), [1.0])
        np.testing.assert_allclose(tf.den[0][0], [1.0, -0.995, 0.0])


class TestFromTransferFunction:
    @pytest.mark.parametrize(("A", "B"), TF_CASES)
    def test_round_trip_up_to_trailing_zeros(self, control, A, B):
        back = SubProcess.from_transfer_function(SubProcess(A, B).to_transfer_function(), "back")
        assert back.name == "back"
        np.testing.assert_allclose(_trim_back(back.A), _trim_back(A), rtol=1e-14)
        np.testing.assert_allclose(_trim_back(back.B), _trim_back(B), rtol=1e-14)
        assert back.strictly_proper == (B[0] == 0.0)

    @pytest.mark.parametrize(("A", "B"), [TF_CASES[0], TF_CASES[1], TF_CASES[3]])
    def test_round_trip_keeps_orders(self, control, A, B):
        sp = SubProcess(A, B)
        back = SubProcess.from_transfer_function(sp.to_transfer_function())
        assert (back.n, back.m) == (sp.n, sp.m)

    def test_normalizes_a_non_monic_denominator(self, control):
        # (2z + 1) / (2z - 1) = (2 + z^-1) / (2 - z^-1) = (1 + 0.5 q^-1) / (1 - 0.5 q^-1).
        sp = SubProcess.from_transfer_function(control.tf([2.0, 1.0], [2.0, -1.0], True))
        np.testing.assert_allclose(sp.A, [1.0, -0.5])
        np.testing.assert_allclose(sp.B, [1.0, 0.5])

    def test_strictly_proper_tf(self, control):
        # 1 / (z - 0.5) = q^-1 / (1 - 0.5 q^-1): the relative degree becomes b_0 = 0.
        sp = SubProcess.from_transfer_function(control.tf([1.0], [1.0, -0.5], 1.0))
        np.testing.assert_allclose(sp.A, [1.0, -0.5])
        np.testing.assert_allclose(sp.B, [0.0, 1.0])
        assert sp.strictly_proper

    def test_rejects_continuous_time(self, control):
        tf = control.tf([1.0], [1.0, 1.0])  # dt = 0: continuous
        with pytest.raises(
            ModelError, match=re.escape("P0: transfer function must be discrete-time, got dt=0")
        ):
            SubProcess.from_transfer_function(tf, name="P0")

    def test_rejects_unspecified_timebase(self, control):
        tf = control.tf([1.0], [1.0, 1.0], None)  # dt = None: may be continuous
        with pytest.raises(ModelError, match=re.escape("must be discrete-time, got dt=None")):
            SubProcess.from_transfer_function(tf)

    def test_rejects_improper(self, control):
        tf = control.tf([1.0, 0.0, 0.0], [1.0, -0.5], True)  # z^2 / (z - 0.5)
        message = "must be proper: numerator degree 2 exceeds denominator degree 1"
        with pytest.raises(ModelError, match=re.escape(message)):
            SubProcess.from_transfer_function(tf)

    def test_rejects_mimo(self, control):
        tf = control.tf([[[1.0], [1.0]]], [[[1.0, 0.5], [1.0, 0.5]]], True)  # 1 output, 2 inputs
        with pytest.raises(ModelError, match=re.escape("transfer function must be SISO, got 1x2")):
            SubProcess.from_transfer_function(tf)

    def test_rejects_zero_numerator(self, control):
        tf = control.tf([0.0], [1.0, -0.5], True)
        with pytest.raises(ModelError, match="B must have a non-zero coefficient"):
            SubProcess.from_transfer_function(tf)

    @pytest.mark.parametrize(
        ("bad", "type_name"), [("1/(z-0.5)", "str"), (None, "NoneType"), ("ss", "StateSpace")]
    )
    def test_rejects_non_transfer_function(self, control, bad, type_name):
        if bad == "ss":
            bad = control.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], True)
        message = f"P0: tf must be a control.TransferFunction, got {type_name}"
        with pytest.raises(ModelError, match=re.escape(message)):
            SubProcess.from_transfer_function(bad, name="P0")


class TestCascade:
    def test_paper_model(self):
        cascade = paper_model()
        assert len(cascade.stages) == 2
        assert cascade.outer.name == "M0"  # (46), stage 0
        assert cascade.inner.name == "M1"  # (47), the last stage
        assert cascade.outer is cascade.stages[0]
        assert cascade.inner is cascade.stages[-1]

    def test_of_is_the_two_stage_constructor(self):
        outer, inner = SubProcess(MODEL_A0, MODEL_B0), SubProcess(MODEL_A1, MODEL_B1)
        assert Cascade.of(outer, inner).stages == Cascade((outer, inner)).stages

    def test_pickled_without_the_engines_arrays(self):
        # the flat arrays the engine keeps on a cascade (engine._flat) stay out of its
        # pickle: as large as a fresh cascade's, and the loaded one makes its own
        import pickle

        from cascade_ilc.engine._flat import _plants_of

        cascade = paper_model()
        fresh = len(pickle.dumps(cascade))
        kept = _plants_of((cascade,))
        assert cascade.__dict__["_flat"] is kept
        data = pickle.dumps(cascade)
        assert len(data) == fresh
        back = pickle.loads(data)
        assert back == cascade and "_flat" not in back.__dict__
        np.testing.assert_array_equal(_plants_of((back,)).A, kept.A)
        np.testing.assert_array_equal(_plants_of((back,)).B, kept.B)

    def test_list_of_stages_becomes_a_tuple(self):
        outer, inner = SubProcess(MODEL_A0, MODEL_B0), SubProcess(MODEL_A1, MODEL_B1)
        cascade = Cascade([outer, inner])
        assert isinstance(cascade.stages, tuple)
        assert cascade.stages[0] is outer

    def test_three_stages(self):
        stages = (
            SubProcess([1.0], [0.0, 1.0]),
            SubProcess([1.0], [0.0, 2.0]),
            SubProcess([1.0], [3.0]),
        )
        cascade = Cascade(stages)
        assert cascade.outer is stages[0]
        assert cascade.inner is stages[2]

    def test_inner_stage_may_be_strictly_proper(self):
        # Only the outer stages must be strictly proper, (4); b_{1,0} = 0 is allowed, and
        # kept as given (a delay of one sample in the inner stage).
        cascade = Cascade.of(SubProcess(MODEL_A0, MODEL_B0), SubProcess([1.0], [0.0, 1.0]))
        np.testing.assert_array_equal(cascade.inner.B, [0.0, 1.0])
        np.testing.assert_array_equal(cascade.outer.B, MODEL_B0)

    def test_outer_stage_not_strictly_proper(self):
        outer = SubProcess([1.0, -0.5], [0.3, 1.0], name="cavity")
        message = "B0 (cavity) must be strictly proper: its lag-0 coefficient is 0.3, expected 0"
        with pytest.raises(ModelError, match=re.escape(message)):
            Cascade.of(outer, SubProcess(MODEL_A1, MODEL_B1))

    def test_middle_stage_not_strictly_proper(self):
        stages = (
            SubProcess([1.0], [0.0, 1.0]),
            SubProcess([1.0], [-2.0, 1.0], name="mid"),
            SubProcess([1.0], [1.0]),
        )
        message = "B1 (mid) must be strictly proper: its lag-0 coefficient is -2, expected 0"
        with pytest.raises(ModelError, match=re.escape(message)):
            Cascade(stages)

    @pytest.mark.parametrize("count", [0, 1])
    def test_needs_two_stages(self, count):
        stages = (SubProcess(MODEL_A0, MODEL_B0),) * count
        with pytest.raises(ModelError, match=f"a cascade needs at least 2 stages, got {count}"):
            Cascade(stages)

    @pytest.mark.parametrize(
        "stages",
        [
            (SubProcess(MODEL_A0, MODEL_B0), "inner"),
            ((MODEL_A0, MODEL_B0), (MODEL_A1, MODEL_B1)),
            SubProcess(MODEL_A0, MODEL_B0),  # a single stage, not a sequence
            "ab",
            None,
        ],
    )
    def test_rejects_non_sub_process_stages(self, stages):
        with pytest.raises(ModelError, match="stages must be a sequence of SubProcess, got"):
            Cascade(stages)


class TestSeries:
    def test_paper_series_model_48(self):
        series = paper_model().series()
        # A = (1 - 0.995 q^-1)(1 - 0.8 q^-1)
        #   = 1 - (0.995 + 0.8) q^-1 + 0.995*0.8 q^-2 = 1 - 1.795 q^-1 + 0.796 q^-2
        np.testing.assert_allclose(series.A, [1.0, -1.795, 0.796], rtol=1e-14)
        # B = q^-2 * 1 = q^-2
        np.testing.assert_array_equal(series.B, [0.0, 0.0, 1.0])
        assert series.strictly_proper
        assert series.name == "series model"

    def test_paper_plant_series(self):
        series = paper_plant().series()
        # A = (1 - 1.607 q^-1 + 0.6086 q^-2)(1 - 0.85 q^-1)
        #   = 1 + (-1.607 - 0.85) q^-1 + (0.6086 + 1.607*0.85) q^-2 - 0.85*0.6086 q^-3
        #   = 1 - 2.457 q^-1 + 1.97455 q^-2 - 0.51731 q^-3
        np.testing.assert_allclose(series.A, [1.0, -2.457, 1.97455, -0.51731], rtol=1e-13)
        # B = (1.239 q^-1 - 0.9282 q^-2) * 1
        np.testing.assert_allclose(series.B, [0.0, 1.239, -0.9282], rtol=1e-14)

    def test_three_stage_series(self):
        stages = (
            SubProcess([1.0, -0.5], [0.0, 1.0]),
            SubProcess([1.0, 0.2], [0.0, 2.0]),
            SubProcess([1.0], [3.0, 1.0]),
        )
        series = Cascade(stages).series()
        # A = (1 - 0.5 q^-1)(1 + 0.2 q^-1) = 1 - 0.3 q^-1 - 0.1 q^-2
        np.testing.assert_allclose(series.A, [1.0, -0.3, -0.1], rtol=1e-14)
        # B = q^-1 * 2 q^-1 * (3 + q^-1) = 6 q^-2 + 2 q^-3
        np.testing.assert_allclose(series.B, [0.0, 0.0, 6.0, 2.0], rtol=1e-14)


class TestObserved:
    STAGES = (
        SubProcess([1.0, -0.5], [0.0, 1.0], "a"),
        SubProcess([1.0, 0.2], [0.0, 2.0], "b"),
        SubProcess([1.0, -0.1], [0.0, 0.5], "c"),
        SubProcess([1.0], [3.0, 1.0], "d"),
    )

    def test_outer_and_inner_only(self):
        merged = Cascade(self.STAGES[:3] + self.STAGES[3:]).observed((0, 3))
        assert len(merged.stages) == 2
        outer = merged.outer
        # (48) over stages a, b, c: A = (1 - 0.5 q^-1)(1 + 0.2 q^-1)(1 - 0.1 q^-1)
        np.testing.assert_allclose(
            outer.A, np.convolve(np.convolve([1, -0.5], [1, 0.2]), [1, -0.1])
        )
        # B = q^-1 * 2 q^-1 * 0.5 q^-1 = q^-3
        np.testing.assert_allclose(outer.B, [0.0, 0.0, 0.0, 1.0])
        assert outer.name == "a * b * c"
        assert merged.inner is self.STAGES[3]

    def test_middle_group(self):
        merged = Cascade(self.STAGES).observed((0, 1, 3))
        assert merged.stages[0] is self.STAGES[0]
        np.testing.assert_allclose(merged.stages[1].B, [0.0, 0.0, 1.0])  # 2 q^-1 * 0.5 q^-1
        assert merged.inner is self.STAGES[3]

    def test_all_kept_is_the_same(self):
        chain = Cascade(self.STAGES)
        assert chain.observed(range(4)) is chain

    @pytest.mark.parametrize("keep", [(1, 3), (0, 2), (0,), (0, 2, 1, 3), (0, 0, 3), "03", None])
    def test_validation(self, keep):
        with pytest.raises(ModelError, match="keep must list increasing stage indices from 0 to 3"):
            Cascade(self.STAGES).observed(keep)


class TestOutputWindows:
    def test_wrong_window_lengths(self):
        sp = SubProcess([1.0, -0.5], [0.0, 1.0], name="cavity")
        with pytest.raises(
            ModelError, match="cavity: output\\(\\) needs 1 past outputs and 2 recent"
        ):
            sp.output(np.zeros(2), np.zeros(2))
