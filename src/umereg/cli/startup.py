"""Process start-up and shut-down costs of short commands (``umereg register``).

Three costs that are not the registration's, measured on the 2-core machine
(docs/timings.md, "Command line"):

- **numba imports all of ``scipy.linalg`` to check for BLAS.** The first numba kernel of a
  process loads numba's lowering registries, one of which runs
  ``import scipy.linalg.cython_blas`` only to learn that BLAS exists. That executes
  ``scipy/linalg/__init__.py`` (its array-API layer clones NumPy's namespace, which imports
  ``numpy.f2py``): 0.13-0.3 s, for a process whose kernels call no BLAS.
  :func:`load_cython_blas_alone` loads just that extension module (it needs nothing from
  ``scipy.linalg``), so numba's check succeeds without the package.
- **numba loads its whole compiler to load a cached kernel.** The first cached kernel of a
  process calls ``target_context.refresh()``: it imports and installs every lowering and
  typing registry (unicode, typed containers, random, linalg, ...; ~50 modules) that only
  *compiling* needs - a cached kernel is machine code already. :func:`light_cached_loads`
  makes the disk-cache load initialise only what loaded code calls (numba's runtime, NRT;
  a kernel whose cached state needs more, such as string hashing, imports it while it is
  unpickled); a kernel that is not in the cache still compiles normally, because numba's
  compiler refreshes both contexts itself before it compiles.
- **Python's last garbage collection** walks the ~130 000 objects that numpy, numba and
  the pipeline leave behind: 0.2-0.3 s after the answer is printed. ``umereg.cli.main``
  freezes them (``gc.freeze``) on the way out, so that collection has nothing to walk.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys


def load_cython_blas_alone() -> bool:
    """Load ``scipy.linalg.cython_blas`` without running ``scipy.linalg``'s package import.

    For short commands only, before their first numba kernel. A later ``import scipy.linalg``
    still runs the full package normally and finds this module in ``sys.modules``; the one
    difference is that ``scipy.linalg.cython_blas`` is then not bound as an attribute of the
    package (``import scipy.linalg.cython_blas`` and ``from scipy.linalg import cython_blas``
    both still work). Returns whether it loaded it; does nothing (False) when
    ``scipy.linalg`` is already imported or scipy's layout is not the expected one.
    """
    name = "scipy.linalg.cython_blas"
    if "scipy.linalg" in sys.modules or name in sys.modules:
        return False
    try:
        scipy_spec = importlib.util.find_spec("scipy")  # finds, does not import
        if scipy_spec is None or not scipy_spec.submodule_search_locations:
            return False
        linalg_dirs = [f"{d}/linalg" for d in scipy_spec.submodule_search_locations]
        spec = importlib.machinery.PathFinder.find_spec(name, linalg_dirs)
        if spec is None or not isinstance(spec.loader, importlib.machinery.ExtensionFileLoader):
            return False
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    except Exception:  # any surprise: leave it to numba's own import
        sys.modules.pop(name, None)
        return False
    return True


def light_cached_loads() -> bool:
    """Make numba's disk-cache loads skip the full registry refresh (module docstring).

    For short commands only, before their first numba kernel; process-wide and idempotent.
    The refresh a real compilation needs still happens (``numba.core.compiler`` refreshes
    the typing and target contexts before compiling), and a load that fails the light way
    is retried the normal way. Returns whether it installed the light path (False when
    numba's layout is not the expected one).
    """
    try:
        from numba.core import caching
        from numba.core.runtime import rtsys
    except Exception:  # another numba: leave it alone
        return False
    cache = caching.Cache
    if getattr(cache.load_overload, "_umereg_light", False):
        return True
    if not (hasattr(cache, "_load_overload") and hasattr(cache, "_guard_against_spurious_io_errors")):
        return False
    full = cache.load_overload

    def load_overload(self, sig, target_context):
        try:
            rtsys.initialize(target_context)  # NRT: what loaded code calls to allocate
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)
        except Exception:
            return full(self, sig, target_context)

    load_overload._umereg_light = True  # type: ignore[attr-defined]
    cache.load_overload = load_overload
    return True
