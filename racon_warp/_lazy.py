"""Packages whose public names load on first use, so that importing a package for one light
submodule (a ``cli`` module building the parser) does not import Warp, torch or Newton."""

from __future__ import annotations

import importlib
import sys


def lazy_exports(package: str, exports: dict[str, str]):
    """A module ``__getattr__`` (PEP 562) for ``package``: ``exports`` maps each public name to
    the submodule that defines it, imported when the name is first used."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        # cache it: also where the name is its submodule's too (``evaluation.evaluate``), whose
        # import has just bound the package attribute to the submodule
        setattr(sys.modules[package], name, value)
        return value

    return __getattr__
