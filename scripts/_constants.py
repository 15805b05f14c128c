"""Benchmarks try other values of a stage's tuned constants (UPPER_CASE module constants, read at
call time) the way tests do, by setting them on the module whose code reads them."""
from __future__ import annotations

import importlib
from typing import Sequence


def set_constant(modules: Sequence[str], name: str, value) -> str:
    """Set constant ``name`` on the first of ``modules`` that defines it; returns that module's name.
    Raises ``SystemExit`` naming the modules when none does."""
    for module_name in modules:
        module = importlib.import_module(module_name)
        if hasattr(module, name):
            setattr(module, name, value)
            return module_name
    raise SystemExit(f"no constant {name} in {', '.join(modules)}")
