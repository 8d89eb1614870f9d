"""umereg: robust global registration of 3-D point clouds with UMERegRobust.

>>> import umereg
>>> result = umereg.register("source.pcd", "target.pcd", preset="outdoor")
>>> result.T_target_source  # 4x4, maps source points into the target frame

``import umereg`` is cheap: the public names below are imported on first use (PEP 562
module ``__getattr__``), so torch, numba and scipy load only when a registration needs
them. ``from umereg import register`` works as usual.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it (imported on first attribute access)
_LAZY: dict[str, str] = {
    "register": "umereg.api",
    "preset": "umereg.config",
    "Pipeline": "umereg.pipeline",
    "Registrar": "umereg.pipeline",
    "PreparedCloud": "umereg.pipeline",
    "RegistrationConfig": "umereg.config",
    "RegistrationResult": "umereg.result",
    "UmeregError": "umereg.errors",
    "InputError": "umereg.errors",
    "DegenerateInputError": "umereg.errors",
}

__all__ = [
    "register",
    "preset",
    "Pipeline",
    "Registrar",
    "PreparedCloud",
    "RegistrationConfig",
    "RegistrationResult",
    "UmeregError",
    "InputError",
    "DegenerateInputError",
]

if TYPE_CHECKING:  # static analysers and IDEs see the real names
    from umereg.api import register
    from umereg.config import RegistrationConfig, preset
    from umereg.errors import DegenerateInputError, InputError, UmeregError
    from umereg.pipeline import Pipeline, PreparedCloud, Registrar
    from umereg.result import RegistrationResult


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'umereg' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
