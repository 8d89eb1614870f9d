"""What the CPU runs natively, read without importing torch.

``native_bf16()`` tells whether bf16 GEMMs run in hardware (AVX512-BF16 or AMX): there a
bf16 GEMM is several times the fp32 rate; elsewhere torch emulates bf16 and the same GEMM
is ~50x *slower* than NumPy's fp32 one (measured here on an AVX2-only EPYC: a 10 000 x
10 000 d_pF search 0.73 s in fp32, 44 s in bf16). ``matching.precision = "auto"`` asks it.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def _cpuinfo_flags(path: Path = Path("/proc/cpuinfo")) -> set[str] | None:
    """The CPU flags of the first processor in ``path`` (Linux), or None when unreadable."""
    try:
        text = path.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return None


def torch_cpu_bf16(torch) -> bool:
    """torch's own probes of this CPU (AMX tiles, AVX512-BF16); False where they are missing."""
    for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(getattr(torch, "cpu", None), name, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except Exception:  # noqa: BLE001 - a failing probe means "not known to be native"
                pass
    return False


@functools.lru_cache(maxsize=1)
def native_bf16() -> bool:
    """Whether this CPU has native bf16 GEMMs (AVX512-BF16 or AMX-BF16)."""
    flags = _cpuinfo_flags()
    if flags is not None:
        return any(f in flags for f in _BF16_FLAGS)
    torch = sys.modules.get("torch")  # elsewhere (macOS, Windows) ask torch, if it is loaded already
    return torch_cpu_bf16(torch) if torch is not None else False
