"""The layout of the shared package and of benchmark/: no module of fwvpo_utils/ or benchmark/ imports a
training script or a test by an import statement (a script is loaded by path, runner.load_script, to be
measured), and benchmark/'s modules import one another without a circle, counting the imports made inside
functions."""

import ast
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = {"ppo", "bnn_kl_ppo", "fbnn_kl_ppo", "fwvpo_ppo", "fwvpo_continuous", "gmm_toy"}
TESTS = {p.stem for p in (ROOT / "tests").glob("*.py")} | {"tests"}


def modules(package: str) -> dict:
    """{dotted name: path} of every module of a package under the checkout."""
    found = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        if "results" in path.relative_to(ROOT).parts:
            continue
        parts = path.relative_to(ROOT).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imported(path: Path, name: str, is_package: bool) -> set:
    """The dotted names a module's import statements name, anywhere in it (inside functions too), with
    `from a import b` giving a.b as well as a, since b may be a module; relative imports resolved."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            names.add(source)
            names |= {f"{source}.{a.name}" for a in node.names}
    return names


def test_no_module_of_the_packages_imports_a_script_or_a_test():
    wrong = []
    for package in ("fwvpo_utils", "benchmark"):
        for name, path in modules(package).items():
            for target in imported(path, name, path.name == "__init__.py"):
                if target.split(".")[0] in SCRIPTS | TESTS:
                    wrong.append(f"{path.relative_to(ROOT)} imports {target}")
    assert not wrong, wrong


def import_graph() -> dict:
    mods = modules("benchmark")
    return {
        name: sorted({t for t in imported(path, name, path.name == "__init__.py") if t in mods} - {name})
        for name, path in mods.items()
    }


def circle(graph: dict):
    """One circle of the graph as the list of its modules, or None."""
    state = {}

    def visit(node, path):
        state[node] = "open"
        for nxt in graph[node]:
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt, path + [nxt])):
                return found
        state[node] = "done"
        return None

    for start in graph:
        if start not in state and (found := visit(start, [start])):
            return found
    return None


def test_benchmark_imports_no_circle():
    graph = import_graph()
    assert "benchmark.runner" in graph and graph["benchmark.reproduce"], "the graph reads the package"
    assert circle(graph) is None, " -> ".join(circle(graph))


def test_the_circle_check_sees_a_circle():
    assert circle({"a": ["b"], "b": ["c"], "c": ["a"]}) == ["a", "b", "c", "a"]
    assert circle({"a": ["b"], "b": [], "c": ["b"]}) is None


def test_benchmark_modules_edit_no_import_path():
    """Each module imports the package by its name (installed by requirements.txt), not by editing sys.path."""
    wrong = [
        str(p.relative_to(ROOT))
        for p in modules("benchmark").values()
        if "sys.path.insert" in p.read_text() or "sys.path.append" in p.read_text()
    ]
    assert wrong == [os.path.join("benchmark", "runner.py")], wrong  # load_script: a checkout's script by its path
