"""The shape of the library's code: no function or method over 80 lines of code.

The style guide (``/work/shared/design/style.md``, "no function over ~80 lines") as a
test. A function's length counts its code lines only: its docstring, blank lines and
lines holding nothing but a comment are left out; a nested function counts towards the
function around it. A function may be longer if it says why in a comment
``# long: <reason>`` inside it (a reason of at least a few words).
"""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

SRC = Path(__file__).resolve().parent.parent / "src" / "cascade_ilc"

#: Most code lines a function may have without a ``# long:`` reason.
MAX_LINES = 80

_SKIP = {
    tokenize.COMMENT,
    tokenize.NL,
    tokenize.NEWLINE,
    tokenize.INDENT,
    tokenize.DEDENT,
    tokenize.ENDMARKER,
}


def code_lines(text: str) -> set[int]:
    """The numbers of the lines of ``text`` that hold a token other than a comment."""
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type not in _SKIP:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines


def _docstring_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> set[int]:
    first = node.body[0]
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        return set(range(first.lineno, first.end_lineno + 1))
    return set()


def functions(text: str) -> list[tuple[str, int, bool]]:
    """``(qualified name, code lines, has a "# long:" reason)`` of every function in ``text``."""
    tree = ast.parse(text)
    code = code_lines(text)
    source = text.splitlines()
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                start = min([child.lineno] + [d.lineno for d in child.decorator_list])
                span = set(range(start, child.end_lineno + 1)) - _docstring_lines(child)
                reason = any(
                    len(line.split("# long:", 1)[1].split()) >= 3
                    for line in source[start - 1 : child.end_lineno]
                    if "# long:" in line
                )
                found.append((prefix + child.name, len(span & code), reason))
                visit(child, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def test_counting_on_a_hand_made_function():
    # 1 def line + 3 statements = 4 code lines; the docstring (3 lines), the blank line
    # and the comment line are not counted
    text = 'def f(x):\n    """Doc.\n\n    More."""\n\n    # a comment\n    a = 1\n'
    text += "    b = (a +\n         x)\n"  # one statement on two lines: 2 code lines
    assert functions(text) == [("f", 4, False)]
    assert functions(text.replace("# a comment", "# long: a reason in words"))[0][2]
    assert not functions(text.replace("# a comment", "# long: x"))[0][2]  # no reason


def test_nested_and_methods_are_named():
    text = "class A:\n    def m(self):\n        def inner():\n            pass\n"
    assert [name for name, _, _ in functions(text)] == ["A.m", "A.m.inner"]


def _too_long() -> list[str]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        for name, n, reason in functions(path.read_text(encoding="utf-8")):
            if n > MAX_LINES and not reason:
                out.append(f"{rel}:{name} has {n} code lines (at most {MAX_LINES})")
    return out


def test_no_function_over_the_limit():
    assert _too_long() == []
