"""umereg: robust global registration of 3-D point clouds with UMERegRobust.

>>> import umereg
>>> result = umereg.register("source.pcd", "target.pcd", preset="outdoor")
>>> result.T_target_source  # 4x4, maps source points into the target frame
"""

__version__ = "0.1.0"

from umereg.api import register  # noqa: E402
from umereg.config import RegistrationConfig, preset  # noqa: E402
from umereg.errors import DegenerateInputError, InputError, UmeregError  # noqa: E402
from umereg.pipeline import Pipeline  # noqa: E402
from umereg.result import RegistrationResult  # noqa: E402

__all__ = [
    "register",
    "preset",
    "Pipeline",
    "RegistrationConfig",
    "RegistrationResult",
    "UmeregError",
    "InputError",
    "DegenerateInputError",
]
