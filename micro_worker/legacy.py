"""Old import paths (before the dem/ and service/ layout) kept for one release.

``install(aliases)`` registers a finder that answers an old module name with the module that
now lives at the new path, so ``import micro_worker.relax`` still works and warns once with a
:class:`DeprecationWarning`. The tables live in the packages' ``__init__`` files and in the
README's changelog.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str, new: str):
        self.old = old
        self.new = new

    def create_module(self, spec):
        warnings.warn(
            f"{self.old} moved to {self.new}; the old path goes away in the next release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self.new)

    def exec_module(self, module):
        """The target module is already executed by its own import."""


class ModuleAliases(importlib.abc.MetaPathFinder):
    """A meta-path finder that maps old module names to their new homes."""

    def __init__(self, aliases: dict[str, str]):
        self.aliases = dict(aliases)

    def find_spec(self, fullname, path=None, target=None):
        new = self.aliases.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new))


def install(aliases: dict[str, str]) -> None:
    """Register ``aliases`` (old → new module name) once per interpreter."""
    for finder in sys.meta_path:
        if isinstance(finder, ModuleAliases):
            finder.aliases.update(aliases)
            return
    sys.meta_path.append(ModuleAliases(aliases))
