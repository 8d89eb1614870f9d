"""The command line: the --json contract and clear one-line errors for bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from umereg.geometry import invert_T, make_T, rotation_z, transform_points
from umereg.io import write_ply
from umereg.metrics import registration_errors
from scenes import sample_scene


FAST = ("--set", "sem.method=voxel", "--set", "n_keypoints=2500")


def run_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "umereg", *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def ply_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(0)
    T_world_src = make_T(rotation_z(100.0), [3.0, -2.0, 0.2])
    src = transform_points(invert_T(T_world_src), sample_scene(rng, 50_000))
    tgt = sample_scene(rng, 40_000)
    write_ply(d / "src.ply", src)
    write_ply(d / "tgt.ply", tgt)
    return d / "src.ply", d / "tgt.ply", T_world_src


def test_register_json_contract(ply_pair, tmp_path):
    src, tgt, T_gt = ply_pair
    out = tmp_path / "aligned.ply"
    r = run_cli("register", src, tgt, "--json", "--coloring", "geometric", "--out-aligned", out,
                "--out-transform", tmp_path / "T.json", *FAST)
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)  # exactly one JSON object on stdout
    assert r.stdout.strip().count("\n") == 0
    for key in ("transform", "score", "confidence", "timings"):
        assert key in obj
    T = np.array(obj["transform"])
    assert T.shape == (4, 4)
    assert 0.0 <= obj["confidence"] <= 1.0
    rre, rte = registration_errors(T, T_gt)
    assert rre < 1.5 and rte < 0.6
    assert out.is_file() and out.with_suffix(".config.json").is_file()
    saved = json.loads((tmp_path / "T.json").read_text())
    np.testing.assert_allclose(np.array(saved["T_target_source"]), T, atol=1e-9)


def test_register_readable_summary(ply_pair):
    src, tgt, _ = ply_pair
    r = run_cli("register", src, tgt, "--coloring", "geometric", "--seed", "1", *FAST)
    assert r.returncode == 0, r.stderr
    assert "T_target_source" in r.stdout and "confidence" in r.stdout
    # p_correct is explained with the criterion of the preset's trust coefficients
    from umereg.trust import criterion

    assert f"probability the answer is {criterion('outdoor')})" in " ".join(r.stdout.split())
    assert "RMSE" in criterion("indoor") and "0.2 m" in criterion("indoor")


def _write(path, content: bytes):
    path.write_bytes(content)
    return path


@pytest.mark.parametrize(
    "make_source, message",
    [
        (lambda d: d / "missing.ply", "not found"),
        (lambda d: _write(d / "cloud.xyzw", b"1 2 3\n"), "unknown point-cloud file extension"),
        (lambda d: _write(d / "corrupt.bin", b"\x00" * 17), "bin"),
        (lambda d: _write(d / "corrupt.ply", b"ply\nformat nonsense\n"), "ply"),
        (lambda d: _write(d / "empty.xyz", b""), "empty"),
        (lambda d: _write(d / "nan.xyz", b"nan nan nan\n" * 50), "finite"),
        (lambda d: _write(d / "few.xyz", b"".join(f"{i} {i % 7} {i % 3}\n".encode() for i in range(20))), "at least"),
        (lambda d: _write(d / "line.xyz", b"".join(f"{0.01 * i} {0.02 * i} 0\n".encode() for i in range(3000))), "line"),
    ],
)
def test_bad_input_one_line_error(ply_pair, tmp_path, make_source, message):
    _, tgt, _ = ply_pair
    r = run_cli("register", make_source(tmp_path), tgt, "--json", "--coloring", "geometric", *FAST)
    assert r.returncode != 0
    assert r.stdout == ""  # never a transform
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith("warning")]
    assert len(lines) >= 1 and lines[-1].startswith("error:"), r.stderr
    assert message.lower() in r.stderr.lower(), r.stderr


def test_bad_options(ply_pair, tmp_path):
    src, tgt, _ = ply_pair
    r = run_cli("register", src, tgt, "--preset", "underwater")
    assert r.returncode != 0 and "unknown preset" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("register", src, tgt, "--weights", tmp_path / "none.pt")
    assert r.returncode != 0 and "not found" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("register", src, tgt, "--set", "no_such_option=3")
    assert r.returncode != 0 and "unknown option" in r.stderr and "Traceback" not in r.stderr


def test_result_json_is_strict_even_with_nan_fields():
    import json

    from umereg.result import RegistrationResult

    r = RegistrationResult(np.eye(4), np.eye(4), 1.0, 0.5, 10,
                           info={"signals": {"inlier_rmse": float("nan"), "fitness@0.2": np.float32(0.0)}})
    d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert d["fitness"] is None and d["p_correct"] is None and d["info"]["signals"]["inlier_rmse"] is None
