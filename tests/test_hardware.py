"""Native bf16 detection, and `matching.precision = auto` taking fp32 where bf16 is emulated."""

import numpy as np
import pytest

import umereg.hardware as hw
from umereg.matching import match
from umereg.ume.distance import grassmann_bases, projection_vectors


def test_cpuinfo_flags_are_read(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16\n\nprocessor\t: 1\nflags\t: fpu\n")
    assert hw._cpuinfo_flags(f) == {"fpu", "sse2", "avx2", "avx512f", "avx512_bf16"}
    assert hw._cpuinfo_flags(tmp_path / "missing") is None
    (tmp_path / "odd").write_text("no flags here\n")
    assert hw._cpuinfo_flags(tmp_path / "odd") is None


@pytest.mark.parametrize("flags,native", [({"avx2", "fma"}, False), ({"avx512_bf16"}, True), ({"amx_bf16"}, True)])
def test_native_bf16_follows_the_flags(monkeypatch, flags, native):
    monkeypatch.setattr(hw, "_cpuinfo_flags", lambda path=None: flags)
    hw.native_bf16.cache_clear()
    try:
        assert hw.native_bf16() is native
    finally:
        hw.native_bf16.cache_clear()


def test_auto_precision_is_fp32_without_native_bf16(monkeypatch):
    # with no native bf16, auto must give the exact fp32 search (bf16 would be emulated: ~50x slower)
    import umereg.ume.distance as dist

    rng = np.random.default_rng(2)
    vs = projection_vectors(grassmann_bases(rng.normal(size=(60, 32, 4))))
    vt = projection_vectors(grassmann_bases(rng.normal(size=(50, 32, 4))))
    monkeypatch.setattr(hw, "native_bf16", lambda: False)
    called = []
    monkeypatch.setattr(dist, "_nearest_bf16", lambda *a, **k: called.append(1))
    i_s, i_t, d = match(vs, vt, n=20, precision="auto", bf16_min_pairs=1)
    assert not called and len(i_s) == 20
    exact = match(vs, vt, n=20, precision="fp32", bf16_min_pairs=1)
    np.testing.assert_array_equal(i_t, exact[1])
