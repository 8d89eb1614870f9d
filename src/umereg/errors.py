"""Exceptions raised by umereg.

Every error a user can cause (bad file, bad cloud, bad option) is an ``UmeregError``:
the CLI prints its message on one line and exits non-zero, never a traceback.
"""


class UmeregError(Exception):
    """Base class of every error umereg raises on purpose."""


class InputError(UmeregError, ValueError):
    """The input (file, array or option) cannot be used: the message says why."""


class DegenerateInputError(InputError):
    """The cloud is valid data but has too little structure to register (too few points,
    all points on a line or a plane patch smaller than a neighbourhood, ...)."""


class MissingDependencyError(UmeregError, ImportError):
    """An optional dependency (an extra of the package) is not installed."""


TORCH_HINT = (
    "pip install 'umereg[torch]' (it pins torch==2.13.0; for a CPU-only machine take the CPU wheel: "
    "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu)"
)


def torch_available() -> bool:
    """Whether torch can be imported (without importing it)."""
    import importlib.util
    import sys

    if "torch" in sys.modules:
        return sys.modules["torch"] is not None
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):
        return False


def require_torch(purpose: str):
    """``import torch`` for ``purpose``, or a :class:`MissingDependencyError` saying how to get it."""
    try:
        import torch
    except ImportError as e:
        raise MissingDependencyError(f"{purpose} needs PyTorch, which is not installed: {TORCH_HINT}") from e
    return torch
