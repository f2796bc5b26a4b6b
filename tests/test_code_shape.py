"""The code's shape, as issue 30 set it: rooms a reader can take in.

No module of the package over 600 lines, no function over 80, ``GameSession`` (what is left of
the app once its game, overlays, settings and Watch got rooms) under 350, and the session never
probes its backend with ``hasattr``: the ``Backend`` protocol declares what it reads.
"""

from __future__ import annotations

import ast
from pathlib import Path

from test_imports import PACKAGE

MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80
MAX_GAME_SESSION_LINES = 350


def long_files(root: Path, limit: int = MAX_FILE_LINES) -> dict[str, int]:
    """Every ``.py`` file under ``root`` with more than ``limit`` lines, by its path."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        lines = len(path.read_text().splitlines())
        if lines > limit:
            out[str(path.relative_to(root.parent))] = lines
    return out


def long_functions(root: Path, limit: int = MAX_FUNCTION_LINES) -> dict[str, int]:
    """Every function (methods and nested ones included) over ``limit`` lines, decorators not counted."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > limit:
                    out[f"{path.relative_to(root.parent)}:{node.lineno} {node.name}"] = lines
    return out


def class_lines(path: Path, name: str) -> int:
    (node,) = [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef) and n.name == name]
    return node.end_lineno - node.lineno + 1


def test_no_module_over_600_lines_and_no_function_over_80() -> None:
    assert long_files(PACKAGE) == {}
    assert long_functions(PACKAGE) == {}


def test_game_session_is_wiring_under_350_lines() -> None:
    assert class_lines(PACKAGE / "app" / "session.py", "GameSession") < MAX_GAME_SESSION_LINES


def test_no_module_probes_its_backend_with_hasattr() -> None:
    offenders = [str(p.relative_to(PACKAGE.parent)) for p in sorted(PACKAGE.rglob("*.py"))
                 if "hasattr(self.backend" in p.read_text()]
    assert offenders == []


def test_the_shape_checks_see_a_long_file_and_a_long_function(tmp_path: Path) -> None:
    """Guards the tests above: the walkers do report what they look for."""
    body = "\n".join(f"    x{i} = {i}" for i in range(81))
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "big.py").write_text("def big():\n" + body + "\n" + "\n" * 520)
    assert long_files(tmp_path / "pkg") == {"pkg/big.py": 602}
    assert long_functions(tmp_path / "pkg") == {"pkg/big.py:1 big": 82}
    assert long_functions(tmp_path / "pkg", limit=82) == {}
