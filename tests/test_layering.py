"""The floors (docs/architecture.md): manifests < hdri < renderers < datagen < nersemble_scan. A module imports
only its own package or lower floors — function-local imports included — and no two modules import each other.
Parsed from the source (AST), so nothing is imported and hidden imports inside functions count too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = ("manifests", "hdri", "renderers", "datagen", "nersemble_scan")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file (or in ``source``, as if it were that file)."""
    tree = ast.parse(path.read_text(encoding="utf-8") if source is None else source, filename=str(path))
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # ``from pkg import mod`` imports the submodule pkg.mod when it exists
            for a in node.names:
                sub = f"{target}.{a.name}"
                if (ROOT / Path(*sub.split("."))).with_suffix(".py").is_file() or (ROOT / Path(*sub.split("."))).is_dir():
                    found.append((node.lineno, sub))
    return found


def modules() -> dict[str, Path]:
    return {module_name(p): p for floor in FLOORS for p in sorted((ROOT / floor).rglob("*.py"))}


def resolve(name: str, known: dict[str, Path]) -> str | None:
    """The project module that ``name`` refers to (itself or its longest known prefix), or None if external."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in known:
            return candidate
        parts.pop()
    return None


def graph() -> dict[str, dict[str, int]]:
    known = modules()
    edges: dict[str, dict[str, int]] = {}
    for mod, path in known.items():
        for line, target in imports_of(path):
            dep = resolve(target, known)
            if dep is not None and dep != mod:
                edges.setdefault(mod, {}).setdefault(dep, line)
    return edges


def floor_of(module: str) -> int:
    return FLOORS.index(module.split(".")[0])


def test_every_floor_has_modules():
    known = modules()
    assert all(any(m.split(".")[0] == f for m in known) for f in FLOORS)


def test_no_upward_imports():
    upward = [
        f"{mod} (line {line}) imports {dep}: {mod.split('.')[0]} may not depend on the higher floor {dep.split('.')[0]}"
        for mod, deps in graph().items()
        for dep, line in deps.items()
        if floor_of(dep) > floor_of(mod)
    ]
    assert not upward, "\n".join(upward)


def test_no_two_module_cycles():
    edges = graph()
    cycles = sorted(
        f"{a} <-> {b}" for a, deps in edges.items() for b in deps if a < b and a in edges.get(b, {})
    )
    assert not cycles, "\n".join(cycles)


@pytest.mark.parametrize(
    "source, expected",
    [
        ("def f():\n    from datagen.imageio import x\n", "datagen.imageio"),
        ("import nersemble_scan.release as r\n", "nersemble_scan.release"),
        ("from . import plan\n", "datagen.pairs.plan"),
    ],
)
def test_the_parser_sees_hidden_and_relative_imports(source, expected):
    """The checker itself: a function-local, an aliased and a relative import are all found."""
    probe = ROOT / "datagen" / "pairs" / "probe.py"
    assert expected in [t for _, t in imports_of(probe, source)]
