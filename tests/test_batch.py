"""``umereg batch``: pair lists, task planning, engines (local, Ray), retries, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from umereg.batch.pairs import BatchPair, cloud_key, load_batch_pairs
from umereg.batch.plan import plan_tasks, shared_clouds
from umereg.batch.runner import read_rows, run_batch
from umereg.datasets.base import PointsFile
from umereg.errors import InputError

UMEREG = [sys.executable, "-m", "umereg"]
# the same pairs in every engine test: 5 KITTI pairs over 4 scans (frame 0 in all of them)
N_PAIRS = 5
FAST = {"keypoints.first_pass": 0, "keypoints.n_keypoints": 2000, "matching.n_hypotheses": 600}


def _rot_z(deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def _cells(T: np.ndarray) -> str:
    return " ".join(f"{v:.12g}" for v in T.reshape(-1))


# ---------------------------------------------------------------------------- lists


def test_csv_list_with_guess_and_truth(tmp_path):
    T_gt, T_init = _rot_z(30, (1, 2, 0)), _rot_z(29, (1.2, 2, 0))
    (tmp_path / "pairs.csv").write_text(
        "source,target,T_init,T_gt,note\n"
        f"a.ply,b.ply,{_cells(T_init)},{_cells(T_gt)},first\n"
        "c.ply,b.ply,,,\n")
    pairs = load_batch_pairs(tmp_path / "pairs.csv")
    assert [p.index for p in pairs] == [0, 1]
    assert pairs[0].id == "a->b" and pairs[0].metadata == {"note": "first"}
    np.testing.assert_allclose(pairs[0].T_gt, T_gt, atol=1e-11)
    np.testing.assert_allclose(pairs[0].T_init, T_init, atol=1e-11)
    assert pairs[1].T_gt is None and pairs[1].T_init is None
    assert pairs[0].source.path == str(tmp_path / "a.ply")  # relative to the list's folder
    assert cloud_key(pairs[0].target) == cloud_key(pairs[1].target)  # one cloud, shared


def test_jsonl_and_plain_lists(tmp_path):
    T = _rot_z(10)
    (tmp_path / "p.jsonl").write_text(json.dumps({"source": "s.bin", "target": "t.bin", "T_target_source": T.tolist(),
                                                  "T_init": np.eye(4).tolist(), "id": "x"}) + "\n"
                                      + json.dumps({"source": "s.bin", "target": "u.bin", "id": "x"}) + "\n")
    p = load_batch_pairs(tmp_path / "p.jsonl", root=tmp_path)
    assert [q.id for q in p] == ["x", "x#2"]  # ids made unique
    np.testing.assert_allclose(p[0].T_gt, T)
    assert p[1].T_gt is None
    (tmp_path / "plain.txt").write_text("# src tgt\ns.bin t.bin\nt.bin u.bin\n")
    q = load_batch_pairs(tmp_path / "plain.txt")
    assert len(q) == 2 and q[1].source.path.endswith("t.bin") and q[1].T_gt is None


@pytest.mark.parametrize("text, match", [
    ("source,target\n", "no pairs"),
    ("src,dst\na,b\n", "'source' and 'target'"),
    ("source,target,T_gt\na,b,1 2 3\n", "16 numbers"),
    ("source,target,T_gt\na,b," + " ".join(["nan"] * 16) + "\n", "NaN"),
    ("source,target,T_gt\na,b," + _cells(np.diag([2.0, 1, 1, 1])) + "\n", "not a rigid transform"),
])
def test_bad_csv_lists(tmp_path, text, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(InputError, match=match):
        load_batch_pairs(tmp_path / "bad.csv")


def test_missing_and_bad_lists(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_batch_pairs(tmp_path / "none.csv")
    (tmp_path / "bad.jsonl").write_text("{not json\n")
    with pytest.raises(InputError, match="not JSON"):
        load_batch_pairs(tmp_path / "bad.jsonl")
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError):
        load_batch_pairs(tmp_path / "bin.txt")


def test_kitti_pairs_table(shared_data):
    pairs = load_batch_pairs(shared_data / "kitti" / "pairs.txt", root=shared_data / "kitti")
    assert len(pairs) == 21 and pairs[0].id == "00/000001-000000"
    assert Path(pairs[0].source.path).is_file() and pairs[0].T_gt is not None
    with pytest.raises(InputError, match="sequences"):
        load_batch_pairs(shared_data / "kitti" / "pairs.txt", root=shared_data)


# ---------------------------------------------------------------------------- planning


def _pair(i: int, a: int, b: int) -> BatchPair:
    return BatchPair(i, f"{a}-{b}", PointsFile.of(f"/s/{a}.bin"), PointsFile.of(f"/s/{b}.bin"))


def test_plan_keeps_every_pair_once_and_groups_clouds():
    # a sequence list: every scan in pairs with its next 5 (each scan in up to 10 pairs)
    pairs = [_pair(k, i, j) for k, (i, j) in enumerate((i, j) for i in range(30) for j in range(i + 1, min(30, i + 6)))]
    rng = np.random.default_rng(0)
    shuffled = [pairs[k] for k in rng.permutation(len(pairs))]
    tasks = plan_tasks(shuffled, 16)
    assert sorted(p.index for t in tasks for p in t.pairs) == list(range(len(pairs)))
    assert all(len(t.pairs) <= 16 for t in tasks)
    clouds_per_task = np.mean([len(t.clouds) for t in tasks])
    assert clouds_per_task < 0.5 * 2 * 16  # grouped: far fewer clouds than 2 per pair
    assert all(n >= 2 for n in shared_clouds(tasks).values())
    with pytest.raises(ValueError):
        plan_tasks(pairs, 0)


# ---------------------------------------------------------------------------- engines


@pytest.fixture(scope="module")
def kitti_list(shared_data, tmp_path_factory):
    root = shared_data / "kitti"
    pairs = load_batch_pairs(root / "pairs.txt", root=root)
    # 1->0, 2->0, 3->0, 2->1: each of scans 0 and 1 in several pairs
    keep = [p for p in pairs if p.id in ("00/000001-000000", "00/000002-000000", "00/000003-000000",
                                         "00/000002-000001", "00/000003-000001")]
    assert len(keep) == N_PAIRS
    d = tmp_path_factory.mktemp("lists")
    lines = ["source,target,T_gt"] + [f"{p.source.path},{p.target.path},{_cells(p.T_gt)}" for p in keep]
    (d / "pairs.csv").write_text("\n".join(lines) + "\n")
    return d / "pairs.csv"


def _config():
    from umereg.config import preset

    return preset("outdoor").with_overrides(**FAST)


def _stable(rows):
    return [{k: v for k, v in r.items() if k != "timings"} for r in rows]


@pytest.fixture(scope="module")
def inline_rows(kitti_list, tmp_path_factory):
    out = tmp_path_factory.mktemp("inline")
    summary = run_batch(load_batch_pairs(kitti_list), out, _config(), workers=1, progress=False)
    assert summary["n_pairs"] == N_PAIRS and summary["n_errors"] == 0
    assert summary["throughput"]["clouds_prepared"] == 4  # 4 distinct scans, each prepared once
    return read_rows(out / "rows.jsonl")


def test_inline_rows_are_right_and_in_order(inline_rows):
    assert [r["index"] for r in inline_rows] == list(range(N_PAIRS))
    assert all(r["ok"] and r["success_normal"] for r in inline_rows)
    assert all(r["verdict"] in ("ok", "uncertain", "fail") for r in inline_rows)


def test_local_pool_matches_inline(kitti_list, inline_rows, tmp_path):
    summary = run_batch(load_batch_pairs(kitti_list), tmp_path, _config(), workers=2, task_size=2, progress=False)
    assert summary["n_errors"] == 0
    assert _stable(read_rows(tmp_path / "rows.jsonl")) == _stable(inline_rows)  # bit-identical transforms


def test_no_reuse_prepares_per_pair(kitti_list, inline_rows, tmp_path):
    summary = run_batch(load_batch_pairs(kitti_list), tmp_path, _config(), workers=1, reuse=False, progress=False)
    assert summary["throughput"]["clouds_prepared"] == 2 * N_PAIRS
    assert _stable(read_rows(tmp_path / "rows.jsonl")) == _stable(inline_rows)


def test_ray_matches_local(kitti_list, inline_rows, tmp_path):
    pytest.importorskip("ray")
    summary = run_batch(load_batch_pairs(kitti_list), tmp_path, _config(), engine="ray", workers=2, task_size=2,
                        progress=False)
    assert summary["n_errors"] == 0
    assert summary["throughput"]["shared_clouds"] >= 1  # passed through the object store
    # the same answers; across processes with other BLAS thread pools the SVDs may differ in
    # the last bit (seen on an AVX2-only CPU: T to 1e-15; the selection score, a float32
    # correlation sum, to 1e-8 with the step-4000 network and to 2.5e-6 relative on one pair
    # with the step-12000 one, the transform still equal to 5e-15)
    _assert_rows_close(_stable(read_rows(tmp_path / "rows.jsonl")), _stable(inline_rows))


# relative tolerances of the keys that are float32 sums (the rest: rtol)
_RTOL_FLOAT32_SUMS = {"score": 1e-5}


def _assert_rows_close(rows, expected, rtol=1e-6, atol=1e-9):
    assert [r["id"] for r in rows] == [r["id"] for r in expected]
    for r, e in zip(rows, expected):
        assert r.keys() == e.keys()
        for k in e:
            if isinstance(e[k], (float, list)) and e[k] is not None:
                np.testing.assert_allclose(np.asarray(r[k], float), np.asarray(e[k], float),
                                           rtol=_RTOL_FLOAT32_SUMS.get(k, rtol), atol=atol, err_msg=f"{e['id']} {k}")
            else:
                assert r[k] == e[k], (e["id"], k)


def test_ray_unreachable_cluster_is_a_clear_error(kitti_list, tmp_path):
    pytest.importorskip("ray")
    with pytest.raises(InputError, match="Ray cluster"):
        run_batch(load_batch_pairs(kitti_list), tmp_path, _config(), engine="ray", address="127.0.0.1:1",
                  progress=False)


def test_unknown_engine_and_bad_settings(kitti_list, tmp_path):
    pairs = load_batch_pairs(kitti_list)
    with pytest.raises(InputError, match="unknown engine"):
        run_batch(pairs, tmp_path, _config(), engine="spark", progress=False)
    with pytest.raises(InputError, match="--address"):
        run_batch(pairs, tmp_path, _config(), engine="local", address="x:1", progress=False)
    with pytest.raises(InputError, match="threads"):
        run_batch(pairs, tmp_path, _config(), threads_per_worker=0, progress=False)


def test_other_config_in_same_folder_is_refused(kitti_list, tmp_path):
    pairs = load_batch_pairs(kitti_list)[:1]
    run_batch(pairs, tmp_path, _config(), workers=1, progress=False)
    with pytest.raises(InputError, match="another pair list or registration config"):
        run_batch(pairs, tmp_path, _config().with_overrides(seed=3), workers=1, progress=False)


def test_unreadable_cloud_is_an_error_row_not_a_crash(kitti_list, tmp_path):
    pairs = load_batch_pairs(kitti_list)[:2]
    (tmp_path / "broken.bin").write_bytes(b"\x00" * 7)
    pairs[1].source = PointsFile.of(tmp_path / "broken.bin")
    summary = run_batch(pairs, tmp_path / "out", _config(), workers=1, progress=False)
    rows = read_rows(tmp_path / "out" / "rows.jsonl")
    assert summary["n_errors"] == 1 and rows[0]["ok"] and not rows[1]["ok"]
    assert "broken.bin" in rows[1]["error"] or "InputError" in rows[1]["error"]


# ---------------------------------------------------------------------------- crashes


def _cli(args, **kw):
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    # a child of a background job starts with SIGINT ignored: give it the default, as a terminal would
    return subprocess.Popen(UMEREG + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def _sets():
    return [a for k, v in FAST.items() for a in ("--set", f"{k}={v}")]


def _wait_rows(path: Path, n: int, proc, timeout: float = 300.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.is_file() and len(read_rows(path)) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"batch ended early: {proc.communicate()}")
        time.sleep(0.1)
    raise AssertionError("no rows in time")


def test_killed_local_worker_is_replaced_and_every_pair_comes_once(kitti_list, inline_rows, tmp_path):
    psutil = pytest.importorskip("psutil")
    proc = _cli(["batch", str(kitti_list), "--out", str(tmp_path), "--workers", "2", "--task-size", "3", "-q",
                 *_sets()])
    _wait_rows(tmp_path / "rows.jsonl", 1, proc)
    workers = [c for c in psutil.Process(proc.pid).children()
               if "spawn_main" in " ".join(c.cmdline()) and "resource_tracker" not in " ".join(c.cmdline())]
    assert workers, "no worker processes found"
    killed_before = len(read_rows(tmp_path / "rows.jsonl"))
    for w in workers:  # kill every worker: whatever each was doing must be redone
        w.kill()
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    rows = read_rows(tmp_path / "rows.jsonl")
    assert [r["index"] for r in rows] == list(range(N_PAIRS))  # every pair once, in list order
    if killed_before < N_PAIRS:
        assert _stable(rows) == _stable(inline_rows)
        assert json.loads((tmp_path / "summary.json").read_text())["throughput"]["restarts"] >= 1


def test_killed_ray_worker_is_retried(kitti_list, inline_rows, tmp_path):
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    proc = _cli(["batch", str(kitti_list), "--out", str(tmp_path), "--engine", "ray", "--workers", "2",
                 "--task-size", "2", "-q", *_sets()])
    killed = None
    t0 = time.time()
    while killed is None and proc.poll() is None and time.time() - t0 < 300:
        for p in psutil.process_iter(["cmdline"]):
            cmd = " ".join(p.info["cmdline"] or [])
            if cmd.startswith("ray::_ray_run"):  # a Ray worker busy with a batch task
                p.kill()
                killed = p.pid
                break
        time.sleep(0.05)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    rows = read_rows(tmp_path / "rows.jsonl")
    assert [r["index"] for r in rows] == list(range(N_PAIRS))
    assert all(r["ok"] for r in rows), [r["error"] for r in rows]  # the killed task ran again
    _assert_rows_close(_stable(rows), _stable(inline_rows))  # Ray workers: see test_ray_matches_local
    assert killed is not None, "no busy Ray worker was seen to kill"


def test_interrupted_run_resumes_without_redoing_pairs(kitti_list, inline_rows, tmp_path):
    proc = _cli(["batch", str(kitti_list), "--out", str(tmp_path), "--workers", "1", "-q", *_sets()])
    _wait_rows(tmp_path / "rows.jsonl", 1, proc)  # the first row: four pairs (seconds of work) still to go
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    n_done = len(read_rows(tmp_path / "rows.jsonl"))
    assert proc.returncode == 130 and "resume" in err, (proc.returncode, n_done, err)
    assert 1 <= n_done < N_PAIRS
    res = subprocess.run(UMEREG + ["batch", str(kitti_list), "--out", str(tmp_path), "--workers", "1", "-q", *_sets()],
                         capture_output=True, text=True, env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"), timeout=600)
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_resumed"] == n_done and summary["n_new"] == N_PAIRS - n_done
    rows = read_rows(tmp_path / "rows.jsonl")
    assert _stable(rows) == _stable(inline_rows)


@pytest.mark.parametrize("name, n", [("3dmatch", 2), ("bunny", 1)])
def test_shared_pairs_tables(shared_data, name, n):
    pairs = load_batch_pairs(shared_data / name / "pairs.txt")
    assert len(pairs) == n
    assert all(Path(p.source.path).is_file() and Path(p.target.path).is_file() and p.T_gt is not None for p in pairs)


def test_missing_ray_is_a_clear_error(kitti_list, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(InputError, match=r"umereg\[ray\]"):
        run_batch(load_batch_pairs(kitti_list), tmp_path, _config(), engine="ray", progress=False)
    res = subprocess.run(UMEREG + ["batch", str(kitti_list), "--out", str(tmp_path / "o"), "--engine", "ray",
                                   "--address", "127.0.0.1:1", "-q"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and ("cannot reach" in res.stderr or "umereg[ray]" in res.stderr)
    assert "Traceback" not in res.stderr
