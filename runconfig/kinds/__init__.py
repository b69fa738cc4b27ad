"""Adversary kinds, one file each (see :mod:`runconfig.kinds.base`); importing this package
declares, and so registers, every kind in this folder."""

from __future__ import annotations

import importlib
import pkgutil

from runconfig.kinds.base import (
    DEFAULT_KIND,
    HONEST,
    HONEST_COLOR,
    KINDS,
    OTHER_COLOR,
    Kind,
    color,
    kind_params,
)

__all__ = [
    "DEFAULT_KIND",
    "HONEST",
    "HONEST_COLOR",
    "KINDS",
    "OTHER_COLOR",
    "Kind",
    "color",
    "kind_params",
]

for _mod in pkgutil.iter_modules(__path__):
    if _mod.name != "base":
        importlib.import_module(f"{__name__}.{_mod.name}")
if DEFAULT_KIND not in KINDS:  # pragma: no cover - a broken checkout
    raise ImportError(f"the default adversary kind {DEFAULT_KIND!r} is not declared")
