"""The import structure the folders promise: no import cycle anywhere under ``actprobe`` (function-
level imports included, since a cycle hidden inside a function is still a cycle), and the layering:

- ``actprobe.logs`` (the log format) imports neither ``actprobe.models`` nor ``actprobe.sidecar``:
  they, and the simulator, import it;
- ``actprobe.clients`` (what a robot installs), the simulator apart, reaches neither torch nor
  ``actprobe.models`` / ``actprobe.sidecar``, directly or through another module;
- each part imports only the parts beneath it (``MAY_IMPORT``), and nothing imports ``bench`` or
  the simulator back.

The graph is read from the source with ``ast`` (nothing is imported), over the packages
``pyproject.toml`` installs. To see it: ``python tests/test_architecture.py`` prints each
module's imports.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def package_folders() -> dict[str, Path]:
    """Installed package name -> its folder, from pyproject's package-dir and packages."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = setuptools["package-dir"]
    folders = {}
    for package in setuptools["packages"]:
        parent = max((p for p in mapping if package == p or package.startswith(p + ".")), key=len)
        rest = package[len(parent) :].lstrip(".")
        folders[package] = ROOT / mapping[parent] / Path(*rest.split(".")) if rest else ROOT / mapping[parent]
    return folders


def modules() -> dict[str, Path]:
    """Every module of the installed packages: dotted name -> file (a C extension's source for a
    compiled module: ``setup.py`` builds ``folder/_x.c`` as ``package._x``)."""
    out = {}
    for package, folder in package_folders().items():
        for path in sorted(folder.glob("*.py")):
            out[package if path.name == "__init__.py" else f"{package}.{path.stem}"] = path
        for path in sorted(folder.glob("*.c")):
            out[f"{package}.{path.stem}"] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> tuple[set[str], set[str]]:
    """(internal modules, external top-level names) that the module imports anywhere in its body."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    internal, external = set(), set()

    def add(target: str) -> None:
        if target.split(".")[0] != "actprobe":
            external.add(target.split(".")[0])
            return
        while target and target not in known:  # `from pkg.mod import function`: the module
            target = target.rpartition(".")[0]
        if target:
            internal.add(target)

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:  # `from . import x` / `from .pkg import sub`: a submodule
                sub = f"{source}.{alias.name}"
                add(sub if sub in known else source)
    internal.discard(name)
    return internal, external


def import_graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    mods = modules()
    known = set(mods)
    graph, external = {}, {}
    for name, path in mods.items():  # a compiled module imports nothing of the project
        graph[name], external[name] = _imports(name, path, known) if path.suffix == ".py" else (set(), set())
    return graph, external


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path (first module repeated at the end), or None."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = GREY
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt) == GREY:
                return stack[stack.index(nxt) :] + [nxt]
            if colour.get(nxt) == WHITE:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        colour[node] = BLACK
        return None

    for node in sorted(graph):
        if colour[node] == WHITE:
            found = visit(node)
            if found:
                return found
    return None


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        node = todo.pop()
        for nxt in graph.get(node, ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


# ---- the tests ----------------------------------------------------------------------------------

def test_the_graph_reader_finds_function_level_imports_and_cycles(tmp_path):
    # The checks below are only as good as the reader: it must see an import inside a function.
    path = tmp_path / "mod.py"
    path.write_text("def f():\n    from .other import thing\n    import actprobe.models.probe\n")
    internal, _ = _imports("actprobe.logs.mod", path, {"actprobe.logs.mod", "actprobe.logs.other", "actprobe.models.probe"})
    assert internal == {"actprobe.logs.other", "actprobe.models.probe"}
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_every_package_folder_is_installed():
    folders = package_folders()
    installed = {path.resolve() for path in folders.values()}
    for top in {path for name, path in folders.items() if name.count(".") <= 1}:
        for init in top.rglob("__init__.py"):
            assert init.parent.resolve() in installed, f"{init.parent} is a package that pyproject does not install"


def test_there_is_no_import_cycle():
    graph, _ = import_graph()
    assert len(graph) > 40  # the walk found the modules
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_log_package_imports_neither_models_nor_sidecar():
    graph, _ = import_graph()
    logs = [m for m in graph if _in(m, "actprobe.logs")]
    assert "actprobe.logs.writer" in logs and "actprobe.logs.episodes" in logs
    for module in logs:
        bad = {m for m in reachable(graph, module) if _in(m, "actprobe.models") or _in(m, "actprobe.sidecar")}
        assert not bad, f"{module} reaches {sorted(bad)}"


def test_the_thin_client_reaches_neither_torch_nor_the_server_side():
    graph, external = import_graph()
    clients = [m for m in graph if _in(m, "actprobe.clients") and not _in(m, "actprobe.clients.sim")]
    assert "actprobe.clients.client" in clients
    for module in clients:
        closure = reachable(graph, module) | {module}
        server_side = {m for m in closure if _in(m, "actprobe.models") or _in(m, "actprobe.sidecar")}
        assert not server_side, f"{module} reaches {sorted(server_side)}"
        torch_users = {m for m in closure if "torch" in external[m]}
        assert not torch_users, f"{module} reaches torch through {sorted(torch_users)}"


# The parts and what each may import directly (docs/architecture.md, "Imports go one way"): a part
# is the longest of these packages a module is in. bench and the simulator may import anything.
PARTS = ("actprobe.clients.sim", "actprobe.clients.taps", "actprobe.clients", "actprobe.logs", "actprobe.models",
         "actprobe.sidecar", "actprobe.deploy", "actprobe.bench")
MAY_IMPORT = {
    "actprobe.clients": {"actprobe.clients"},
    "actprobe.clients.taps": {"actprobe.clients.taps", "actprobe.clients"},
    "actprobe.logs": {"actprobe.logs", "actprobe.clients.protocol", "actprobe.clients.msgpack_numpy"},
    "actprobe.models": {"actprobe.models", "actprobe.logs", "actprobe.clients"},
    "actprobe.sidecar": {"actprobe.sidecar", "actprobe.models", "actprobe.logs", "actprobe.clients"},
    "actprobe.deploy": {"actprobe.deploy", "actprobe.clients"},
}


def part_of(module: str) -> str | None:
    return next((p for p in PARTS if _in(module, p)), None)


def test_each_part_imports_only_the_parts_beneath_it():
    graph, _ = import_graph()
    checked = 0
    for module, targets in graph.items():
        allowed = MAY_IMPORT.get(part_of(module))
        if allowed is None:
            continue
        checked += 1
        bad = {t for t in targets if not any(_in(t, a) for a in allowed)}
        assert not bad, f"{module} ({part_of(module)}) imports {sorted(bad)}"
    assert checked > 60  # the parts' modules were found


def test_nothing_but_themselves_imports_bench_or_the_simulator():
    graph, _ = import_graph()
    for module, targets in graph.items():
        for top in ("actprobe.bench", "actprobe.clients.sim"):
            if not _in(module, top):
                assert not {t for t in targets if _in(t, top)}, f"{module} imports {top}"


if __name__ == "__main__":
    graph, _ = import_graph()
    for name in sorted(graph):
        print(f"{name}: {', '.join(sorted(graph[name])) or '-'}")
    cycle = find_cycle(graph)
    print("no import cycle" if cycle is None else "import cycle: " + " -> ".join(cycle))
    sys.exit(0 if cycle is None else 1)
