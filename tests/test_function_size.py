"""No function of fdir's package is longer than :data:`LIMIT` lines (issue 19 item 4).

A long function is phases without names: the robot's loop (``AgentProcess.body``) is a
sequence of named phases, as SimPy's ``step`` is. Read with ``ast`` (nothing is imported):
every function and method, nested ones too, from its ``def`` line to its last line.
:data:`KNOWN` lists the functions still being split, each with the engineer who splits it;
an entry goes once its split lands (a stale entry fails, named).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

from tests.test_layers import FOLDERS, ROOT, modules

LIMIT = 120

#: ``module:qualified name`` -> who is splitting it (issues 18, 22). Remove an entry when its
#: split lands.
KNOWN: dict[str, str] = {}


def functions(root: Path, folders: dict[str, str] = FOLDERS
              ) -> Iterator[tuple[str, Path, int, int]]:
    """(``module:qualified name``, file, first line, length) of every function."""
    for module, path in modules(root, folders).items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        stack: list[tuple[ast.AST, str]] = [(tree, "")]
        while stack:
            node, prefix = stack.pop()
            for child in ast.iter_child_nodes(node):
                name = getattr(child, "name", "")
                if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                    assert child.end_lineno is not None
                    yield (f"{module}:{prefix}{name}", path, child.lineno,
                           child.end_lineno - child.lineno + 1)
                    stack.append((child, f"{prefix}{name}.<locals>."))
                elif isinstance(child, ast.ClassDef):
                    stack.append((child, f"{prefix}{name}."))
                else:
                    stack.append((child, prefix))


def too_long(root: Path, known: dict[str, str] = KNOWN, limit: int = LIMIT,
             folders: dict[str, str] = FOLDERS) -> tuple[list[str], list[str]]:
    """(the functions over ``limit`` lines that ``known`` does not list, the entries of
    ``known`` that are no longer over it or no longer exist), each as a readable line."""
    long: dict[str, str] = {}
    for name, path, line, n in functions(root, folders):
        if n > limit:
            long[name] = f"{path.relative_to(root)}:{line}: {name} is {n} lines (at most {limit})"
    bad = [text for name, text in sorted(long.items()) if name not in known]
    stale = [f"{name} ({who}): no longer over {limit} lines, or gone: remove it from KNOWN"
             for name, who in sorted(known.items()) if name not in long]
    return bad, stale


def test_no_function_is_longer_than_the_limit() -> None:
    bad, stale = too_long(ROOT)
    assert not bad, "split these into named parts (docs/architecture.md):\n" + "\n".join(bad)
    assert not stale, "\n".join(stale)


def test_the_check_names_a_long_function_and_a_stale_entry(tmp_path: Path) -> None:
    body = "".join(f"    x{n} = {n}\n" for n in range(LIMIT - 1))
    src = ("class A:\n    def ok(self) -> None:\n" + body.replace("    x", "        x")
           + "    def long(self) -> None:\n" + body.replace("    x", "        x")
           + "        y = 0\n")
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "m.py").write_text(src)
    bad, stale = too_long(tmp_path, {"fdir.pkg.m:gone": "someone"}, folders={"pkg": "fdir.pkg"})
    assert bad == [f"pkg/m.py:{LIMIT + 2}: fdir.pkg.m:A.long is {LIMIT + 1} lines "
                   f"(at most {LIMIT})"], bad
    assert stale == ["fdir.pkg.m:gone (someone): no longer over 120 lines, or gone: remove it "
                     "from KNOWN"], stale
