"""
Startup hook (imported by ``sb3_speq_zoo.pth``): registers SPEQ with RL Zoo right after ``rl_zoo3``
is imported, so ``rl_zoo3 train --algo speq`` works as written. Imports nothing heavy at interpreter
start-up and does nothing when ``rl_zoo3`` is never imported. Disable with ``SB3_SPEQ_NO_ZOO_HOOK=1``.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
from types import ModuleType
from typing import Any


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: Any, target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname != "rl_zoo3":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        loader = spec.loader
        exec_module = loader.exec_module

        def exec_then_register(module: ModuleType) -> None:
            exec_module(module)
            try:
                from sb3_speq.zoo import register

                register()
            except Exception as error:  # never break rl_zoo3 itself
                print(f"sb3-speq: could not register SPEQ with RL Zoo: {error!r}", file=sys.stderr)

        loader.exec_module = exec_then_register  # type: ignore[method-assign]
        return spec


def install() -> None:
    if os.environ.get("SB3_SPEQ_NO_ZOO_HOOK") or "rl_zoo3" in sys.modules:
        return
    if not any(isinstance(finder, _RegisterAfterImport) for finder in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterImport())


install()
