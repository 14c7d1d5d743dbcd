"""
Metadata lives in setup.cfg. This file only ships the RL Zoo startup hook ``sb3_speq_zoo.pth``
(one line, ``import sb3_speq_zoo_hook``) to the root of site-packages, for wheel and editable installs.
"""

from pathlib import Path
from typing import Any

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.editable_wheel import editable_wheel

HOOK = "sb3_speq_zoo.pth"
HOOK_SOURCE = Path(__file__).parent / HOOK


class BuildPyWithHook(build_py):
    """Wheel installs: copy the hook to the root of the built tree."""

    def run(self) -> None:
        super().run()
        self.copy_file(str(HOOK_SOURCE), str(Path(self.build_lib) / HOOK))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib) / HOOK)]


class _StrategyWithHook:
    """Wraps setuptools' editable strategy to also write the hook into the editable wheel."""

    def __init__(self, strategy: Any):
        self.strategy = strategy

    def __enter__(self) -> "_StrategyWithHook":
        self.strategy.__enter__()
        return self

    def __exit__(self, *exc: Any) -> Any:
        return self.strategy.__exit__(*exc)

    def __call__(self, wheel: Any, files: list[str], mapping: dict[str, str]) -> None:
        self.strategy(wheel, files, mapping)
        wheel.writestr(HOOK, HOOK_SOURCE.read_text())


class EditableWheelWithHook(editable_wheel):
    """Editable installs (``pip install -e``): the same hook next to setuptools' own ``.pth``."""

    def _select_strategy(self, *args: Any, **kwargs: Any) -> Any:
        return _StrategyWithHook(super()._select_strategy(*args, **kwargs))


setup(cmdclass={"build_py": BuildPyWithHook, "editable_wheel": EditableWheelWithHook})
