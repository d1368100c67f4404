"""docs/api.md against the library: every call it names exists, every public name is in it."""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest

import cascade_ilc
from cascade_ilc import cli

API = Path(__file__).resolve().parents[1] / "docs" / "api.md"
TEXT = API.read_text(encoding="utf-8")
#: The section of old names is left out of the checks: those names are gone on purpose.
TEXT = TEXT[: TEXT.index("## Renamed")]
#: Every span in backticks, and the dotted name a span starts with (``cascade_ilc.x.y(`` or
#: ``simulate(``): the names api.md tells the user to call or read.
SPANS = [" ".join(s.split()) for s in re.findall(r"`([^`]+)`", TEXT)]  # may break a line
DOTTED = re.compile(r"^([A-Za-z_][\w]*(?:\.[A-Za-z_]\w*)*)(\(|$)")
CALL = re.compile(r"(?<![\w.])([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)\(")


def _resolve(dotted: str):
    """The object ``dotted`` names, from ``cascade_ilc`` (its names, then its modules)."""
    parts = dotted.removeprefix("cascade_ilc.").split(".")
    for split in range(len(parts), -1, -1):  # the longest importable module prefix first
        try:
            obj = importlib.import_module(".".join(["cascade_ilc", *parts[:split]]))
        except ImportError:
            continue
        try:
            for part in parts[split:]:
                obj = getattr(obj, part)
        except AttributeError:
            continue
        return obj
    raise LookupError(dotted)


def _calls() -> list[str]:
    """The dotted names api.md calls (``name(``) or names as ``cascade_ilc.x``."""
    out = []
    for span in SPANS:
        out += CALL.findall(span)  # every call in the span, nested ones too
        m = DOTTED.match(span)
        if m and span.startswith("cascade_ilc."):
            out.append(m.group(1))
    return out


def test_the_document_names_calls():
    # the extraction itself: a few calls api.md must name (else the checks below check nothing)
    calls = set(_calls())
    assert {"simulate", "analyze", "cascade_ilc.plotting.plot_outputs", "BatchController.step"} <= (
        calls
    )
    assert len(calls) > 60


@pytest.mark.parametrize("dotted", sorted(set(_calls())))
def test_every_named_call_exists(dotted):
    obj = _resolve(dotted)
    assert obj is not None and not isinstance(obj, str | int | float), dotted


def test_every_public_name_is_named():
    # every name of cascade_ilc.__all__ (functions, classes, errors) appears in backticks,
    # alone or as a call
    named = {word for span in SPANS for word in re.findall(r"\w+", span)}
    missing = sorted(set(cascade_ilc.__all__) - named - {"__version__"})
    assert not missing, f"docs/api.md does not name {missing}"


def test_functions_are_named_as_calls():
    # a public function is shown with its arguments (``name(...)``), not only by its name
    shown = {d.split(".")[-1] for d in _calls()}
    functions = [n for n in cascade_ilc.__all__ if callable(getattr(cascade_ilc, n))]
    functions = [n for n in functions if not isinstance(getattr(cascade_ilc, n), type)]
    missing = sorted(set(functions) - shown)
    assert not missing, f"docs/api.md does not show how to call {missing}"


def _field_rows() -> dict[str, list[str]]:
    """The rows of the table of result types: type name -> the fields listed."""
    section = TEXT[TEXT.index("## The result types and their fields") :]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"^\| `(\w+)` \| (.+) \|$", line)
        if m:
            rows[m.group(1)] = re.findall(r"`(\w+)`", m.group(2))
    return rows


def test_result_fields_are_complete():
    rows = _field_rows()
    assert {"SimulationResult", "EnsembleResult", "Analysis", "Verdict"} <= set(rows)
    for name, fields in rows.items():
        cls = getattr(cascade_ilc, name)
        assert fields == [f.name for f in dataclasses.fields(cls)], name


def test_every_cli_command_is_listed():
    parser = cli._parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    listed = set(re.findall(r"`cascade-ilc ([\w-]+)`", TEXT))
    assert listed == set(sub.choices)
