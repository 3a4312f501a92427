"""Old import paths (before the dem/ and service/ layout) kept for one release.

``install(aliases)`` registers a finder that answers an old module name with a proxy module
forwarding every attribute to the module at the new path, so ``import micro_worker.relax``
still works and warns with a :class:`DeprecationWarning` attributed to the importing line.
A proxy, not the new module itself: the new module keeps its own name and spec, and where
the package's public API has a function of the old module's name (``micro_worker.relax``),
calling the proxy calls that function, so ``from micro_worker import relax`` stays callable
after old code has imported the old module. The tables live in the packages' ``__init__``
files and in the README's changelog.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings


class LegacyModule(types.ModuleType):
    """A module at an old path: attributes come from the new module (``extra``: names that
    moved elsewhere, ``{name: module}``); calling it calls the new module's function of the
    same name as the old module."""

    def __init__(self, name: str, target: str, extra: dict[str, str]):
        super().__init__(name)
        self.__dict__["_target"] = target
        self.__dict__["_extra"] = extra

    def __getattr__(self, attr):
        module = self.__dict__["_extra"].get(attr, self.__dict__["_target"])
        return getattr(importlib.import_module(module), attr)

    def __dir__(self):
        return sorted(set(dir(importlib.import_module(self._target))) | set(self._extra))

    def __call__(self, *args, **kwargs):
        function = getattr(importlib.import_module(self._target), self.__name__.rsplit(".")[-1])
        return function(*args, **kwargs)


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str, new: str, extra: dict[str, str]):
        self.old = old
        self.new = new
        self.extra = extra

    def create_module(self, spec):
        warnings.warn(
            f"{self.old} moved to {self.new}; the old path goes away in the next release",
            DeprecationWarning,
            # 2: the importing line (warnings skips importlib's own frames when it counts)
            stacklevel=2,
        )
        return LegacyModule(self.old, self.new, self.extra)

    def exec_module(self, module):
        """The proxy needs no code: it forwards to the new module."""


class ModuleAliases(importlib.abc.MetaPathFinder):
    """A meta-path finder that maps old module names to their new homes."""

    def __init__(self):
        self.aliases: dict[str, tuple[str, dict[str, str]]] = {}

    def find_spec(self, fullname, path=None, target=None):
        entry = self.aliases.get(fullname)
        if entry is None:
            return None
        new, extra = entry
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new, extra))


def install(aliases: dict[str, str], extra: dict[str, dict[str, str]] | None = None) -> None:
    """Register ``aliases`` (old → new module name) once per interpreter; ``extra[old]``
    maps names of the old module that moved to another module than ``aliases[old]``."""
    extra = extra or {}
    finder = next((f for f in sys.meta_path if isinstance(f, ModuleAliases)), None)
    if finder is None:
        finder = ModuleAliases()
        sys.meta_path.append(finder)
    for old, new in aliases.items():
        finder.aliases[old] = (new, dict(extra.get(old, {})))
