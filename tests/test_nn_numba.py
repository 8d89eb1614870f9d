"""The torch-free network engine: same features as the torch network, a safe weights reader,
and a registration path that never imports torch."""

from __future__ import annotations

import io
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from umereg.coloring.learned import LearnedColoring  # noqa: E402
from umereg.errors import InputError  # noqa: E402
from umereg.nn import NETWORKS, build_network, load_weights, read_weights, save_weights  # noqa: E402
from umereg.nn.forward_numba import NumbaResUNet, features_for_points_numba  # noqa: E402
from umereg.nn.inference import features_for_points  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "umereg" / "weights" / "outdoor.pt"


def _random_model(arch: str, seed: int):
    """A network with random weights *and* random BatchNorm statistics (eval mode)."""
    torch.manual_seed(seed)
    model = build_network(arch, out_dim=32)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith("running_mean"):
                t.normal_(0.0, 0.3)
            elif name.endswith("running_var"):
                t.uniform_(0.5, 2.0)
            elif name.endswith("norm.weight"):
                t.uniform_(0.5, 1.5)
            elif name.endswith("norm.bias"):
                t.normal_(0.0, 0.2)
    return model.eval()


def _surface_voxels(n: int, seed: int) -> np.ndarray:
    """Voxel coordinates of a few noisy planes and a cylinder, negative coordinates included."""
    rng = np.random.default_rng(seed)
    a = np.c_[rng.uniform(-40, 40, (n, 2)), rng.normal(-1.7, 0.05, n)]
    b = np.c_[rng.uniform(-40, 40, n), rng.normal(8.0, 0.05, n), rng.uniform(-2, 4, n)]
    t = rng.uniform(0, 2 * np.pi, n)
    c = np.c_[5 + np.cos(t), -6 + np.sin(t), rng.uniform(-2, 3, n)]
    return np.concatenate([a, b, c])


@pytest.mark.parametrize("arch", sorted(NETWORKS))
def test_numba_forward_equals_torch(arch, tmp_path):
    model = _random_model(arch, seed=3)
    path = tmp_path / "w.pt"
    save_weights(model, path, fp16=False, meta={"voxel_size": 0.3})
    net, meta = NumbaResUNet.from_file(path)
    assert meta["arch"] == arch and meta["voxel_size"] == 0.3
    pts = _surface_voxels(4000, seed=1)
    f_torch = features_for_points(model, pts, 0.3, bf16=False)
    f_numba = features_for_points_numba(net, pts, 0.3)
    assert f_numba.shape == f_torch.shape == (len(pts), 32)
    assert f_numba.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f_numba, axis=1), 1.0, atol=1e-5)
    assert np.abs(f_numba - f_torch).max() < 2e-4
    # deterministic: a second pass gives the same bits
    assert np.array_equal(features_for_points_numba(net, pts, 0.3), f_numba)


def test_numba_forward_on_the_shipped_weights_and_few_or_no_points():
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    model, _ = load_weights(SHIPPED)
    net, _ = NumbaResUNet.from_file(SHIPPED)
    pts = _surface_voxels(3000, seed=2)
    a = features_for_points(model, pts, 0.3, bf16=False)
    b = features_for_points_numba(net, pts, 0.3)
    assert np.min(np.sum(a * b, axis=1)) > 0.99999
    for n in (1, 2, 7):  # tiny clouds: every coarse level has a single voxel
        p = pts[:n]
        assert np.abs(features_for_points_numba(net, p, 0.3) - features_for_points(model, p, 0.3, bf16=False)).max() < 2e-4
    assert features_for_points_numba(net, np.zeros((0, 3)), 0.3).shape == (0, 32)


def test_weights_reader_matches_torch_load():
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    sd, meta = read_weights(SHIPPED)
    payload = torch.load(SHIPPED, map_location="cpu", weights_only=True)
    assert meta == payload["meta"]
    assert set(sd) == set(payload["state_dict"])
    for k, t in payload["state_dict"].items():
        assert sd[k].dtype == t.numpy().dtype, k
        assert np.array_equal(sd[k], t.numpy()), k


def _zip_with_pickle(path: Path, obj_bytes: bytes) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("w/data.pkl", obj_bytes)
        zf.writestr("w/version", "3\n")


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


@pytest.mark.parametrize("kind", ["foreign_global", "not_a_zip", "wrong_format", "truncated", "missing"])
def test_weights_reader_refuses_bad_files(kind, tmp_path):
    path = tmp_path / "w.pt"
    if kind == "foreign_global":
        _zip_with_pickle(path, pickle.dumps(_Evil(), protocol=2))
    elif kind == "not_a_zip":
        path.write_bytes(b"\x00" * 100)
    elif kind == "wrong_format":
        _zip_with_pickle(path, pickle.dumps({"format": "something-else", "state_dict": {}}, protocol=2))
    elif kind == "truncated":
        model = _random_model("resunet_small2_half", 0)
        save_weights(model, path)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError):
        read_weights(path)
    with pytest.raises(InputError):
        NumbaResUNet.from_file(path)


def test_weights_that_do_not_fit_the_architecture_are_refused(tmp_path):
    model = _random_model("resunet_small2_half", 0)
    path = tmp_path / "w.pt"
    save_weights(model, path)
    sd, meta = read_weights(path)
    del sd["decoder.0.conv.weight"]
    with pytest.raises(InputError, match="missing"):
        NumbaResUNet(sd, meta["arch"])
    with pytest.raises(InputError, match="architecture"):
        NumbaResUNet(sd, "no_such_net")


def test_engine_choice(tmp_path):
    model = _random_model("resunet_small2_half", 0)
    path = tmp_path / "w.pt"
    save_weights(model, path, meta={"voxel_size": 0.3})
    assert LearnedColoring.from_weights(path).engine == "numba"
    assert LearnedColoring.from_weights(path, engine="torch").engine == "torch"
    with pytest.raises(InputError, match="CPU only"):
        LearnedColoring.from_weights(path, device="cuda", engine="numba")
    with pytest.raises(InputError, match="engine"):
        LearnedColoring.from_weights(path, engine="tpu")
    pts = _surface_voxels(2000, seed=5)
    a = LearnedColoring.from_weights(path)(pts, origin=np.array([5e5, 4e6, 10.0]))
    b = LearnedColoring.from_weights(path, engine="torch")(pts, origin=np.array([5e5, 4e6, 10.0]))
    assert np.abs(a - b).max() < 2e-4


def test_learned_registration_never_imports_torch(tmp_path):
    """The CLI's main path (learned coloring on the CPU, first-pass matching) runs without
    torch: ``import torch`` alone is ~1 s of a command's start-up."""
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    code = f"""
import json, sys
import numpy as np
import umereg
from umereg.sim import simulate_pair
src, tgt, T = simulate_pair(world_seed=3, sensor="vlp16", distance_m=4.0)
r = umereg.register(src, tgt, preset="outdoor")
print(json.dumps({{"torch": "torch" in sys.modules, "coloring": r.info["coloring"], "passes": r.info["passes"]}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["coloring"] == "learned"
    assert res["torch"] is False, res


_NO_TORCH = """
import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError("No module named 'torch' (blocked by the test)")
        return None
sys.meta_path.insert(0, _NoTorch())
"""


def test_a_torch_free_install_registers_and_says_what_needs_torch(tmp_path):
    """Without torch (``pip install umereg`` without the ``torch`` extra): the learned
    registration works, and what needs torch says how to get it instead of a traceback."""
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    code = _NO_TORCH + f"""
import json
import numpy as np
import umereg
from umereg.errors import MissingDependencyError, torch_available
from umereg.sim import simulate_pair
from umereg.ume.distance import dpf_nearest
assert not torch_available()
src, tgt, T = simulate_pair(world_seed=3, sensor="vlp16", distance_m=4.0)
r = umereg.register(src, tgt, preset="outdoor", **{{"matching.bf16_min_pairs": 1}})   # auto -> fp32 here
msgs = []
try:
    dpf_nearest(np.eye(3, dtype=np.float32), np.eye(3, dtype=np.float32), precision="bf16")
except MissingDependencyError as e:
    msgs.append(str(e))
try:
    umereg.register(src, tgt, preset="outdoor", **{{"coloring.engine": "torch"}})
except MissingDependencyError as e:
    msgs.append(str(e))
print(json.dumps({{"coloring": r.info["coloring"], "msgs": msgs}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["coloring"] == "learned"
    assert len(res["msgs"]) == 2 and all("umereg[torch]" in m for m in res["msgs"]), res
    cli = subprocess.run([sys.executable, "-c", _NO_TORCH + "import sys; sys.argv = ['umereg', 'train', '-c', 'x.json', '-o', 'y']\nfrom umereg.cli import main\nmain()"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert cli.returncode != 0
    assert "umereg[torch]" in cli.stderr + cli.stdout and "Traceback" not in cli.stderr, cli.stderr


@pytest.mark.parametrize("kind,s_in,s_out", [("sub", 1, 1), ("sub", 2, 2), ("down", 1, 2), ("up", 2, 1),
                                            ("down", 8, 24), ("up", 24, 8)])
def test_neighbour_tables_equal_a_brute_force_lookup(kind, s_in, s_out):
    # the mirrored submanifold and inverted transposed tables against a dict of every site
    from umereg.nn.forward_numba import _Coordinates, _offsets

    rng = np.random.default_rng(5)
    coords = np.unique(rng.integers(-40, 40, (3000, 3)), axis=0)
    cm = _Coordinates(coords)
    table = cm.table(kind, s_in, s_out)
    q_stride, reads, sign = {"sub": (s_in, s_in, 1), "down": (s_out, s_in, 1), "up": (s_out, s_in, -1)}[kind]
    step = s_out if kind == "up" else s_in
    where = {tuple(c): i for i, c in enumerate(cm.coords(reads))}
    expect = np.array([[where.get(tuple(c + sign * d * step), -1) for d in _offsets(3)] for c in cm.coords(q_stride)])
    np.testing.assert_array_equal(table, expect)
