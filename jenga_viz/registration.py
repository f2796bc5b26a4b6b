"""Gymnasium learns of ``jenga_viz/Jenga-v0`` whichever of the two is imported first.

Gymnasium 1.x reads no plugin entry points, so a package registers its environments when it
is imported (as minigrid and ale_py do). ``import jenga_viz`` stays light, though: it loads the
rules only, not gymnasium (docs/envs.md, *Import time*). So :func:`register_on_import`, called
by ``jenga_viz/__init__.py``, does one of two things:

* gymnasium is imported already: register now (it costs nothing more);
* it is not: put a finder first on :data:`sys.meta_path` that waits for ``import gymnasium``
  (or of any of its submodules, which imports the package first), lets gymnasium's own
  finder and loader do the work, and registers right after gymnasium's ``__init__`` has run,
  then takes itself off the path.

The registration names its entry point as a string, so it imports neither
:mod:`jenga_viz.envs` nor pettingzoo; ``gymnasium.make`` imports them when it is called.
"""

from __future__ import annotations

import sys
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any, Sequence

__all__ = ["ENV_ID", "ENTRY_POINT", "register", "register_on_import"]

ENV_ID = "jenga_viz/Jenga-v0"
ENTRY_POINT = "jenga_viz.envs:JengaEnv"


def register(gymnasium: ModuleType) -> None:
    """Register :data:`ENV_ID` with this gymnasium module (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)


class _RegisteringLoader:
    """Gymnasium's own loader, and the registration once it has executed the package."""

    def __init__(self, loader: Any, finder: _GymnasiumFinder) -> None:
        self._loader = loader
        self._finder = finder

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)  # a failed import raises here and leaves the finder in place
        self._finder.remove()
        module.__loader__ = module.__spec__.loader = self._loader  # gymnasium as if we were never there
        register(module)

    def __getattr__(self, name: str) -> Any:  # get_resource_reader, get_source, is_package, ...
        return getattr(self._loader, name)


class _GymnasiumFinder:
    """A :data:`sys.meta_path` finder that answers only for ``gymnasium``, with the spec the
    other finders give and a loader that registers after gymnasium's own."""

    #: Marks the finder whichever copy of this module made it (``importlib.reload``).
    registers_jenga_viz = True

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        for finder in list(sys.meta_path):
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _RegisteringLoader(spec.loader, self)
                return spec
        return None  # not installed: the import fails as it would without us

    def remove(self) -> None:
        if self in sys.meta_path:
            sys.meta_path.remove(self)


def register_on_import() -> None:
    """Register now if gymnasium is loaded, else as soon as it is (see the module's docstring)."""
    gymnasium = sys.modules.get("gymnasium")
    if gymnasium is not None and hasattr(gymnasium, "register"):
        register(gymnasium)
    elif not any(getattr(f, "registers_jenga_viz", False) for f in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumFinder())
