"""The layers, read from the code: every import of every module (top level and inside functions, read with
``ast``), and the rules the architecture sets on them.

- no import cycle among the project's modules (a module imports its parent packages too, as Python runs
  their ``__init__``);
- ``hil.control`` imports neither python-can nor cantools, directly or through another module of ours;
- ``firmware_sim`` imports nothing of ``hil`` beyond protocol, transport, timing, params, errors,
  generated and ``cli.args``, directly or through another module of ours;
- ``hil.ident`` (identification) sits beside ``hil.app``: it may use the rig's physics (``firmware_sim``)
  and the node, never ``hil.app``, ``hil.cli``, ``hil.suites`` or the controller (``hil.control`` beyond
  its angle helpers and loaned records); nothing below it imports it.

Imports under ``if TYPE_CHECKING:`` are left out: they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hil", "firmware_sim")
FIRMWARE_MAY_USE = ("hil.protocol", "hil.transport", "hil.timing", "hil.params", "hil.errors", "hil.generated",
                    "hil.cli.args")


def module_name(path: Path, root: Path = ROOT) -> str:
    """``hil/cli/args.py`` -> ``hil.cli.args``; ``hil/cli/__init__.py`` -> ``hil.cli``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or \
        (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imports_of(source: str, module: str, *, is_package: bool = False) -> set[str]:
    """Every module ``source`` imports when it runs (absolute names; relative imports resolved)."""
    tree = ast.parse(source)
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _is_type_checking(node):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            out.add(prefix)
            out.update(f"{prefix}.{alias.name}" for alias in node.names)  # a submodule or just a name
    return out


def project_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it needs to run: what it imports and those modules' parent packages."""
    paths = {module_name(p, root): p for pkg in PACKAGES for p in (root / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in paths.items():
        deps: set[str] = set()
        for name in imports_of(path.read_text(encoding="utf-8"), mod, is_package=path.name == "__init__.py"):
            parts = name.split(".")
            for i in range(1, len(parts) + 1):  # importing a.b.c runs a, a.b and a.b.c
                cand = ".".join(parts[:i])
                if cand in paths and cand != mod and not mod.startswith(cand + "."):
                    deps.add(cand)
        graph[mod] = deps
    return graph


def external_imports(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the top-level names of what it imports from outside the project."""
    out: dict[str, set[str]] = {}
    for pkg in PACKAGES:
        for path in (root / pkg).rglob("*.py"):
            mod = module_name(path, root)
            names = imports_of(path.read_text(encoding="utf-8"), mod, is_package=path.name == "__init__.py")
            out[mod] = {n.split(".")[0] for n in names if n.split(".")[0] not in PACKAGES}
    return out


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules (first = last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return [*stack[stack.index(d):], d]
            if d not in state and (found := visit(d)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module ``start`` needs, directly or through others."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for d in graph.get(todo.pop(), ()):
            if d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


GRAPH = project_graph()
EXTERNAL = external_imports()


def test_the_project_has_no_import_cycle():
    assert find_cycle(GRAPH) is None, " -> ".join(find_cycle(GRAPH) or [])


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m == "hil.control" or m.startswith("hil.control.")))
def test_control_imports_neither_python_can_nor_cantools(module):
    needed = {module, *reachable(GRAPH, module)}
    offenders = {m: EXTERNAL[m] & {"can", "cantools"} for m in needed if EXTERNAL[m] & {"can", "cantools"}}
    assert not offenders, f"{module} pulls in {offenders}"


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.split(".")[0] == "firmware_sim"))
def test_the_rig_uses_only_the_lower_layers_of_hil(module):
    def allowed(m: str) -> bool:
        return m in ("hil", "hil.cli") or any(m == a or m.startswith(a + ".") for a in FIRMWARE_MAY_USE)

    needed = {m for m in reachable(GRAPH, module) if m.startswith("hil")}
    assert all(allowed(m) for m in needed), sorted(m for m in needed if not allowed(m))


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("hil.sweep")))
def test_the_sweep_engine_does_not_use_the_command_line(module):
    assert not {m for m in reachable(GRAPH, module) if m.startswith("hil.cli")}


IDENT_MAY_NOT_USE = ("hil.app", "hil.cli", "hil.suites", "hil.control.controller", "hil.control.design",
                     "hil.control.estimator")


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m == "hil.ident" or m.startswith("hil.ident.")))
def test_identification_uses_the_physics_and_the_node_but_no_app_cli_or_controller(module):
    needed = {m for m in reachable(GRAPH, module) if m.startswith("hil")}
    bad = sorted(m for m in needed if any(m == b or m.startswith(b + ".") for b in IDENT_MAY_NOT_USE))
    assert not bad, bad


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.split(".")[0] == "firmware_sim"
                                          or m.split(".")[:2] in (["hil", "control"], ["hil", "node"],
                                                                  ["hil", "protocol"], ["hil", "transport"])))
def test_nothing_below_identification_imports_it(module):
    assert not any(m == "hil.ident" or m.startswith("hil.ident.") for m in reachable(GRAPH, module))


# -- the checks themselves find what they look for --------------------------------------------------

def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    return tmp_path


def test_a_cycle_through_an_import_inside_a_function_is_found(tmp_path):
    root = _tree(tmp_path, {
        "hil/__init__.py": "", "firmware_sim/__init__.py": "",
        "hil/a.py": "from hil.b import f\n",
        "hil/b.py": "def f():\n    from hil import a\n    return a\n",
    })
    assert find_cycle(project_graph(root)) is not None


def test_a_type_checking_import_is_not_a_dependency(tmp_path):
    root = _tree(tmp_path, {
        "hil/__init__.py": "", "firmware_sim/__init__.py": "",
        "hil/a.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from hil.b import X\n",
        "hil/b.py": "import hil.a\n",
    })
    assert find_cycle(project_graph(root)) is None
    assert project_graph(root)["hil.a"] == set()


def test_importing_a_module_runs_its_packages(tmp_path):
    root = _tree(tmp_path, {
        "hil/__init__.py": "", "firmware_sim/__init__.py": "",
        "hil/cli/__init__.py": "from hil.cli import main\n", "hil/cli/main.py": "", "hil/cli/args.py": "",
        "firmware_sim/cli.py": "from hil.cli.args import x\n",
    })
    assert reachable(project_graph(root), "firmware_sim.cli") >= {"hil.cli", "hil.cli.main", "hil.cli.args"}


def test_relative_imports_are_resolved():
    assert imports_of("from .b import c\n", "hil.x.a") >= {"hil.x.b", "hil.x.b.c"}
    assert imports_of("from . import b\n", "hil.x", is_package=True) >= {"hil.x", "hil.x.b"}
