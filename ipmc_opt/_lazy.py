"""Lazy package namespaces (PEP 562 style) shared by the four packages' ``__init__``.

A package lists which submodule defines each public name; `lazy_package`
turns it into a module that imports that submodule on first use of the name,
so ``ipmc --help`` or ``ipmc identify`` do not pay for modules they never
touch (cvxpy, osqp, scipy, CasADi...).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any, Mapping, Sequence


class _LazyPackage(types.ModuleType):
    """Package module that resolves public names and submodules on first access."""

    def __getattr__(self, name: str) -> Any:
        exports = self.__dict__.get("_EXPORTS", {})
        module = exports.get(name)
        if module is None:
            if name in self.__dict__.get("_SUBMODULES", ()):
                return importlib.import_module(f"{self.__name__}.{name}")
            raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, self.__name__), name)
        self.__dict__[name] = value
        return value

    def __dir__(self) -> list[str]:
        return sorted(set(self.__dict__) | set(self.__dict__.get("_EXPORTS", {})))

    def __setattr__(self, name: str, value: Any) -> None:
        # Importing a submodule such as ``closed_loop`` sets the package attribute of that
        # name to the module; the public name is the function, so take it from the module.
        exports = self.__dict__.get("_EXPORTS", {})
        if isinstance(value, types.ModuleType) and exports.get(name) == "." + name and hasattr(value, name):
            value = getattr(value, name)
        super().__setattr__(name, value)


def lazy_package(name: str, exports: Mapping[str, str], submodules: Sequence[str]) -> None:
    """Make the package ``name`` lazy.

    Parameters
    ----------
    name : str
        The package's ``__name__``.
    exports : mapping
        Public name -> relative submodule that defines it (``".model"``).
    submodules : sequence of str
        Submodules reachable as attributes of the package.
    """
    module = sys.modules[name]
    module.__dict__["_EXPORTS"] = dict(exports)
    module.__dict__["_SUBMODULES"] = tuple(submodules)
    module.__class__ = _LazyPackage
