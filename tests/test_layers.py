"""Every package of fdir imports only the layers below it (docs/architecture.md).

The imports are read from the sources with ``ast`` (nothing is imported): module-level
imports, imports inside functions and ``if TYPE_CHECKING:`` blocks, relative imports, and
``importlib.import_module`` / ``__import__`` calls with a constant name. A module whose
folder is in no layer fails too, so a new folder has to be given its place.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: The top-level folders and the import name they install under (pyproject's package-dir).
FOLDERS = {"agents": "fdir.agents", "plant": "fdir.plant", "netem": "fdir.netem",
           "cli": "fdir.cli"}

#: Bottom first: a module may import its own layer and the layers before it, never after.
#: ``fdir.cli`` itself (``__init__``, ``__main__``: ``python -m fdir.cli``) is the entry point,
#: at the top with the commands.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("agents", ("fdir.agents",)),
    ("plant", ("fdir.plant",)),
    ("netem", ("fdir.netem",)),
    ("scenario", ("fdir.cli.scenario",)),
    ("engine", ("fdir.cli.engine",)),
    ("record", ("fdir.cli.record",)),
    ("study", ("fdir.cli.study",)),
    ("procs", ("fdir.cli.procs",)),
    ("launch", ("fdir.cli.launch",)),
    ("report", ("fdir.cli.report",)),
    ("view", ("fdir.cli.view",)),
    ("commands", ("fdir.cli.commands", "fdir.cli.__main__", "fdir.cli")),
)


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    path: Path
    line: int
    target: str  # the imported fdir module (or package)


def layer_of(module: str, layers: tuple[tuple[str, tuple[str, ...]], ...] = LAYERS
             ) -> int | None:
    """The index of ``module``'s layer: the layer with the longest prefix that contains it."""
    best: tuple[int, int] | None = None
    for n, (_, prefixes) in enumerate(layers):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (n, len(p))
    return None if best is None else best[0]


def modules(root: Path, folders: dict[str, str] = FOLDERS) -> dict[str, Path]:
    """Every module of the package: import name -> source file."""
    out: dict[str, Path] = {}
    for folder, name in folders.items():
        for p in sorted((root / folder).rglob("*.py")):
            parts = list(p.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join([name, *parts])] = p
    return out


def _resolve(known: dict[str, Path], package: str, node: ast.ImportFrom) -> Iterator[str]:
    if node.level:
        base = package.split(".")[: len(package.split(".")) - node.level + 1]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    for alias in node.names:
        sub = f"{mod}.{alias.name}"
        yield sub if sub in known else mod  # `from fdir.cli.procs import lifeline`


def imports(known: dict[str, Path]) -> Iterator[Import]:
    """Every import of an fdir module by a module of ``known``, wherever it sits in the file."""
    for module, path in known.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if not isinstance(node, ast.stmt | ast.expr):
                continue
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                targets = list(_resolve(known, package, node))
            elif isinstance(node, ast.Call) and node.args:
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                arg = node.args[0]
                if (name in ("import_module", "__import__") and isinstance(arg, ast.Constant)
                        and isinstance(arg.value, str)):
                    targets = [arg.value]
            for t in targets:
                if t == "fdir" or t.startswith("fdir."):
                    yield Import(module, path, node.lineno, t)


def upward(root: Path, layers: tuple[tuple[str, tuple[str, ...]], ...] = LAYERS,
           folders: dict[str, str] = FOLDERS) -> tuple[list[str], list[str]]:
    """(the upward imports, the modules in no layer), each as a readable line."""
    known = modules(root, folders)
    names = [n for n, _ in layers]
    unplaced = [f"{p.relative_to(root)}: {m} is in no layer of tests/test_layers.py LAYERS"
                for m, p in known.items() if layer_of(m, layers) is None]
    bad = []
    for imp in imports(known):
        src, dst = layer_of(imp.module, layers), layer_of(imp.target, layers)
        if src is None:
            continue  # reported above
        if dst is None:
            bad.append(f"{imp.path.relative_to(root)}:{imp.line}: {imp.module} imports "
                       f"{imp.target}, which is in no layer")
        elif dst > src:
            bad.append(f"{imp.path.relative_to(root)}:{imp.line}: {imp.module} "
                       f"({names[src]}) imports {imp.target} ({names[dst]}), a layer above it")
    return bad, unplaced


def test_every_import_goes_down() -> None:
    bad, unplaced = upward(ROOT)
    assert not unplaced, "\n".join(unplaced)
    assert not bad, "upward imports (docs/architecture.md):\n" + "\n".join(bad)


def test_every_layer_has_modules() -> None:
    """A layer of the table that names no module is a stale table."""
    known = modules(ROOT)
    for name, prefixes in LAYERS:
        assert any(layer_of(m) is not None and LAYERS[layer_of(m) or 0][0] == name
                   for m in known), f"layer {name} {prefixes} holds no module"


def test_docs_table_is_this_table() -> None:
    """docs/architecture.md states the same layers in the same order (bottom first)."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\|\s*\d+\s*\|\s*([a-z]+)\s*\|", text, flags=re.MULTILINE)
    assert rows == [n for n, _ in LAYERS]


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, body in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(body, encoding="utf-8")
    return tmp_path


_TOY = (("low", ("fdir.low",)), ("high", ("fdir.high",)))
_TOY_FOLDERS = {"low": "fdir.low", "high": "fdir.high"}


@pytest.mark.parametrize("body", [
    "from fdir.high import b\n",
    "import fdir.high.b\n",
    "def f():\n    from fdir.high.b import g\n",
    "from ..high import b\n",
    "import importlib\nimportlib.import_module('fdir.high.b')\n",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fdir.high.b import T\n",
])
def test_an_upward_import_is_named(tmp_path: Path, body: str) -> None:
    """The checker itself: each way of importing upward is caught, with file, line and target."""
    root = _tree(tmp_path, {"low/__init__.py": "", "low/a.py": "x = 1\n" + body,
                            "high/__init__.py": "", "high/b.py": "from fdir.low import a\n"})
    bad, unplaced = upward(root, _TOY, _TOY_FOLDERS)
    assert not unplaced
    assert len(bad) == 1, bad
    line = next(n for n, text in enumerate(body.splitlines(), 2) if "high" in text)
    assert bad[0].startswith(f"low/a.py:{line}: fdir.low.a (low) imports fdir.high"), bad


def test_a_module_in_no_layer_is_named(tmp_path: Path) -> None:
    root = _tree(tmp_path, {"low/__init__.py": "", "high/__init__.py": "",
                            "low/stray/__init__.py": "", "other/x.py": ""})
    bad, unplaced = upward(root, (("high", ("fdir.high",)),), _TOY_FOLDERS)
    assert bad == []
    assert unplaced == ["low/__init__.py: fdir.low is in no layer of tests/test_layers.py LAYERS",
                        "low/stray/__init__.py: fdir.low.stray is in no layer of "
                        "tests/test_layers.py LAYERS"]
