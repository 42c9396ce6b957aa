"""The layers of the house (docs/architecture.md), checked on the source with ``ast``: every import statement of
every project module, the ones inside functions included.

* no import cycle among the project's modules;
* no command module (``rlhf/commands/``) imports another command module, the pipeline (which composes them) aside;
* no rlhf library module imports a command;
* the math modules of rl_core (``rl_core/*.py``) import nothing from rlhf, cli, rl_core.infra or rl_core.control,
  and rl_core.infra (the plumbing) nothing from rlhf, cli or rl_core.control;
* at most 20 function-local imports of project modules remain, each with a ``#`` comment on its line saying why.

(tests/rl_core/test_imports.py checks the other side at run time: what importing the math modules loads.)
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rlhf", "rl_core", "cli")
MAX_LOCAL_IMPORTS = 20


@dataclass(frozen=True)
class Import:
    importer: str  # module name
    target: str  # the project module it names
    line: int
    local: bool  # inside a function
    text: str  # the source line


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(name: str, path: Path, modules: set[str]) -> list[Import]:
    """The project modules ``name`` imports, one entry per (statement, module); ``from a import b`` names ``a.b``
    when that is a module, else ``a``."""
    source = path.read_text()
    lines = source.splitlines()
    found: list[Import] = []

    def visit(node: ast.AST, local: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = _resolve(name, path.name == "__init__.py", child)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in child.names]
            for t in dict.fromkeys(targets):
                # `import a.b.c` names a.b.c; keep the longest project module it names
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    text = " ".join(lines[child.lineno - 1: child.end_lineno])
                    found.append(Import(name, t, child.lineno, local, text))
            visit(child, inside)

    visit(ast.parse(source), False)
    return found


@pytest.fixture(scope="module")
def graph() -> list[Import]:
    modules = project_modules()
    return [imp for name, path in modules.items() for imp in imports_of(name, path, set(modules))]


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``edges`` (module -> imported modules), as a path that returns to its start, or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def dfs(u: str) -> list[str] | None:
        state[u] = 1
        path.append(u)
        for v in sorted(edges.get(u, ())):
            if state.get(v) == 1:
                return path[path.index(v):] + [v]
            if v not in state and (cycle := dfs(v)):
                return cycle
        path.pop()
        state[u] = 2
        return None

    for start in sorted(edges):
        if start not in state and (cycle := dfs(start)):
            return cycle
    return None


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_import_reader_sees_imports_inside_functions(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text("import os\nfrom pkg import n\n\ndef f():\n    from pkg.n import g  # why\n")
    found = imports_of("pkg.m", pkg / "m.py", {"pkg", "pkg.m", "pkg.n"})
    assert [(i.target, i.local) for i in found] == [("pkg.n", False), ("pkg.n", True)]
    assert found[1].text.endswith("# why")


def test_no_import_cycle(graph):
    edges: dict[str, set[str]] = {}
    for imp in graph:
        edges.setdefault(imp.importer, set()).add(imp.target)
    cycle = find_cycle(edges)
    assert cycle is None, " -> ".join(cycle or [])


def _is_command(module: str) -> bool:
    return module.startswith("rlhf.commands.")


def test_commands_import_no_other_command(graph):
    bad = [f"{i.importer}:{i.line} imports {i.target}" for i in graph
           if _is_command(i.importer) and _is_command(i.target) and i.importer != "rlhf.commands.pipeline"]
    assert not bad, bad


def test_libraries_import_no_command(graph):
    bad = [f"{i.importer}:{i.line} imports {i.target}" for i in graph
           if i.importer.startswith("rlhf") and not _is_command(i.importer) and i.importer != "rlhf.commands"
           and _is_command(i.target)]
    assert not bad, bad


def test_rl_core_math_and_plumbing_stand_alone(graph):
    def math_module(m: str) -> bool:
        return m == "rl_core" or (m.startswith("rl_core.") and m.count(".") == 1
                                  and m not in ("rl_core.infra", "rl_core.control"))

    bad = [f"{i.importer}:{i.line} imports {i.target}" for i in graph if math_module(i.importer)
           and (i.target.split(".")[0] in ("rlhf", "cli") or i.target.startswith(("rl_core.infra", "rl_core.control")))]
    bad += [f"{i.importer}:{i.line} imports {i.target}" for i in graph if i.importer.startswith("rl_core.infra")
            and (i.target.split(".")[0] in ("rlhf", "cli") or i.target.startswith("rl_core.control"))]
    assert not bad, bad


def test_few_function_local_project_imports_each_with_its_reason(graph):
    local = [i for i in graph if i.local]
    where = [f"{i.importer}:{i.line}: {i.text.strip()}" for i in local]
    assert len(local) <= MAX_LOCAL_IMPORTS, where
    silent = [w for i, w in zip(local, where) if "#" not in i.text]
    assert not silent, silent
