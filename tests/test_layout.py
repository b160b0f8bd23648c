"""The package's layout: imports point down the pipeline, never in a circle, and every
module imports on its own (in a fresh interpreter)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "esc_cli"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path, known: set[str]) -> set[str]:
    """Every esc_cli module this file imports: at the top, inside functions, and under
    TYPE_CHECKING alike (a circle through a type hint is still a circle of concerns)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        found |= {n for n in names if n in known}
    return found


def test_no_import_circle():
    mods = modules()
    graph = {m: imports_of(p, set(mods)) - {m, "esc_cli"} for m, p in mods.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            pytest.fail("import circle: " + " -> ".join(cycle))


# one module per stage and runner; each pulls in everything below it
ON_THEIR_OWN = ("esc_cli.base.artifacts", "esc_cli.pretrain.collect", "esc_cli.pretrain.vae",
                "esc_cli.pretrain.sf", "esc_cli.pretrain.embodied_set",
                "esc_cli.analysis.diagnose", "esc_cli.downstream.finetune",
                "esc_cli.analysis.report", "esc_cli.runners.study", "esc_cli.runners.pipeline",
                "esc_cli.interop.minari_export",
                "esc_cli.interop.minari_import", "esc_cli.cli")


LAYER_PACKAGES = ("esc_cli.base", "esc_cli.pretrain", "esc_cli.envs", "esc_cli.rl",
                  "esc_cli.methods", "esc_cli.downstream",
                  "esc_cli.analysis", "esc_cli.runners", "esc_cli.interop")

# One interpreter imports the third-party packages once (torch alone costs ~2 s), then forks
# a child per check, which imports its esc modules into a process where no esc_cli module
# is loaded yet: each check is an import "on its own" as far as esc is concerned, for the
# price of a fork. A child prints its traceback to a file named after the check.
FORKED_IMPORTS = """
import importlib, json, os, sys, traceback
import gymnasium, matplotlib, minigrid, numpy, rich, scipy, sklearn, torch, typer, zarr
checks, errors = json.loads(sys.argv[1]), sys.argv[2]
codes = {}
for label, names in checks.items():
    pid = os.fork()
    if pid == 0:
        try:
            for name in names:
                importlib.import_module(name)
        except BaseException:
            with open(os.path.join(errors, label), "w") as file:
                traceback.print_exc(file=file)
            os._exit(1)
        os._exit(0)
    codes[label] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
print(json.dumps(codes))
"""


@pytest.fixture(scope="module")
def imported_on_their_own(tmp_path_factory) -> dict[str, tuple[int, str]]:
    """Each check's exit code and traceback: every layer package with all its modules, and
    every module of ON_THEIR_OWN, each imported in a process with no esc module loaded."""
    checks = {name: [name, *[m for m in modules() if m.startswith(name + ".")]]
              for name in LAYER_PACKAGES} | {name: [name] for name in ON_THEIR_OWN}
    errors = tmp_path_factory.mktemp("import-errors")
    result = subprocess.run([sys.executable, "-c", FORKED_IMPORTS, json.dumps(checks),
                             str(errors)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    codes = json.loads(result.stdout.splitlines()[-1])
    return {label: (code, (errors / label).read_text() if (errors / label).exists() else "")
            for label, code in codes.items()}


@pytest.mark.parametrize("name", LAYER_PACKAGES)
def test_each_layer_package_imports_on_its_own(name, imported_on_their_own):
    """Each layer's folder, and every module in it, imports with no esc module loaded."""
    assert [m for m in modules() if m.startswith(name + ".")], name
    code, error = imported_on_their_own[name]
    assert code == 0, error[-2000:]


@pytest.mark.parametrize("name", ON_THEIR_OWN)
def test_each_stage_imports_on_its_own(name, imported_on_their_own):
    code, error = imported_on_their_own[name]
    assert code == 0, error[-2000:]


# The layers of docs/architecture.md, lowest first; interop sits beside downstream (it may
# import base and pre-training).
RANKS = {"base": 0, "pre-training": 1, "envs": 2, "rl": 3, "methods": 4, "downstream": 5,
         "interop": 5, "analysis": 6, "runners": 7, "CLI": 8}
ARCHITECTURE = PACKAGE.parent / "docs" / "architecture.md"


def layers() -> dict[str, str]:
    """module -> its layer, read from docs/architecture.md's table (the backticked module
    names of each row, leaving out what stands in parentheses)."""
    import re

    known = {name.rsplit(".", 1)[1]: name for name in modules() if "." in name}
    found = {}
    for line in ARCHITECTURE.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or cells[0] not in RANKS:
            continue
        for name in re.findall(r"`([\w]+)`", re.sub(r"\([^)]*\)", "", cells[1])):
            if name in known:
                found[known[name]] = cells[0]
    return found


def test_every_module_has_a_layer_and_imports_point_down():
    placed = layers()
    packages = {name for name, path in modules().items() if path.name == "__init__.py"}
    missing = sorted(set(modules()) - set(placed) - packages)
    assert not missing, f"not in docs/architecture.md's layer table: {missing}"
    known = set(modules())
    upward = [f"{name} ({placed[name]}) imports {other} ({placed[other]})"
              for name, path in modules().items() if name in placed
              for other in sorted(imports_of(path, known))
              if other in placed and RANKS[placed[other]] > RANKS[placed[name]]]
    assert not upward, "imports pointing up the pipeline:\n" + "\n".join(upward)


MAX_MODULE_LINES, MAX_FUNCTION_LINES = 400, 60
LONG_REASON = "# long:"  # on a function's def line: one line on why it is not split


def test_modules_and_functions_are_small():
    """No module past 400 lines; no function past 60, unless its def line says why."""
    too_long = []
    for name, path in modules().items():
        source = path.read_text()
        lines = source.splitlines()
        if len(lines) > MAX_MODULE_LINES:
            too_long.append(f"{name}: {len(lines)} lines")
        for node in ast.walk(ast.parse(source)):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES and LONG_REASON not in lines[node.lineno - 1]:
                too_long.append(f"{name}.{node.name}: {length} lines")
    assert not too_long, "split along their seams:\n" + "\n".join(too_long)
