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
