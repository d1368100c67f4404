"""Tests of cascade_ilc.plotting: the SAE plots (Figs. 4, 6), the outputs (Fig. 5), files."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")  # no display in the tests; plotting itself never touches pyplot

import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.image import imread

from cascade_ilc import plotting
from cascade_ilc.controllers import IntegratedController
from cascade_ilc.design import design_cascade
from cascade_ilc.exceptions import PlottingError
from cascade_ilc.models import Cascade, SubProcess
from cascade_ilc.plotting import (
    plot_outputs,
    plot_sae,
    plot_sae_comparison,
    save_figure,
)
from cascade_ilc.simulation import CascadePlant, Disturbances, SimulationResult, simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

K, T = 5, 40


@pytest.fixture(scope="module")
def converging() -> SimulationResult:
    """Solution 2 on its own design model (46)-(47), parameters of Table 1, 5 batches."""
    model = Cascade.of(SubProcess([1, -0.995], [0, 0, 1]), SubProcess([1, -0.8], [1]))
    d2 = design_cascade(model, N=5, M=2, alpha=1, beta=10, gamma=100)
    yr = np.where(np.arange(T + 1) < 20, 200.0, 300.0)
    return simulate(
        IntegratedController(d2, yr),
        CascadePlant(model),
        Disturbances.zeros(K, T),
        label="Solution 2",
    )


def _synthetic(label: str, y0: np.ndarray, diverged_at: tuple[int, int] | None) -> SimulationResult:
    ref = np.full(y0.shape[1], 100.0)
    z = np.zeros_like(y0)
    return SimulationResult(
        label=label,
        reference=ref,
        y=np.stack([y0, z]),
        u=z,
        d=np.stack([z, z]),
        diverged_at=diverged_at,
    )


@pytest.fixture
def diverged() -> SimulationResult:
    """Stopped at batch 3, t = 7, the way simulate() leaves it: NaN afterwards, SAE inf."""
    y0 = np.full((K, T + 1), np.nan)
    y0[0] = 90.0
    y0[1] = -1e40
    y0[2, :7] = 1e90
    return _synthetic("Solution 1", y0, (3, 7))


@pytest.fixture
def diverged_at_once() -> SimulationResult:
    """Stopped in the first sample of batch 1: no finite SAE at all."""
    return _synthetic("at once", np.full((K, T + 1), np.nan), (1, 0))


def _data_lines(ax: Axes) -> list:
    return list(ax.get_lines())


class TestPlotSae:
    def test_returns_a_figure_with_one_curve_over_batches(self, converging):
        fig = plot_sae(converging)
        assert isinstance(fig, Figure)
        (ax,) = fig.axes
        (line,) = _data_lines(ax)
        np.testing.assert_array_equal(line.get_xdata(), np.arange(1, K + 1))
        np.testing.assert_allclose(line.get_ydata(), converging.sae)
        assert line.get_marker() == "o"
        assert ax.get_xlabel() == "batch k"
        assert ax.get_ylabel() == "SAE(k)"
        assert ax.get_title() == "Solution 2: SAE per batch"
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["Solution 2"]
        assert tuple(fig.get_size_inches()) == pytest.approx((7, 4))

    def test_linear_scale_for_a_narrow_range(self):
        # SAE from 10 to 4000: under three decades
        y0 = 100.0 - np.array([10.0, 100.0, 4000.0])[:, None] / T * np.ones((3, T + 1))
        fig = plot_sae(_synthetic("narrow", y0, None))
        assert fig.axes[0].get_yscale() == "linear"

    def test_log_scale_for_a_wide_range(self):
        # SAE from 1 to 1e5: five decades
        y0 = 100.0 - np.array([1e5, 1e2, 1.0])[:, None] / T * np.ones((3, T + 1))
        fig = plot_sae(_synthetic("wide", y0, None))
        assert fig.axes[0].get_yscale() == "log"

    def test_log_scale_chosen_for_a_divergent_run(self, diverged):
        assert np.isinf(diverged.sae[2:]).all()  # the fixture is what simulate() produces
        fig = plot_sae(diverged)
        ax = fig.axes[0]
        assert ax.get_yscale() == "log"
        (line,) = _data_lines(ax)
        assert np.isnan(line.get_ydata()[2:]).all()  # unfinished batches are gaps
        texts = [t.get_text() for t in ax.texts]
        assert "diverged at batch 3, t=7" in texts
        assert ax.get_xlim() == (0.5, K + 0.5)  # the unfinished batches stay on the axis

    @pytest.mark.parametrize("log", [True, False])
    def test_explicit_log_overrides_the_choice(self, diverged, converging, log):
        for result in (diverged, converging):
            scale = plot_sae(result, log=log).axes[0].get_yscale()
            assert scale == ("log" if log else "linear")

    def test_divergence_in_the_first_sample_does_not_raise(self, diverged_at_once, tmp_path):
        fig = plot_sae(diverged_at_once)
        assert "diverged at batch 1, t=0" in [t.get_text() for t in fig.axes[0].texts]
        assert save_figure(fig, tmp_path / "once.png").stat().st_size > 0

    def test_infinite_sae_without_diverged_at_is_marked(self):
        y0 = np.full((3, T + 1), 100.0)
        y0[1, 4] = np.inf
        fig = plot_sae(_synthetic("inf", y0, None))
        assert fig.axes[0].get_yscale() == "log"
        assert "non-finite SAE from batch 2" in [t.get_text() for t in fig.axes[0].texts]

    @pytest.mark.parametrize("log", [None, True])
    def test_zero_sae_on_a_log_axis(self, tmp_path, log):
        # perfect tracking gives SAE 0, which a log axis leaves out without a warning
        y0 = np.ones((3, T + 1)) * (100.0 - np.array([0.0, 1.0, 1e4])[:, None])
        fig = plot_sae(_synthetic("zero", y0, None), log=log)
        ax = fig.axes[0]
        assert ax.get_yscale() == "log"
        # (50) by hand: |100 - y0| over t = 1..T, T = 40 samples: 0, 40 and 4e5
        np.testing.assert_array_equal(_data_lines(ax)[0].get_ydata(), [0.0, 40.0, 4e5])
        save_figure(fig, tmp_path / "zero.png")  # draws it; a warning would be an error
        low, high = ax.get_ylim()
        assert 0 < low < 40 and high > 4e5  # scaled by the positive values, both shown

    def test_only_zero_sae_on_a_log_axis(self, tmp_path):
        fig = plot_sae_comparison([_synthetic("zero", np.full((3, T + 1), 100.0), None)])
        (ax,) = fig.axes
        np.testing.assert_array_equal(_data_lines(ax)[0].get_ydata(), [0.0, 0.0, 0.0])
        save_figure(fig, tmp_path / "zero.png")  # draws it; a warning would be an error
        # nothing positive to scale the log axis by: the fixed decade of _style_sae_axes
        assert ax.get_yscale() == "log" and ax.get_ylim() == (1.0, 10.0)
        # (7, 4) inches at plotting.DPI
        assert imread(tmp_path / "zero.png").shape[:2] == (4 * plotting.DPI, 7 * plotting.DPI)

    def test_draws_into_given_axes(self, converging):
        fig = Figure()
        ax = fig.subplots()
        assert plot_sae(converging, ax=ax, title="Fig. 6") is fig
        assert len(_data_lines(ax)) == 1
        assert ax.get_title() == "Fig. 6"

    def test_empty_title_and_label(self, converging):
        y0 = np.full((2, T + 1), 90.0)
        ax = plot_sae(_synthetic("", y0, None), title="").axes[0]
        assert ax.get_title() == ""
        assert ax.get_legend() is None

    def test_rejects_a_non_result(self):
        with pytest.raises(TypeError, match="result must be a SimulationResult"):
            plot_sae(np.ones(3))

    def test_rejects_a_non_axes(self, converging):
        with pytest.raises(TypeError, match="ax must be a matplotlib Axes"):
            plot_sae(converging, ax="left")


class TestPlotOutputs:
    def test_default_batches_are_first_three_and_last(self, converging):
        fig = plot_outputs(converging)
        (ax,) = fig.axes
        lines = _data_lines(ax)
        assert len(lines) == 1 + 4  # reference and batches 1, 2, 3, K = 5
        labels = [line.get_label() for line in lines]
        assert labels == ["y_r (reference)", "batch 1", "batch 2", "batch 3", "batch 5"]
        np.testing.assert_array_equal(lines[0].get_xdata(), np.arange(T + 1))
        np.testing.assert_array_equal(lines[0].get_ydata(), converging.reference)
        np.testing.assert_array_equal(lines[-1].get_ydata(), converging.y0[K - 1])
        assert ax.get_xlabel() == "t (samples)"
        assert ax.get_ylabel() == "y0 (outer output)"
        assert ax.get_legend() is not None

    @pytest.mark.parametrize(
        ("which", "expected"),
        [([2, 4], [2, 4]), (3, [3]), ((5, 1, 5), [5, 1]), (np.array([1, 2]), [1, 2])],
    )
    def test_asked_batches_are_drawn(self, converging, which, expected):
        lines = _data_lines(plot_outputs(converging, which=which).axes[0])
        assert [line.get_label() for line in lines[1:]] == [f"batch {k}" for k in expected]

    def test_few_batches_default(self):
        y0 = np.full((2, T + 1), 90.0)
        lines = _data_lines(plot_outputs(_synthetic("two", y0, None)).axes[0])
        assert [line.get_label() for line in lines[1:]] == ["batch 1", "batch 2"]

    def test_inner_panel(self, converging):
        fig = plot_outputs(converging, [1, 5], show_inner=True)
        top, bottom, right = fig.axes  # u on its own (right) axis
        assert len(_data_lines(top)) == 1 + 2
        inner, inputs = _data_lines(bottom), _data_lines(right)
        assert len(inner) == len(inputs) == 2  # y1 and u of each batch
        np.testing.assert_array_equal(inner[0].get_ydata(), converging.y1[0])
        np.testing.assert_array_equal(inputs[0].get_ydata(), converging.u[0])
        assert inner[0].get_color() == _data_lines(top)[1].get_color()  # colour = batch
        assert inputs[0].get_color() == inner[0].get_color()
        assert right.get_ylabel() == "u (dashed)"
        assert bottom.get_xlabel() == "t (samples)"
        assert [t.get_text() for t in bottom.get_legend().get_texts()] == [
            "y1 (inner output)",
            "u (input)",
        ]

    def test_draws_into_given_axes(self, converging):
        fig = Figure()
        ax = fig.subplots()
        assert plot_outputs(converging, [1], ax=ax) is fig
        assert len(_data_lines(ax)) == 2
        pair = Figure().subplots(2, 1)
        assert plot_outputs(converging, ax=list(pair), show_inner=True) is pair[0].figure

    def test_inner_panel_needs_two_axes(self, converging):
        ax = Figure().subplots()
        with pytest.raises(ValueError, match="ax must be a sequence of 2 Axes"):
            plot_outputs(converging, ax=ax, show_inner=True)

    @pytest.mark.parametrize("bad", [0, K + 1, -1, [1, 6], [2, 0]])
    def test_out_of_range_batches(self, converging, bad):
        with pytest.raises(ValueError, match=rf"which must be in 1\.\.{K}"):
            plot_outputs(converging, bad)

    @pytest.mark.parametrize("bad", [[1.5], [True], ["1"], 2.0, []])
    def test_malformed_batches(self, converging, bad):
        with pytest.raises(PlottingError, match="which must"):
            plot_outputs(converging, bad)

    def test_run_that_kept_some_batches(self, converging):
        # batches 2 and 5 of the 5 kept: each drawn from its own row, the same lines
        # as the full run's; a batch not kept is refused by name
        j = [1, 4]
        part = SimulationResult(
            label=converging.label,
            reference=converging.reference,
            y=converging.y[:, j],
            u=converging.u[j],
            d=converging.d[:, j],
            kept=np.array([2, 5]),
            sae=converging.sae,
            rmse=converging.rmse,
        )
        fig = plot_outputs(part, [2, 5], show_inner=True)
        full = plot_outputs(converging, [2, 5], show_inner=True)
        for a, b in zip(fig.axes, full.axes, strict=True):
            for la, lb in zip(_data_lines(a), _data_lines(b), strict=True):
                np.testing.assert_array_equal(la.get_ydata(), lb.get_ydata())
        with pytest.raises(PlottingError, match=r"which: batch 1 was not kept by the run"):
            plot_outputs(part)  # the default asks for batch 1

    def test_divergent_run_does_not_raise(self, diverged, tmp_path):
        fig = plot_outputs(diverged, show_inner=True)  # batch 5 is all NaN
        assert len(_data_lines(fig.axes[0])) == 1 + 4
        assert save_figure(fig, tmp_path / "diverged.svg").stat().st_size > 0


class TestPlotSaeComparison:
    def test_mapping_keys_are_labels(self, converging, diverged):
        fig = plot_sae_comparison({"Fig. 6": converging, "Fig. 4": diverged})
        ax = fig.axes[0]
        assert ax.get_yscale() == "log"
        lines = _data_lines(ax)
        assert len(lines) == 2
        assert lines[0].get_label() == "Fig. 6"
        assert lines[1].get_label() == "Fig. 4 (diverged at batch 3, t=7)"
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert legend == [line.get_label() for line in lines]

    def test_sequence_uses_result_labels(self, converging, diverged_at_once):
        unnamed = _synthetic("", np.full((3, T + 1), 99.0), None)
        lines = _data_lines(plot_sae_comparison([converging, unnamed, diverged_at_once]).axes[0])
        assert [line.get_label() for line in lines] == [
            "Solution 2",
            "run 2",
            "at once (diverged at batch 1, t=0)",
        ]

    def test_single_result_and_given_axes(self, converging):
        fig = Figure()
        ax = fig.subplots()
        assert plot_sae_comparison(converging, ax=ax, log=False) is fig
        assert ax.get_yscale() == "linear"
        assert len(_data_lines(ax)) == 1

    def test_different_batch_counts(self, converging):
        longer = _synthetic("long", np.full((8, T + 1), 99.0), None)
        ax = plot_sae_comparison([converging, longer]).axes[0]
        assert ax.get_xlim() == (0.5, 8.5)

    def test_empty(self):
        with pytest.raises(ValueError, match="results must hold at least one"):
            plot_sae_comparison({})

    def test_wrong_members(self, converging):
        with pytest.raises(TypeError, match=r"results\[1\] must be a SimulationResult"):
            plot_sae_comparison([converging, "Solution 1"])
        with pytest.raises(TypeError, match=r"results\['b'\] must be a SimulationResult"):
            plot_sae_comparison({"a": converging, "b": None})
        with pytest.raises(TypeError, match="results must be a mapping or sequence"):
            plot_sae_comparison(3)


class TestSaveFigure:
    def test_png(self, converging, tmp_path):
        path = save_figure(plot_sae(converging), tmp_path / "new" / "dir" / "fig6.png")
        assert path == tmp_path / "new" / "dir" / "fig6.png"
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC)
        assert imread(path).shape[:2] == (4 * 150, 7 * 150)  # (7, 4) inches at 150 dpi

    def test_svg_is_reproducible(self, converging, tmp_path):
        # the same figure drawn twice gives the same file: no date, fixed element ids
        first = save_figure(plot_outputs(converging), str(tmp_path / "fig5.svg")).read_bytes()
        assert b"<svg" in first[:500]
        second = save_figure(plot_outputs(converging), tmp_path / "again.SVG").read_bytes()
        assert first == second

    def test_dpi(self, converging, tmp_path):
        path = save_figure(plot_sae(converging), tmp_path / "small.png", dpi=50)
        assert imread(path).shape[:2] == (200, 350)

    @pytest.mark.parametrize("name", ["fig.pdf", "fig", "fig.png.txt"])
    def test_unknown_suffix(self, converging, tmp_path, name):
        with pytest.raises(ValueError, match=r"path must end in \.png or \.svg"):
            save_figure(plot_sae(converging), tmp_path / name)
        assert not (tmp_path / name).exists()

    @pytest.mark.parametrize("dpi", [0, -10, float("nan")])
    def test_bad_dpi(self, converging, tmp_path, dpi):
        with pytest.raises(ValueError, match="dpi must be a positive number"):
            save_figure(plot_sae(converging), tmp_path / "x.png", dpi=dpi)

    def test_rejects_a_non_figure(self, tmp_path):
        with pytest.raises(TypeError, match="fig must be a matplotlib Figure"):
            save_figure(Figure().subplots(), tmp_path / "x.png")

    def test_figure_stays_usable(self, converging, tmp_path):
        fig = plot_sae(converging)
        save_figure(fig, tmp_path / "a.png")
        plot_sae(converging, ax=fig.axes[0])  # draw more after saving
        assert len(fig.axes[0].get_lines()) == 2


class TestOneDraw:
    """Issue 10 (the user's wait): a PNG is rendered once, log labels without mathtext."""

    def test_png_has_the_pixels_of_savefig(self, diverged, tmp_path):
        # the reference is matplotlib's own savefig (layout pass, then a second draw)
        ours = save_figure(plot_outputs(diverged, show_inner=True), tmp_path / "a.png")
        plot_outputs(diverged, show_inner=True).savefig(tmp_path / "b.png", dpi=plotting.DPI)
        assert np.array_equal(imread(ours), imread(tmp_path / "b.png"))

    def test_png_draws_once_and_leaves_the_figure_as_it_was(self, converging, tmp_path):
        fig = plot_sae(converging)
        fig.set_layout_engine("constrained")  # a layout engine (the library's own use none)
        canvas, dpi = fig.canvas, fig.dpi
        draws = []
        fig.canvas.mpl_connect("draw_event", draws.append)  # one event per full draw
        save_figure(fig, tmp_path / "once.png")
        assert len(draws) == 1  # Figure.savefig draws a constrained figure twice
        fig.savefig(tmp_path / "twice.png")
        assert len(draws) == 3  # (the reference: savefig's layout pass, then its draw)
        assert fig.canvas is canvas and fig.dpi == dpi

    @pytest.mark.parametrize(
        ("label", "plain"),
        [
            # matplotlib's LogFormatterSciNotation output (ticker.py), and the plain form
            (r"$\mathdefault{10^{29}}$", "10²⁹"),
            (r"$\mathdefault{2\times10^{-3}}$", "2×10⁻³"),
            (r"$\mathdefault{-10^{4}}$", "−10⁴"),
            (r"$\mathdefault{0}$", "0"),
            (r"$\mathdefault{10}$", "10"),
            ("", ""),
            ("300", "300"),
        ],
    )
    def test_log_labels_without_mathtext(self, label, plain):
        assert plotting._unmath(label) == plain

    def test_log_axes_read_as_before(self, diverged, tmp_path):
        fig = plot_sae(diverged, log=True)
        save_figure(fig, tmp_path / "log.png")
        labels = [t.get_text() for t in fig.axes[0].get_yticklabels() if t.get_text()]
        # SAE of `diverged` spans decades: every major label is a power of ten, no mathtext
        assert labels and all(re.fullmatch("10[⁰¹²³⁴⁵⁶⁷⁸⁹⁻]+", t) for t in labels), labels


class TestFixedLayout:
    """Issue 10: the run's figures place their axes once (no layout engine), text inside."""

    @staticmethod
    def _texts_inside(fig) -> None:
        fig.dpi = plotting.DPI  # as save_figure renders it
        renderer = FigureCanvasAgg(fig).get_renderer()
        fig.draw(renderer)
        # the box of everything drawn (labels, titles, tick labels, legends), inches, lies
        # within the figure (a hundredth of an inch of rounding)
        box = fig.get_tightbbox(renderer)
        w, h = fig.get_size_inches()
        assert box.x0 >= -0.01 and box.y0 >= -0.01, box
        assert box.x1 <= w + 0.01 and box.y1 <= h + 0.01, (box, w, h)

    def test_outputs_with_inner_panel(self, diverged):
        fig = plot_outputs(diverged, show_inner=True, title="a long title " * 8)
        assert fig.get_layout_engine() is None
        self._texts_inside(fig)

    @pytest.mark.parametrize("log", [False, True])
    def test_sae_and_comparison(self, converging, diverged, log):
        fig = plot_sae(converging, log=log, title="two\nlines")
        assert fig.get_layout_engine() is None
        self._texts_inside(fig)
        self._texts_inside(plot_sae_comparison([converging, diverged]))

    def test_markers_about_a_pixel_apart_on_a_long_run(self, tmp_path):
        # 2000 batches: the line joins all of them, markers about a pixel apart along it
        y0 = np.full((2000, 3), 90.0)
        fig = plot_sae(_synthetic("long", y0, None))
        (line,) = _data_lines(fig.axes[0])
        assert line.get_xdata().size == 2000
        assert line.get_markevery() == plotting.MARKER_SPACING
        save_figure(fig, tmp_path / "long.png")  # draws
        (line,) = _data_lines(plot_sae(_synthetic("short", y0[:1000], None)).axes[0])
        assert line.get_markevery() is None  # up to MAX_MARKERS batches: a marker each


def test_pyplot_is_never_imported(tmp_path):
    """Plotting leaves an interactive session alone: no pyplot, no backend switch."""
    code = f"""
import sys, numpy as np
from cascade_ilc.plotting import plot_sae, plot_outputs, save_figure
from cascade_ilc.simulation import SimulationResult
z = np.zeros((3, 11))
zz = np.zeros((2, 3, 11))
r = SimulationResult(label="r", reference=np.ones(11), y=zz, u=z, d=zz)
save_figure(plot_sae(r), {str(tmp_path / "a.png")!r})
save_figure(plot_outputs(r, show_inner=True), {str(tmp_path / "b.svg")!r})
assert "matplotlib.pyplot" not in sys.modules, "pyplot was imported"
"""
    run = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, check=False
    )
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "a.png").read_bytes().startswith(PNG_MAGIC)


def test_plot_functions_cite_the_paper_figure():
    # the numpydoc sections are checked in tests/test_docstrings.py; this is the style
    # guide's rule that a plot of the paper's illustration names the figure it redraws
    plots = [n for n in plotting.__all__ if n.startswith("plot_")]
    assert plots
    for name in plots:
        assert "Fig." in inspect.getdoc(getattr(plotting, name)), name


# --- analysis figures (issue 4) ------------------------------------------------------


@pytest.fixture(scope="module")
def analysed():
    from cascade_ilc.analysis import analyze
    from cascade_ilc.scenarios import paper_scenario

    sc = paper_scenario()
    design = design_cascade(sc.model, 5, 2, 1.0, 10.0, 100.0)
    ref = sc.reference[: T + 1]
    return analyze(design, sc.plant, ref, batches=K), sc, design, ref


class TestAnalysisFigures:
    def test_poles(self, analysed, tmp_path):
        a = analysed[0]
        fig = plotting.plot_poles(a)
        left, right = fig.axes[:2]
        xs = np.concatenate([c.get_offsets()[:, 0] for c in left.collections])
        assert np.allclose(np.sort(xs), np.sort(a.time.poles.real))
        assert "spectral radius" in right.get_title()
        assert save_figure(fig, tmp_path / "p.png").read_bytes()[:8] == PNG_MAGIC
        with pytest.raises(TypeError, match="analysis must be"):
            plotting.plot_poles("x")

    def test_learning_gain(self, analysed):
        a = analysed[0]
        fig = plotting.plot_learning_gain({"S2": a.frequency, "again": a.frequency})
        lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label() in ("S2", "again")]
        assert len(lines) == 2
        assert np.allclose(lines[0].get_ydata(), a.frequency.magnitude)
        with pytest.raises(PlottingError, match="at least one"):
            plotting.plot_learning_gain({})
        with pytest.raises(TypeError, match="LearningGain"):
            plotting.plot_learning_gain({"x": 1})

    def test_sae_prediction_against_a_run(self, analysed, converging):
        a = analysed[0]
        fig = plotting.plot_sae_prediction(a, converging)
        ax = fig.axes[0]
        pred = ax.get_lines()[0]
        assert np.allclose(pred.get_ydata(), a.batch.predicted_sae)
        assert any(ln.get_label() == converging.label for ln in ax.get_lines())

    def test_tuning_map(self, analysed, tmp_path):
        from cascade_ilc.analysis import tuning_map
        from cascade_ilc.design import Weights

        _, sc, _, ref = analysed
        tm = tuning_map(sc.model, sc.plant, ref, weights=Weights(5, 2, 1.0, 10.0, 100.0),
                        x=("N", [3, 5]), y=("M", [1, 4]), batches=2)  # fmt: skip
        fig = plotting.plot_tuning_map(tm)
        assert len([ax for ax in fig.axes if ax.get_title()]) >= 4
        assert fig.axes[0].get_xlabel() == "N" and fig.axes[0].get_ylabel() == "M"
        save_figure(fig, tmp_path / "t.svg")
        with pytest.raises(TypeError, match="TuningMap"):
            plotting.plot_tuning_map(None)


class TestAnalysisFiguresFixedLayout:
    """Issue 10: the analysis figures too place their axes once, nothing overlapping."""

    @staticmethod
    def _apart(fig) -> None:
        """Every text inside the figure; no axes (with its labels) over another or the title."""
        TestFixedLayout._texts_inside(fig)
        assert fig.get_layout_engine() is None
        renderer = fig.canvas.get_renderer()
        boxes = [ax.get_tightbbox(renderer) for ax in fig.axes]  # colour bars included
        if fig._suptitle is not None:
            boxes.append(fig._suptitle.get_window_extent(renderer))
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                # overlap of the two boxes, pixels: at most one of rounding
                dx = min(a.x1, b.x1) - max(a.x0, b.x0)
                dy = min(a.y1, b.y1) - max(a.y0, b.y0)
                assert dx <= 1 or dy <= 1, (a, b)

    def test_poles(self, analysed):
        title = "a title that runs on " * 8  # wraps: two lines of the figure's title
        self._apart(plotting.plot_poles(analysed[0], title=title))

    def test_learning_gain_and_prediction(self, analysed, converging):
        a = analysed[0]
        self._apart(plotting.plot_learning_gain({"S2": a.frequency}, title="two\nlines"))
        self._apart(plotting.plot_sae_prediction(a, converging))

    def test_tuning_map(self, analysed):
        from cascade_ilc.analysis import tuning_map
        from cascade_ilc.design import Weights

        _, sc, _, ref = analysed
        tm = tuning_map(sc.model, sc.plant, ref, weights=Weights(5, 2, 1.0, 10.0, 100.0),
                        x=("N", [3, 5]), y=("gamma", [1e-4, 100.0, 1e5]), batches=2)  # fmt: skip
        fig = plotting.plot_tuning_map(tm, title="a map")
        self._apart(fig)
        # the four panels and a colour bar beside each panel of numbers that has some
        assert len(fig.axes) >= 4 + 2 and fig.axes[-1].get_label() == "<colorbar>"
