"""The library's shape (docs/architecture.md), read from its source: imports go one way only
(core <- experiment <- learner and cli), the registry and the errors sit at the bottom, no
import cycle, and no function a reader has to scroll through (issue 16)."""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "minivitrl"
# Which rooms each room may import from; the package's face (__init__, __main__, cli) may import all.
ALLOWED = {"core": {"core"}, "experiment": {"core", "experiment"}, "learner": {"core", "experiment", "learner"},
           "checks": {"core", "experiment", "learner", "checks"}}
BOTTOM = {"minivitrl.errors": set(), "minivitrl.methods": {"minivitrl.errors"}}
FACE = {"minivitrl", "minivitrl.__main__", "minivitrl.cli"}


def modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("minivitrl", *path.relative_to(PACKAGE).with_suffix("").parts)
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def room(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) >= 2 and parts[1] in ("experiment", "learner", "checks") else "core"


def imports(name: str, path: Path, top_level_only: bool = False) -> set[str]:
    """The minivitrl modules `name` imports (relative imports resolved; in functions too,
    unless `top_level_only`)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    known, out = modules(), set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:  # `from . import stats` names a module
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in known else target)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m == "minivitrl" or m.startswith("minivitrl.")} - {name}


def test_imports_go_one_way_only():
    wrong = []
    for name, path in modules().items():
        if name in FACE:
            continue
        for target in imports(name, path):
            if target in FACE or room(target) not in ALLOWED[room(name)]:
                wrong.append(f"{name} imports {target}")
    assert not wrong, "imports that run back up the layers: " + "; ".join(sorted(wrong))


@pytest.mark.parametrize("name", sorted(BOTTOM))
def test_the_registry_and_the_errors_import_nothing_of_ours_above_them(name):
    assert imports(name, modules()[name]) <= BOTTOM[name]


def test_no_import_cycle():
    graph = {n: imports(n, p, top_level_only=True) & set(modules()) for n, p in modules().items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: finished

    def visit(n, path):
        state[n] = 1
        for m in sorted(graph[n]):
            if m == "minivitrl" or m in FACE:
                continue
            if state.get(m) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(m):] + [m]))
            if m not in state:
                visit(m, path + [m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])


def test_no_library_function_is_over_60_lines():
    long = []
    for name, path in modules().items():
        if room(name) == "checks":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 60:
                long.append(f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines")
    assert not long, long


def test_the_rooms_are_reachable_by_their_short_names():
    import minivitrl as mv
    from minivitrl import report, widgets  # the lessons' spelling

    assert mv.sweep.__name__ == "minivitrl.experiment.sweep"
    assert report.__name__ == "minivitrl.experiment.report" and widgets.__name__ == "minivitrl.learner.widgets"
    with pytest.raises(AttributeError, match="no attribute 'trainer'"):
        mv.trainer
