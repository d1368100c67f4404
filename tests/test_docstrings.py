"""Every public docstring documents exactly the arguments of its signature (numpydoc).

Walks :mod:`cascade_ilc` and every public module and subpackage below it, at any
depth (as python-control's docstring test does): the names of each ``__all__`` and,
besides, every public function or class a public module defines, so that nothing
public escapes by not being listed. For each public function and class, and for each
public method, property and classmethod defined in such a class, it checks that

(a) there is a docstring;
(b) every parameter of the signature (``self``/``cls`` and ``*args``/``**kwargs``
    aside) is named in a numpydoc ``Parameters`` (or ``Other Parameters``) section;
    ``a, b, c : type`` documents ``a``, ``b`` and ``c``;
(c) nothing named there is absent from the signature.

A class's constructor parameters are documented in the class docstring. For a
dataclass they are its fields with ``init=True``, and may be listed under
``Parameters`` or ``Attributes``; every name under its ``Attributes`` must be a field
or an attribute of the class. Besides, section headers must be numpydoc's, a name
may be documented only once, and a function or method annotated to return something
other than ``None`` needs a ``Returns`` section.

The docstrings are parsed here, with no dependency beyond the standard library.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import pkgutil
import re
from dataclasses import dataclass
from typing import Any

import pytest

import cascade_ilc

#: Every public module of the package, at any depth: no part of the dotted name after
#: ``cascade_ilc`` starts with an underscore (new modules are checked without being listed).
MODULES = (
    "cascade_ilc",
    *(
        m.name
        for m in pkgutil.walk_packages(cascade_ilc.__path__, "cascade_ilc.")
        if not any(part.startswith("_") for part in m.name.split(".")[1:])
    ),
)

#: Section titles of the numpydoc standard (numpydoc.docscrape.NumpyDocString).
KNOWN_SECTIONS = {
    "Parameters",
    "Returns",
    "Yields",
    "Receives",
    "Other Parameters",
    "Raises",
    "Warns",
    "Warnings",
    "See Also",
    "Notes",
    "References",
    "Examples",
    "Attributes",
    "Methods",
}
PARAMETER_SECTIONS = ("Parameters", "Other Parameters")

_UNDERLINE = re.compile(r"^\s*-{3,}\s*$")
_NAME = re.compile(r"\*{0,2}[A-Za-z_]\w*")


# --- the numpydoc parser ------------------------------------------------------------


def parse_sections(doc: str) -> tuple[dict[str, list[str]], list[str]]:
    """Split a docstring into ``{title: body lines}``; also return the problems found.

    A section header is a non-blank line followed by a line of at least three dashes.
    The text before the first header is stored under ``"Summary"``.
    """
    lines = inspect.cleandoc(doc).splitlines()
    sections: dict[str, list[str]] = {"Summary": []}
    problems = []
    current = "Summary"
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.strip() and i + 1 < len(lines) and _UNDERLINE.match(lines[i + 1]):
            current = line.strip()
            if current not in KNOWN_SECTIONS:
                problems.append(f"unknown section header {current!r}")
            if current in sections:
                problems.append(f"section {current!r} appears twice")
            sections[current] = []
            i += 2
            continue
        sections[current].append(line)
        i += 1
    return sections, problems


def parse_names(body: list[str]) -> tuple[list[str], list[str]]:
    """Names documented by a Parameters-like section body, and malformed entry lines.

    Entry lines are the least indented lines of the body: ``name``, ``name : type``
    or ``a, b, c : type`` (numpydoc needs the space before the colon). Leading ``*``
    of ``*args`` are dropped.
    """
    entries = [line for line in body if line.strip()]
    if not entries:
        return [], []
    base = min(len(line) - len(line.lstrip()) for line in entries)
    names, malformed = [], []
    for line in entries:
        if len(line) - len(line.lstrip()) != base:
            continue  # description
        head = line.strip()
        if head.endswith(" :"):
            head = head[:-2]
        head = head.split(" : ", 1)[0]
        parts = [part.strip() for part in head.split(",")]
        if all(_NAME.fullmatch(part) for part in parts):
            names.extend(part.lstrip("*") for part in parts)
        else:
            malformed.append(line.strip())
    return names, malformed


def documented(sections: dict[str, list[str]], titles: tuple[str, ...]) -> tuple[list, list]:
    """Names under the given section titles, and malformed entries."""
    names, malformed = [], []
    for title in titles:
        n, m = parse_names(sections.get(title, []))
        names += n
        malformed += m
    return names, malformed


# --- what is checked ----------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """One public object: its qualified name, kind and the object itself."""

    qualname: str
    kind: str  # "function", "method", "classmethod", "staticmethod", "property", "class"
    obj: Any


def _signature_params(func: Any, *, drop_first: bool) -> list[str]:
    params = list(inspect.signature(func).parameters.values())
    if drop_first:
        params = params[1:]
    skip = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return [p.name for p in params if p.kind not in skip]


def _members(cls: type, prefix: str) -> list[Target]:
    """Public methods, classmethods, staticmethods and properties defined in ``cls``."""
    out = []
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        qualname = f"{prefix}.{name}"
        if isinstance(member, property | functools.cached_property):
            out.append(Target(qualname, "property", member))
        elif isinstance(member, classmethod):
            out.append(Target(qualname, "classmethod", member.__func__))
        elif isinstance(member, staticmethod):
            out.append(Target(qualname, "staticmethod", member.__func__))
        elif inspect.isfunction(member):
            out.append(Target(qualname, "method", member))
    return out


def public_names(module: Any) -> list[str]:
    """The names of ``module.__all__``, then every other public function or class it defines."""
    listed = list(getattr(module, "__all__", []))
    defined = [
        name
        for name, obj in vars(module).items()
        if not name.startswith("_")
        and (inspect.isclass(obj) or inspect.isfunction(obj))
        and obj.__module__ == module.__name__
    ]
    return listed + [name for name in defined if name not in listed]


def collect() -> list[Target]:
    """Every object the test covers, in module order."""
    targets: dict[str, Target] = {}
    for modname in MODULES:
        module = importlib.import_module(modname)
        for name in public_names(module):
            obj = getattr(module, name)
            if not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue  # a constant such as scenarios.SOLUTIONS
            qualname = f"{obj.__module__}.{obj.__qualname__}"
            if inspect.isclass(obj):
                targets.setdefault(qualname, Target(qualname, "class", obj))
                for member in _members(obj, qualname):
                    targets.setdefault(member.qualname, member)
            else:
                targets.setdefault(qualname, Target(qualname, "function", obj))
    return list(targets.values())


TARGETS = collect()


def _own_docstring(target: Target) -> str | None:
    obj = target.obj
    if target.kind == "class":
        doc = vars(obj).get("__doc__")
        # A dataclass without a docstring gets its signature as one.
        if doc and dataclasses.is_dataclass(obj) and doc.startswith(f"{obj.__name__}("):
            return None
        return doc
    if target.kind == "property":
        func = obj.fget if isinstance(obj, property) else obj.func
        return func.__doc__
    return obj.__doc__


def _constructor_params(cls: type) -> list[str]:
    """Arguments of the constructor, as the class docstring must document them."""
    if dataclasses.is_dataclass(cls):
        return [f.name for f in dataclasses.fields(cls) if f.init]
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            init = vars(klass)["__init__"]
            if klass.__module__.startswith("cascade_ilc") and inspect.isfunction(init):
                return _signature_params(init, drop_first=True)
            return []  # a built-in's or typing's constructor
    return []  # pragma: no cover - object defines __init__


def _expected_params(target: Target) -> list[str]:
    if target.kind == "class":
        return _constructor_params(target.obj)
    if target.kind == "property":
        return []
    return _signature_params(target.obj, drop_first=target.kind in ("method", "classmethod"))


def _returns_something(target: Target) -> bool:
    if target.kind in ("class", "property"):
        return False
    ann = inspect.signature(target.obj).return_annotation
    return ann is not inspect.Signature.empty and ann not in (None, "None")


def problems_of(target: Target) -> list[str]:
    """Everything wrong with the docstring of one target (empty when it is fine)."""
    doc = _own_docstring(target)
    if not doc or not doc.strip():
        return ["(a) no docstring"]
    sections, problems = parse_sections(doc)
    is_dataclass = target.kind == "class" and dataclasses.is_dataclass(target.obj)
    params, malformed = documented(sections, PARAMETER_SECTIONS)
    attrs, bad_attrs = documented(sections, ("Attributes",)) if is_dataclass else ([], [])
    problems += [f"malformed entry {line!r}" for line in malformed + bad_attrs]
    for name in sorted({n for n in params if params.count(n) > 1}):
        problems.append(f"{name!r} is documented twice under Parameters")
    expected = _expected_params(target)
    known = set(params) | set(attrs)
    missing = [p for p in expected if p not in known]
    if missing:
        where = "Parameters or Attributes" if is_dataclass else "Parameters"
        problems.append(f"(b) not documented under {where}: {', '.join(missing)}")
    extra = [p for p in dict.fromkeys(params) if p not in expected]
    if extra:
        problems.append(f"(c) documented but not in the signature: {', '.join(extra)}")
    if is_dataclass:
        fields = {f.name for f in dataclasses.fields(target.obj)}
        unknown = [a for a in attrs if a not in fields and not hasattr(target.obj, a)]
        if unknown:
            problems.append(f"Attributes names no field or attribute: {', '.join(unknown)}")
    if _returns_something(target) and not any(sections.get(t) for t in ("Returns", "Yields")):
        problems.append("no Returns section, though the signature returns a value")
    return problems


# --- tests --------------------------------------------------------------------------


@pytest.mark.parametrize("target", TARGETS, ids=[t.qualname for t in TARGETS])
def test_docstring(target: Target) -> None:
    problems = problems_of(target)
    assert not problems, f"{target.qualname}: " + "; ".join(problems)


def test_every_module_is_covered() -> None:
    # subpackages and their public modules are walked too (not only the top level)
    assert {"cascade_ilc.machine.client", "cascade_ilc.dashboard.app"} <= set(MODULES)
    for modname in MODULES:
        module = importlib.import_module(modname)
        assert public_names(module), f"{modname} has nothing public"
        covered = [t for t in TARGETS if t.qualname.startswith(f"{modname}.")]
        # a package may only re-export what its private modules define
        assert covered or hasattr(module, "__path__"), f"nothing public found in {modname}"


def test_every_public_name_is_a_target() -> None:
    # what the package, a public module or a class exposes cannot escape the walk
    qualnames = {t.qualname for t in TARGETS}
    for modname in MODULES:
        module = importlib.import_module(modname)
        for name in public_names(module):
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                assert f"{obj.__module__}.{obj.__qualname__}" in qualnames, (modname, name)
    # the re-exports of the package and the members the other test files used to check
    for name in (
        "cascade_ilc.controllers.BatchController.restore",
        "cascade_ilc.controllers.LearningState",
        "cascade_ilc.supervisor.supervisor_from_table",
        "cascade_ilc.store.LearningStore",
        "cascade_ilc.campaign.run_campaign",
    ):
        assert name in qualnames, name


class TestParser:
    """The parser itself, on small docstrings."""

    DOC = """Summary.

    Parameters
    ----------
    a, b : int
        Two numbers; a colon here : is description.
    *args : tuple
    c
        No type.
    d :
        Empty type.

    Returns
    -------
    int
        The sum.
    """

    def test_names(self) -> None:
        sections, problems = parse_sections(self.DOC)
        assert problems == []
        assert parse_names(sections["Parameters"]) == (["a", "b", "args", "c", "d"], [])
        assert sections["Returns"]

    def test_malformed_entry(self) -> None:
        sections, _ = parse_sections("S.\n\nParameters\n----------\nx: int\n    Bad.\n")
        assert parse_names(sections["Parameters"]) == ([], ["x: int"])

    def test_unknown_header(self) -> None:
        _, problems = parse_sections("S.\n\nParamters\n---------\nx : int\n")
        assert problems == ["unknown section header 'Paramters'"]

    def test_missing_and_extra(self) -> None:
        def f(x: int, y: int, *args: int, z: int = 0, **kw: int) -> None:
            """Summary.

            Parameters
            ----------
            x, w : int
                Numbers.
            """

        problems = problems_of(Target("f", "function", f))
        assert problems == [
            "(b) not documented under Parameters: y, z",
            "(c) documented but not in the signature: w",
        ]

    def test_returns_needed(self) -> None:
        def g() -> int:
            """Summary only."""
            return 1

        assert problems_of(Target("g", "function", g)) == [
            "no Returns section, though the signature returns a value"
        ]
