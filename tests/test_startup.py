"""Start-up: ``import umereg`` and ``umereg --help`` stay light; ``umereg warmup`` exists.

Module checks rather than timings (the machine is often loaded); the one timing bound is
generous.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

HEAVY = ("torch", "numba", "scipy", "numpy", "pydantic", "rich", "umereg.pipeline", "umereg.api")
COMMANDS = ("register", "demo", "bench", "compare", "make-benchmark", "sem", "simulate", "train", "warmup", "bench-speed")


def _loaded_after(code: str) -> set[str]:
    """Which of HEAVY are in sys.modules after running ``code`` in a fresh interpreter."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return set(json.loads(r.stdout.strip().splitlines()[-1]))


def test_import_umereg_is_light():
    assert _loaded_after("import umereg") == set()


def test_lazy_public_names_resolve():
    import umereg

    assert set(umereg.__all__) <= set(dir(umereg))
    from umereg import InputError, UmeregError, preset, register  # noqa: F401

    assert issubclass(InputError, UmeregError)
    assert callable(register) and umereg.register is register
    with pytest.raises(AttributeError):
        umereg.no_such_name  # noqa: B018


def test_cli_import_is_light():
    # typer brings its own dependencies (pydantic for sub-command parsing); ours must not
    loaded = _loaded_after("import umereg.cli")
    assert not loaded & {"torch", "numba", "scipy", "numpy", "rich", "umereg.pipeline", "umereg.api"}, loaded


def test_help_lists_every_command():
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "umereg", "--help"], capture_output=True, text=True, timeout=120)
    elapsed = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    for command in COMMANDS:
        assert f"  {command} " in r.stdout, (command, r.stdout)
    assert elapsed < 1.5  # typically 0.1-0.3 s; generous for a loaded machine


@pytest.mark.parametrize("command", ["warmup", "register"])
def test_command_help(command):
    r = subprocess.run([sys.executable, "-m", "umereg", command, "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Usage" in r.stdout


def test_preset_names_in_help_match_config():
    from umereg.cli.app import PRESET_NAMES
    from umereg.config import PRESETS

    assert tuple(PRESETS) == PRESET_NAMES


def test_warmup_finds_every_kernel_module():
    """Every module with an ``@nb.njit`` / ``@numba.jit`` line is found by the warm-up's scan."""
    import re
    from pathlib import Path

    import umereg
    from umereg.warmup import kernel_modules

    decorator = re.compile(r"^\s*@(nb|numba)\.n?jit", re.MULTILINE)
    root = Path(umereg.__file__).parent
    expected = set()
    for path in root.rglob("*.py"):
        if decorator.search(path.read_text(encoding="utf-8")):
            parts = path.relative_to(root.parent).with_suffix("").parts
            expected.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    assert {"umereg.geometry", "umereg.selection", "umereg.ume.descriptors"} <= expected
    assert expected == set(kernel_modules())
