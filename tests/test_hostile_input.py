"""Hostile input, generated: mutated scenario files, damaged stores, misleading output.

Issue 14: every malformed file gives exit status 2 with one message line and no
traceback, and never shows a byte of a file it was pointed at; every damaged or edited
learning store either gives a StoreError or resumes to the numbers an intact store gives,
and a store that ``check()`` rejects is never resumed. The single bad inputs are rows of
docs/bad_input.md (tests/test_bad_input.py); here they are drawn at random.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cascade_ilc import LearningStore, StoreError, resume_campaign, run_campaign
from cascade_ilc._progress import Progress
from cascade_ilc.cli import main
from cascade_ilc.scenarios import load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ["paper.toml", "reactor.toml", "three_stage.toml"]
#: What the secret file holds; no byte sequence of it may reach the output.
SECRET = "root:$6$Zq0pSECRETxyz:hunterTwo:::"
FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)


@contextlib.contextmanager
def bounded(seconds: int = 60):
    """Fail, rather than hang, if the body takes more than ``seconds`` (a FIFO read...)."""

    def stop(*_):
        raise AssertionError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def cli(*argv: str) -> tuple[int, str, str]:
    """``main(argv)`` in this process: status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), bounded():
        status = main(list(argv))
    return status, out.getvalue(), err.getvalue()


# -- mutated scenario files -------------------------------------------------------------


def _number_spans(text: str) -> list[tuple[int, int]]:
    """Where the numbers of ``key = value`` lines are (not in strings or comments)."""
    spans, pos = [], 0
    for line in text.splitlines(keepends=True):
        code = line.split("#", 1)[0]
        if '"' not in code and "=" in code:
            start = code.index("=") + 1
            for m in re.finditer(r"(?<![\w.])-?\d[\d.eE+-]*", code[start:]):
                spans.append((pos + start + m.start(), pos + start + m.end()))
        pos += len(line)
    return spans


BAD_NUMBERS = st.sampled_from(
    ["1" + "0" * 400, "-" + "9" * 330, "nan", "inf", "-inf", '"12"', "true"]
    + ["[" * n + "1" + "]" * n for n in (3, 40, 3000)]
    + ["{ x = 1 }"]
)

#: A name with a `$` (mathtext) and a control character (refused).
BAD_NAMES = st.builds(
    lambda a, c, b: f'"{a}${c}{b}"',
    st.text("ab $", max_size=5),
    st.sampled_from(["\\u0001", "\\u001b", "\\n", "\\u007f", "\\t"]),
    st.text("xy$", max_size=5),
)


def _secret_file(folder: Path, kind: str) -> str:
    """A data file the scenario must refuse, of one dtype or holding the secret."""
    name = f"data_{kind}.npy" if kind not in ("csv", "txt") else f"data.{kind}"
    path = folder / name
    arrays = {
        "complex": np.ones(201) * 1j,
        "bool": np.ones(201, dtype=bool),
        "str": np.array([SECRET] * 3),
        "bytes": np.array([SECRET.encode()] * 3),
        "object": np.array([SECRET, 1], dtype=object),
        "datetime": np.array(["2026-01-01"] * 201, dtype="datetime64[D]"),
        "record": np.zeros(201, dtype=[("secret", "f8")]),
    }
    if kind in arrays:
        np.save(path, arrays[kind], allow_pickle=True)
    elif kind == "npy-text":
        path.write_text(SECRET)
    else:
        path.write_text(f"1,2\n{SECRET}\n")
    return name


DATA_KINDS = st.sampled_from(
    ["complex", "bool", "str", "bytes", "object", "datetime", "record", "npy-text", "csv", "txt"]
)


@st.composite
def mutations(draw):
    example = draw(st.sampled_from(EXAMPLES))
    text = (ROOT / "examples" / example).read_text(encoding="utf-8")
    kind = draw(st.sampled_from(["number", "name", "data"]))
    if kind == "number":
        spans = _number_spans(text)
        a, b = spans[draw(st.integers(0, len(spans) - 1))]
        return example, text[:a] + draw(BAD_NUMBERS) + text[b:], None
    if kind == "name":
        names = [m.span(1) for m in re.finditer(r'^name = ("[^"\n]*")', text, flags=re.M)]
        a, b = names[draw(st.integers(0, len(names) - 1))]
        return example, text[:a] + draw(BAD_NAMES) + text[b:], None
    data = draw(DATA_KINDS)
    text = re.sub(r'^file = ".*"$', "", text, flags=re.M)  # three_stage's own file
    return example, text.replace("[disturbance.d0]", "[disturbance.d0]\nfile = '{file}'"), data


@FUZZ
@given(mutations())
def test_mutated_scenario_files_give_one_clean_message(tmp_path_factory, mutation):
    example, text, data = mutation
    folder = tmp_path_factory.mktemp("mutated")
    shutil.copy(ROOT / "examples" / "three_stage_nozzle.csv", folder)
    if data is not None:
        text = text.replace("{file}", _secret_file(folder, data))
    path = folder / example
    path.write_text(text, encoding="utf-8")
    status, out, err = cli("run", str(path), "--out", str(folder / "out"), "--batches", "1")
    assert status == 2, (out, err)
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("cascade-ilc: error: "), err
    assert "Traceback" not in err
    for piece in re.findall(r"[A-Za-z0-9]{5,}", SECRET):  # no part of the file's content
        assert piece not in err, err


def test_a_hostile_file_in_a_real_process(tmp_path):
    # One subprocess: the exit status, stderr and no traceback as a shell sees them.
    text = (ROOT / "examples" / "paper.toml").read_text(encoding="utf-8")
    (tmp_path / "secret.csv").write_text(SECRET + "\n")
    text = text.replace("[disturbance.d0]", "[disturbance.d0]\nfile = 'secret.csv'")
    (tmp_path / "s.toml").write_text(text)
    proc = subprocess.run(
        [sys.executable, "-m", "cascade_ilc.cli", "run", "s.toml", "--out", "out"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "SECRET" not in proc.stderr and "secret.csv: line 1, column 1" in proc.stderr


def test_names_with_dollars_are_text(tmp_path):
    # A `$` in a scenario or stage name is drawn as text (an unbalanced one used to raise
    # after the whole run); a constrained scenario's `run` carries analyze's caveat.
    text = (ROOT / "examples" / "paper.toml").read_text(encoding="utf-8")
    text = text.replace('name = "paper"', 'name = "A costs $5, B $6 and $"')
    text = text.replace('name = "cavity pressure (42)"', 'name = "cavity $ pressure"')
    text = text.replace("T = 200", "T = 40")
    reference = "[reference]\ninitial = 1.0\nsteps = [{ at = 20, value = 2.0 }]\n\n"
    text = re.sub(r"^\[reference\]\n(?:[^\[\n].*\n|\n)*", reference, text, flags=re.M)
    text += "\n[constraints]\nu = { lower = -50, upper = 50 }\n"
    (tmp_path / "s.toml").write_text(text)
    status, out, err = cli("run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
                           "--batches", "2")  # fmt: skip
    assert status == 0, err
    assert "note: the analysis is of the linear, unconstrained law" in out
    assert (tmp_path / "o" / "sae_comparison.png").stat().st_size > 0


def test_out_is_checked_before_any_run(tmp_path, monkeypatch, capsys):
    # /proc exists and refuses new files even to root: refused before the scenario runs.
    import cascade_ilc.cli as cli_module

    def never(*a, **k):
        raise AssertionError("ran before checking --out")

    monkeypatch.setattr(cli_module, "run_scenario", never)
    assert main(["run", str(ROOT / "examples" / "paper.toml"), "--out", "/proc"]) == 2
    assert "cannot write to --out /proc" in capsys.readouterr().err


def test_empty_store_name_is_a_file_name(capsys):
    with pytest.raises(SystemExit):
        main(["resume", "--store", ""])
    assert "expected a store file name, got an empty path" in capsys.readouterr().err


def test_data_file_of_numbers_is_read_as_before(tmp_path):
    # The hand-written reader gives what numpy.loadtxt gave: rows per batch, or one row.
    rows = np.arange(12.0).reshape(3, 4)
    text = "# a comment\n" + "\n".join(",".join(f"{x:g}" for x in r) for r in rows) + "\n\n"
    (tmp_path / "d.csv").write_text(text)
    from cascade_ilc.scenarios import _data_file

    assert np.array_equal(_data_file(tmp_path / "d.csv"), rows)
    (tmp_path / "d.txt").write_text("1 2\t3\n")
    assert np.array_equal(_data_file(tmp_path / "d.txt"), [1.0, 2.0, 3.0])
    np.save(tmp_path / "d.npy", rows.astype(np.int32))
    assert np.array_equal(_data_file(tmp_path / "d.npy"), rows)


# -- damaged and edited stores ------------------------------------------------------------


def _scenario():
    d = tomllib.loads((ROOT / "examples" / "paper.toml").read_text(encoding="utf-8"))
    return scenario_from_dict({**d, "T": 10, "reference": {"initial": 1.0}})


def _numbers(store: Path) -> dict:
    """What a resumed campaign computed: every entry's batches 3 and 4 and its memory."""
    with LearningStore(store, readonly=True) as s:
        out = {}
        for name in s.names:
            h = s.history(name)
            out[name] = (h.sae[-2:].tolist(), h.digest[-2:], h.k[-2:].tolist())
        return out


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A real store of 2 batches, and the numbers an intact one resumes to (4 batches)."""
    folder = tmp_path_factory.mktemp("campaign")
    store = folder / "intact.db"
    run_campaign(_scenario(), store, 2)
    done = folder / "done.db"
    shutil.copy(store, done)
    resume_campaign(done, batches=4)
    return store, _numbers(done)


SQL_EDITS = st.one_of(
    st.builds("UPDATE controller SET batches = batches + {}".format, st.integers(-2, 5)),
    st.builds("DELETE FROM history WHERE k = {}".format, st.integers(1, 2)),
    st.builds("UPDATE history SET sae = {} WHERE k = 1".format, st.floats(-1e9, 1e9)),
    st.builds("UPDATE history SET digest = '{}' WHERE k = 2".format, st.text("0af", max_size=8)),
    st.builds("UPDATE controller SET y = randomblob({})".format, st.integers(0, 600)),
    st.builds("UPDATE controller SET digest = '{}'".format, st.text("0af", max_size=8)),
    st.builds("UPDATE meta SET value = '{}'".format, st.text('[]{}"1,:a', max_size=12)),
    st.builds("UPDATE controller SET {} = NULL".format, st.sampled_from(["yr0", "stopped"])),
    st.builds("UPDATE controller SET {} = 'x'".format, st.sampled_from(["T", "N", "first"])),
    st.builds(
        "UPDATE meta SET value = replace(value, '{}', '{}')".format,
        st.sampled_from(["-1.607", "0.05", "2.0", "5.0"]),
        st.sampled_from(["-1.6", "9"]),
    ),
    st.sampled_from(
        [
            "CREATE TRIGGER t AFTER INSERT ON history BEGIN UPDATE history SET sae = 0; END",
            "CREATE VIEW v AS SELECT * FROM history",
            "CREATE INDEX i ON history (sae)",
            "CREATE TABLE extra (x)",
            "DROP TABLE events",
            "ALTER TABLE history ADD COLUMN note TEXT",
            "INSERT INTO events (name, k, kind, detail) VALUES ('solution1', 1, 'note', '{}')",
            'UPDATE controller SET stopped = \'{"k": 2, "reason": "x"}\'',
            "DELETE FROM meta WHERE key = 'campaign_sha256'",
            "PRAGMA user_version = 1",
            "PRAGMA application_id = 7",
        ]
    ),
)

BYTE_FLIPS = st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
                      min_size=1, max_size=4)  # fmt: skip


def _resume_or_refuse(path: Path, intact: dict) -> None:
    """A damaged store: a StoreError, or the intact store's numbers; never anything else."""
    try:
        with LearningStore(path, readonly=True) as s:
            s.check()
        rejected = None
    except StoreError as exc:
        rejected = exc
    try:
        with bounded():
            resume_campaign(path, batches=4)
    except StoreError as exc:
        assert str(exc).startswith(f"{path}: "), exc  # names the file it refuses
        return
    assert rejected is None, f"resumed a store check() rejects: {rejected}"
    assert _numbers(path) == intact


@pytest.mark.parametrize(
    ("edit", "refused"),
    [
        ("UPDATE controller SET batches = batches + 0", None),  # a no-op: resumes intact
        ("INSERT INTO events (name, k, kind, detail) VALUES ('solution1', 1, 'note', '{}')", None),
        ("DELETE FROM history WHERE k = 2", r"'solution1' history holds 1 batches \(1..1\)"),
        ("UPDATE controller SET y = randomblob(8)", r"the store is damaged"),
    ],
)
def test_the_fuzzed_check_both_resumes_and_refuses(campaign, tmp_path, edit, refused):
    # The fuzz tests below accept a refusal or an intact resume: here one edit of each
    # kind, so that a store refusing everything, or nothing, fails.
    store, intact = campaign
    path = tmp_path / "s.db"
    shutil.copy(store, path)
    with sqlite3.connect(path) as con:
        con.executescript(edit)
    con.close()
    if refused is None:
        resume_campaign(path, batches=4)
        assert _numbers(path) == intact
    else:
        with pytest.raises(StoreError, match=refused):
            resume_campaign(path, batches=4)


@FUZZ
@given(edit=SQL_EDITS)
def test_edited_store_is_refused_or_resumes_intact(campaign, tmp_path_factory, edit):
    store, intact = campaign
    path = tmp_path_factory.mktemp("edit") / "s.db"
    shutil.copy(store, path)
    con = sqlite3.connect(path)
    try:
        con.executescript(edit)
        con.commit()
    except sqlite3.Error:
        return  # SQLite itself refused the edit
    finally:
        con.close()
    _resume_or_refuse(path, intact)


@FUZZ
@given(flips=BYTE_FLIPS)
def test_byte_flips_are_refused_or_resume_intact(campaign, tmp_path_factory, flips):
    store, intact = campaign
    path = tmp_path_factory.mktemp("flip") / "s.db"
    data = bytearray(store.read_bytes())
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    path.write_bytes(bytes(data))
    _resume_or_refuse(path, intact)


def test_a_renamed_stage_continues_the_campaign(tmp_path):
    # Display names are labels: neither the design's fingerprint (unchanged by this
    # issue) nor the campaign's process check depends on them.
    store = tmp_path / "s.db"
    run_campaign(_scenario(), store, 1)
    d = _scenario().to_dict()
    d["plant"]["stages"][0]["name"] = "renamed"
    d["model"]["stages"][1]["name"] = "renamed too"
    assert run_campaign(scenario_from_dict(d), store, 2).completed == {
        "solution1": 2,
        "solution2": 2,
    }


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes read-only files")
def test_read_only_store(tmp_path):
    store = tmp_path / "s.db"
    run_campaign(_scenario(), store, 1)
    store.chmod(0o444)
    try:
        assert resume_campaign(store).ran == 0  # nothing to run: it works
        with pytest.raises(StoreError, match="attempt to write a readonly database"):
            resume_campaign(store, batches=2)
    finally:
        store.chmod(0o644)


# -- progress ---------------------------------------------------------------------------


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_lines_without_a_terminal():
    stream = io.StringIO()
    with Progress(4, "campaign", stream=stream, interval=0.0) as bar:
        for sae in (10.0, 5.0, float("inf"), 2.5):
            bar.update(sae=sae)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("campaign: batch 1/4 (25%), SAE 10, ")
    assert "batch/s, about" in lines[0] and lines[0].endswith(" left")
    assert "SAE diverged" in lines[2]
    assert lines[-1].startswith("campaign: batch 4/4 (100%), SAE 2.5")


def test_progress_bar_on_a_terminal():
    stream = _Terminal()
    with Progress(3, "analyze", unit="step", stream=stream) as bar:
        bar.update()
    assert "analyze" in stream.getvalue() and "/3" in stream.getvalue()
    quiet = io.StringIO()
    with Progress(3, "x", stream=quiet, enabled=False, interval=0.0) as bar:
        bar.update()
    assert quiet.getvalue() == ""


def test_campaign_prints_progress_lines(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("cascade_ilc._progress.INTERVAL", 0.0)
    run_campaign(_scenario(), tmp_path / "s.db", 2, progress=True)
    err = capsys.readouterr().err
    assert re.search(r"campaign: batch 2/2 \(100%\), SAE [\d.e+]+, [\d.e+]+ batch/s", err), err


def test_hostile_files_load_scenario_directly(tmp_path):
    # The library call behind the CLI: the same ScenarioError (exit 2 above).
    with pytest.raises(Exception) as info:
        load_scenario("/dev/urandom")
    assert "must be a regular file" in str(info.value)
