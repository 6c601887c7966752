"""The architecture, read from the imports (ast): optimizers standalone, no cycles, no private reach."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cdpm_env", "optimizers", "experiments", "benchmarks")
#: Old import paths kept for DESIGN.md's public surface: each only aliases its new module.
SHIMS = {"cdpm_env.kinematics", "cdpm_env.wrappers", "cdpm_env.scenario", "cdpm_env.rig",
         "cdpm_env.best", "cdpm_env.calibrate", "cdpm_env.compensate"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


MODULES = _modules()


def _literal_name(arg: ast.expr, package: str) -> str | None:
    """A string literal, or an f-string of ``__package__`` and literals, as its value; else None."""
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    if isinstance(arg, ast.JoinedStr):
        parts = []
        for v in arg.values:
            if isinstance(v, ast.Constant):
                parts.append(str(v.value))
            elif isinstance(v, ast.FormattedValue) and getattr(v.value, "id", None) == "__package__":
                parts.append(package)
            else:
                return None
        return "".join(parts)
    return None


def _literal_assignments(tree: ast.AST, package: str) -> dict[str, str]:
    """Names assigned exactly once in the module, to a literal module name."""
    values: dict[str, list] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name):
            values.setdefault(node.targets[0].id, []).append(_literal_name(node.value, package))
    return {k: v[0] for k, v in values.items() if len(v) == 1 and v[0] is not None}


def _dynamic_import(node: ast.Call, package: str, names: dict[str, str]) -> str | None:
    """The module of ``importlib.import_module(<literal>)`` (also ``import_module(...)``, an
    f-string of ``__package__`` and literals, or a name assigned once to such a literal)."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name != "import_module" or not node.args:
        return None
    arg = node.args[0]
    if isinstance(arg, ast.Name):
        return names.get(arg.id)
    return _literal_name(arg, package)


def imports_of_source(source: str, name: str, is_pkg: bool = False) -> list[tuple[str, list[str]]]:
    """``(imported module, [names])`` for every import of module ``name`` given its source: import
    statements (lazy ones included) and ``importlib.import_module`` calls on literal names."""
    package = name if is_pkg else name.rpartition(".")[0]
    tree = ast.parse(source)
    names = _literal_assignments(tree, package)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, [a.name for a in node.names]))
        elif isinstance(node, ast.Call):
            mod = _dynamic_import(node, package, names)
            if mod is not None:
                out.append((mod, []))
    return out


def _imports(name: str) -> list[tuple[str, list[str]]]:
    path = MODULES[name]
    return imports_of_source(path.read_text(), name, path.name == "__init__.py")


def _project_edges(name: str) -> set[str]:
    """The project modules that ``name`` imports (a ``from pkg import sub`` names module ``sub``)."""
    edges = set()
    for mod, names in _imports(name):
        for candidate in [f"{mod}.{n}" for n in names] + [mod]:
            if candidate in MODULES:
                edges.add(candidate)
                break
    return edges - {name}


def test_optimizers_import_nothing_of_the_project():
    for name in MODULES:
        if not name.startswith("optimizers"):
            continue
        for mod, _ in _imports(name):
            top = mod.split(".")[0]
            assert top not in {"cdpm_env", "experiments", "benchmarks"}, (name, mod)


def test_a_dynamic_import_of_a_literal_name_counts():
    source = (
        "import importlib\n"
        "from importlib import import_module\n"
        "def f(name):\n"
        "    importlib.import_module('experiments.paper')\n"
        "    import_module(f'{__package__}.report')\n"
        "    importlib.import_module(name)\n"  # an argument: unknown
        "    mod = f'{__package__}.stats'\n"
        "    importlib.import_module(mod)\n"  # a name bound once to a literal
    )
    mods = sorted(m for m, _ in imports_of_source(source, "experiments.x"))
    assert mods == ["experiments.paper", "experiments.report", "experiments.stats",
                    "importlib", "importlib"]


def test_no_import_cycles():
    graph = {n: _project_edges(n) for n in MODULES if n not in SHIMS}
    # a package's __init__ importing its own submodules is how packages re-export; not a cycle
    for n, edges in graph.items():
        graph[n] = {e for e in edges if not (MODULES[e].name == "__init__.py"
                                             and n.startswith(e + "."))}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for e in sorted(graph.get(n, ())):
            if state.get(e) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(e):] + [e]))
            if state.get(e) is None:
                visit(e)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def _subpackage(name: str) -> str:
    parts = name.split(".")
    return ".".join(parts[:2]) if parts[0] == "cdpm_env" and len(parts) > 2 else parts[0]


def test_no_private_names_across_subpackages():
    for name in MODULES:
        for mod, names in _imports(name):
            if mod.split(".")[0] not in PACKAGES or _subpackage(mod) == _subpackage(name):
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not private, f"{name} imports private {private} from {mod}"


def test_public_import_paths_are_the_new_modules():
    import importlib

    for old in SHIMS - {"cdpm_env.calibrate", "cdpm_env.compensate"}:
        module = importlib.import_module(old)
        assert module.__name__ != old and module.__name__.startswith("cdpm_env."), old
