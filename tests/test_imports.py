"""What importing the package costs, and that its modules import one another without circles."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "jenga_viz"
HEAVY = ("gymnasium", "pettingzoo", "torch", "pybullet", "viser")


def _loaded_after(statement: str) -> list[str]:
    """The heavy modules in ``sys.modules`` after running ``statement`` in a fresh interpreter."""
    code = f"import sys\n{statement}\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


@pytest.mark.parametrize("statement", ["import jenga_viz.tower", "import jenga_viz", "import jenga_viz.batched",
                                       "import jenga_viz.solver", "from jenga_viz import Tower"])
def test_the_rules_load_without_the_heavy_libraries(statement: str) -> None:
    assert _loaded_after(statement) == []


def test_the_check_sees_a_heavy_import() -> None:
    """Guards the test above: the subprocess does report what it loaded."""
    assert _loaded_after("import jenga_viz.envs") == ["gymnasium", "pettingzoo"]


@pytest.mark.parametrize("statement", [
    "import gymnasium, jenga_viz",                    # the README's order
    "import jenga_viz.envs, gymnasium",
    "import gymnasium",                               # gymnasium's own "module:id" form, below
])
def test_gymnasium_make_works_as_the_readme_shows(statement: str) -> None:
    env_id = "jenga_viz.envs:jenga_viz/Jenga-v0" if statement == "import gymnasium" else "jenga_viz/Jenga-v0"
    code = (f"{statement}\nenv = gymnasium.make({env_id!r}, levels=18, observation='direction', "
            "render_mode='ansi')\nobs, info = env.reset(seed=0, options={'layout': '001 111 011 010 101'})\n"
            "print(obs.shape, int(info['action_mask'].sum()))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["(2,", "52,", "3)", "5"]  # 5 legal moves in the seed's Figure 1


def test_the_lazy_attributes_are_the_environments() -> None:
    import jenga_viz
    from jenga_viz import envs

    assert jenga_viz.JengaEnv is envs.JengaEnv and jenga_viz.versus_env is envs.versus_env
    with pytest.raises(AttributeError):
        jenga_viz.no_such_thing  # noqa: B018


# --- the import graph ----------------------------------------------------------------------

def _module_name(path: Path, base: Path) -> str:
    parts = list(path.relative_to(base).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package modules it imports, from every import statement in its source
    (top level, inside functions and under ``if TYPE_CHECKING:`` alike), read with ``ast``."""
    files = {_module_name(p, root.parent): p for p in root.rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(filter(None, (resolve(a.name) for a in node.names)))
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the module's own package upwards
                    base = module if path.name == "__init__.py" else module.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        base = base.rpartition(".")[0]
                    target = f"{base}.{node.module}" if node.module else base
                else:
                    target = node.module or ""
                for alias in node.names:  # `from pkg import module` names a module
                    found = resolve(f"{target}.{alias.name}")
                    deps.add(found if found and found != resolve(target) else resolve(target) or "")
        deps.discard(module)
        deps.discard("")
        graph[module] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_imports_without_circles() -> None:
    assert cycles(import_graph()) == [], "import circles (lazy and TYPE_CHECKING imports count)"


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every package module ``start`` imports, directly or through others (``start`` included)."""
    seen, todo = {start}, [start]
    while todo:
        for dep in graph.get(todo.pop(), ()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def imports_of(module: str, root: Path = PACKAGE) -> set[str]:
    """The top-level names of everything ``module``'s source imports (package and third party)."""
    path = root.parent / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = root.parent / module.replace(".", "/") / "__init__.py"
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_the_layers_point_one_way() -> None:
    """The rules import nothing of the package; the agent never imports the app; the tab's game
    (app/game.py) is plain Python: neither it nor anything it imports, however lazily, imports viser."""
    graph = import_graph()
    assert graph["jenga_viz.tower"] == set()
    agent_to_app = {m: sorted(d for d in deps if d.startswith("jenga_viz.app"))
                    for m, deps in graph.items() if m.startswith("jenga_viz.agent")}
    assert {m: d for m, d in agent_to_app.items() if d} == {}
    closure = reachable(graph, "jenga_viz.app.game")
    assert "jenga_viz.app.session" not in closure and "jenga_viz.app.scene" not in closure
    assert sorted(m for m in closure if "viser" in imports_of(m)) == []
    # ... and at run time: importing it loads no viser.
    assert "viser" not in _loaded_after("import jenga_viz.app.game")


def test_the_layer_checks_see_what_they_look_for() -> None:
    """Guards the test above: the walkers do find an app import and a viser import."""
    graph = import_graph()
    assert "jenga_viz.app.game" in reachable(graph, "jenga_viz.app.session")
    assert "viser" in imports_of("jenga_viz.app.server")  # a lazy import, inside JengaApp.start
    assert "jenga_viz.tower" in graph["jenga_viz.envs"]


def test_the_walker_finds_a_circle_through_a_type_checking_import(tmp_path: Path) -> None:
    """Guards the test above: lazy and ``TYPE_CHECKING`` imports count, and a circle is reported."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg import b\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.c import C\n")
    (pkg / "c.py").write_text("def f():\n    from . import a\n")
    graph = import_graph(pkg)
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.c"} and graph["pkg.c"] == {"pkg.a"}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.c"]]
