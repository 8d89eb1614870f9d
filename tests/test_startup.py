"""Start-up: ``import umereg`` and ``umereg --help`` stay light; ``umereg warmup`` exists.

Module checks rather than timings (the machine is often loaded); the one timing bound is
generous.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

HEAVY = ("torch", "numba", "scipy", "numpy", "pydantic", "rich", "umereg.pipeline", "umereg.api")
COMMANDS = ("register", "demo", "bench", "compare", "make-benchmark", "sem", "simulate", "train", "warmup", "bench-speed",
            "bench-kitti-pairs", "bench-scaling")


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


def _run_probe(code: str) -> dict:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_cython_blas_alone_keeps_numba_and_scipy_working():
    """The CLI's start-up shortcut: numba's BLAS check passes without scipy.linalg's package
    import, BLAS kernels still compile and run, and a later full import of scipy.linalg works."""
    out = _run_probe(
        "import json, sys\n"
        "from umereg.cli.startup import load_cython_blas_alone\n"
        "first = load_cython_blas_alone()\n"
        "import numba, numpy as np\n"
        "@numba.njit\n"
        "def dot(a, b):\n"
        "    return np.dot(a, b)\n"
        "d = float(dot(np.arange(3.0), np.arange(3.0)))\n"
        "after_kernel = 'scipy.linalg' in sys.modules\n"
        "import scipy.linalg\n"
        "from scipy.linalg import cython_blas\n"
        "s = [round(v, 9) for v in scipy.linalg.svd(np.diag([3.0, 2.0]), compute_uv=False)]\n"
        "print(json.dumps({'first': first, 'again': load_cython_blas_alone(), 'dot': d,\n"
        "                  'linalg_after_kernel': after_kernel, 'svd': s,\n"
        "                  'same_module': cython_blas is sys.modules['scipy.linalg.cython_blas']}))\n"
    )
    assert out == {"first": True, "again": False, "dot": 5.0, "linalg_after_kernel": False,
                   "svd": [3.0, 2.0], "same_module": True}


def test_cython_blas_alone_is_a_no_op_once_scipy_linalg_is_imported():
    out = _run_probe(
        "import json, scipy.linalg\n"
        "from umereg.cli.startup import load_cython_blas_alone\n"
        "print(json.dumps({'loaded': load_cython_blas_alone()}))\n"
    )
    assert out == {"loaded": False}


_LIGHT_KERNELS = """
import numba, numpy as np

@numba.njit(cache=True, parallel=True)
def psum(a):
    s = 0.0
    for i in numba.prange(a.shape[0]):
        s += a[i] * 2.0
    return s

@numba.njit(cache=True)
def strhash(s):
    return hash(s + "!")  # a string made in the kernel: hashed with the process's hash secret

@numba.njit(cache=True)
def grow(n):
    out = np.empty(0)
    for k in range(n):
        out = np.append(out, np.sqrt(k))
    return out

@numba.njit(cache=True)
def rand(seed):
    np.random.seed(seed)
    return np.random.random()
"""


def test_light_cached_loads_load_and_compile_correctly(tmp_path):
    """numba's disk-cache loads without the registry refresh (umereg.cli.startup): a fresh
    process compiles kernels (parallel, string hashing, NRT allocation, random) with the
    light path installed, a second one loads them from the cache through it; both answer
    as numba does without it."""
    (tmp_path / "lightmod.py").write_text(_LIGHT_KERNELS)
    probe = (
        "import json, sys\n"
        f"sys.path.insert(0, {str(tmp_path)!r})\n"
        "from umereg.cli.startup import light_cached_loads\n"
        "light = light_cached_loads() if sys.argv[1] == 'light' else None\n"
        "import numpy as np, lightmod\n"
        "out = {'light': light, 'again': light_cached_loads() if light else None,\n"
        "       'psum': lightmod.psum(np.arange(1000.0)), 'hash_ok': lightmod.strhash('umereg') == hash('umereg!'),\n"
        "       'grow': float(lightmod.grow(5).sum()), 'rand': lightmod.rand(3)}\n"
        "out['hits'] = sum(sum(f.stats.cache_hits.values()) for f in (lightmod.psum, lightmod.strhash, lightmod.grow,\n"
        "                                                             lightmod.rand))\n"
        "print(json.dumps(out))\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONHASHSEED="7")

    def run(mode: str) -> dict:
        r = subprocess.run([sys.executable, "-c", probe, mode], capture_output=True, text=True, timeout=300, env=env)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.strip().splitlines()[-1])

    compiled, loaded, plain = run("light"), run("light"), run("full")
    assert compiled["hits"] == 0 and loaded["hits"] == 4 and plain["hits"] == 4
    assert compiled["light"] is True and compiled["again"] is True and plain["light"] is None
    for out in (compiled, loaded, plain):
        assert out["psum"] == 999_000.0 and out["hash_ok"] is True
        assert out["grow"] == pytest.approx(sum(k ** 0.5 for k in range(5)), rel=1e-12)
        assert out["rand"] == plain["rand"]


def test_register_command_skips_scipy_linalg_and_freezes_gc(tmp_path):
    """``umereg register`` end to end in one interpreter: the answer, no scipy.linalg package
    import on the way (numba's BLAS check is the only one on this path), and the objects left
    behind frozen for the exit (umereg.cli.startup)."""
    import numpy as np

    from scenes import sample_scene
    from umereg.io import write_ply

    rng = np.random.default_rng(3)
    cloud = sample_scene(rng, 20_000)
    write_ply(tmp_path / "a.ply", cloud)
    write_ply(tmp_path / "b.ply", cloud)
    out = _run_probe(
        "import contextlib, gc, io, json, sys\n"
        "from umereg.cli import main\n"
        f"sys.argv = ['umereg', 'register', {str(tmp_path / 'a.ply')!r}, {str(tmp_path / 'b.ply')!r}, '--json',\n"
        "            '--coloring', 'geometric', '--set', 'sem.method=voxel']\n"
        "buf = io.StringIO()\n"
        "with contextlib.redirect_stdout(buf):\n"
        "    try:\n"
        "        main()\n"
        "    except SystemExit as e:\n"
        "        code = e.code\n"
        "r = json.loads(buf.getvalue())\n"
        "print(json.dumps({'code': code, 't': r['transform'][0][3], 'linalg': 'scipy.linalg' in sys.modules,\n"
        "                  'frozen': gc.get_freeze_count()}))\n"
    )
    assert out["code"] in (0, None)
    assert abs(out["t"]) < 0.05  # the cloud against itself
    assert out["linalg"] is False
    assert out["frozen"] > 10_000


def test_warmup_byte_compiles_stale_modules():
    """``umereg warmup`` writes the package's .pyc files itself (imports do not where
    PYTHONDONTWRITEBYTECODE is set), only for modules whose .pyc is missing or stale."""
    import importlib.util
    from pathlib import Path

    import umereg.result
    from umereg.warmup import _pyc_current, compile_bytecode

    compile_bytecode()
    source = Path(umereg.result.__file__)
    cached = Path(importlib.util.cache_from_source(str(source)))
    assert _pyc_current(source, cached)
    cached.unlink()
    assert not _pyc_current(source, cached)
    assert compile_bytecode() == 1
    assert _pyc_current(source, cached)
    assert compile_bytecode() == 0
    header = bytearray(cached.read_bytes())
    header[8] ^= 1  # a .pyc of another source mtime: stale
    cached.write_bytes(bytes(header))
    assert not _pyc_current(source, cached)
    assert compile_bytecode() == 1
