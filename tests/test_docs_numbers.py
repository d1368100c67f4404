"""The numbers the README and docs quote are the code's (docs/make_numbers.py).

Every marked number must hold the value of ``docs/numbers.json``, and the fast groups
(the paper's 20-batch study and its analysis, its law's blind spots and outer pole, the
store's batch 1 and error bins) are recomputed here; the slow groups are checked by
``python docs/make_numbers.py --check`` (``make numbers``).
"""

import ast
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("make_numbers", ROOT / "docs" / "make_numbers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


numbers = _load()
STORED = json.loads(numbers.JSON.read_text(encoding="utf-8"))


class TestMarkers:
    def test_every_marker_holds_the_stored_value(self):
        quoted = numbers.quoted()
        assert quoted, "no marked number in README.md or docs/*.md"
        unknown = sorted(set(quoted) - set(STORED))
        assert not unknown, f"markers with no entry in docs/numbers.json: {unknown}"
        stale = {k: v for k, v in quoted.items() if v != {STORED[k]}}
        assert not stale, f"quoted numbers differ from docs/numbers.json: {stale}"

    def test_every_stored_number_is_quoted(self):
        # a key nobody quotes is a number that drifted out of the text
        assert sorted(set(STORED) - set(numbers.quoted())) == []

    def test_fill_rewrites_a_stale_value(self):
        # the marker syntax the script fills: a changed value is written back
        text = "SAE <!-- number:paper.s2_sae1 -->1<!-- /number --> in batch 1"
        assert numbers.fill(text, {"paper.s2_sae1": "15255"}) == (
            "SAE <!-- number:paper.s2_sae1 -->15255<!-- /number --> in batch 1"
        )
        with pytest.raises(KeyError):
            numbers.fill(text, {})

    def test_the_groups_cover_the_stored_keys(self):
        prefixes = {k.split(".", 1)[0] for k in STORED}
        assert prefixes == set(numbers.GROUPS)


class TestWrite:
    @pytest.fixture
    def tmp_docs(self, tmp_path, monkeypatch):
        doc = tmp_path / "doc.md"
        monkeypatch.setattr(numbers, "ROOT", tmp_path)
        monkeypatch.setattr(numbers, "JSON", tmp_path / "numbers.json")
        monkeypatch.setattr(numbers, "documents", lambda: [doc])
        return doc

    def test_write_fills_and_stores(self, tmp_docs):
        tmp_docs.write_text("a <!-- number:g.x -->1<!-- /number --> b", encoding="utf-8")
        numbers.write({"g.x": "2"})
        assert tmp_docs.read_text(encoding="utf-8") == "a <!-- number:g.x -->2<!-- /number --> b"
        assert json.loads(numbers.JSON.read_text(encoding="utf-8")) == {"g.x": "2"}

    def test_an_unknown_key_writes_nothing(self, tmp_docs):
        # a marker no group computes: KeyError before numbers.json or any document changes
        text = "<!-- number:g.x -->1<!-- /number --> <!-- number:g.y -->1<!-- /number -->"
        tmp_docs.write_text(text, encoding="utf-8")
        with pytest.raises(KeyError):
            numbers.write({"g.x": "2"})
        assert tmp_docs.read_text(encoding="utf-8") == text
        assert not numbers.JSON.exists()

    def test_stale(self):
        # hand-made: one changed value, one new key; an equal value is not stale
        assert numbers.stale({"a": "1", "b": "2", "c": "3"}, {"a": "1", "b": "9"}) == {
            "b": ("9", "2"),
            "c": (None, "3"),
        }


def test_every_closed_loop_goes_through_one_helper():
    # the simulation API is being renamed: only _simulate may call it
    tree = ast.parse((ROOT / "docs" / "make_numbers.py").read_text(encoding="utf-8"))
    callers = {
        f.name
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef)
        for c in ast.walk(f)
        if isinstance(c, ast.Call)
        and isinstance(c.func, ast.Name)
        and c.func.id.startswith("simulate")
    }
    assert callers == {"_simulate"}


def test_no_function_over_80_lines():
    tree = ast.parse((ROOT / "docs" / "make_numbers.py").read_text(encoding="utf-8"))
    long = [
        f.name
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef) and f.end_lineno - f.lineno + 1 > 80
    ]
    assert long == []


class TestFormats:
    # hand-worked: 2.778e17 to one digit is 3·10¹⁷; 14405.9 to three is 1.44·10⁴;
    # 9.96 to one digit rounds up into the next decade
    @pytest.mark.parametrize(
        ("x", "digits", "text"),
        [
            (2.778e17, 1, "3·10¹⁷"),
            (14405.85, 3, "1.44·10⁴"),
            (9.96, 1, "1·10¹"),
            (3.2e-5, 2, "3.2·10⁻⁵"),
        ],
    )
    def test_sci(self, x, digits, text):
        assert numbers.sci(x, digits) == text

    def test_rate(self):
        # hand-worked: bounds 1.000049927 ± 6.6e-7 resolve the 7th decimal, so the rate is
        # shown to 8 (one digit past floor(log10(6.6e-7)) = -7); a wide interval to 4
        from types import SimpleNamespace

        v = SimpleNamespace(
            growth_rate=1.000049927, growth_rate_low=1.000049927 - 6.6e-7,
            growth_rate_high=1.000049927 + 6.6e-7,
        )  # fmt: skip
        assert numbers._rate(v) == ("1.00004993", "6.6e-7")
        wide = SimpleNamespace(growth_rate=1.0039, growth_rate_low=1.0028, growth_rate_high=1.005)
        assert numbers._rate(wide) == ("1.0039", "1.1e-3")

    def test_near(self):
        assert numbers.near(3387.6, 50) == "3400"  # 67.75 -> 68 multiples of 50
        assert numbers.near(794.0, 100) == "800"


@pytest.mark.parametrize("name", [n for n, (fast, _) in numbers.GROUPS.items() if fast])
def test_fast_group_is_current(name):
    # recomputed from the code: a change that moves a quoted number fails here
    _, compute = numbers.GROUPS[name]
    fresh = compute()
    assert fresh == {k: v for k, v in STORED.items() if k.startswith(name + ".")}
