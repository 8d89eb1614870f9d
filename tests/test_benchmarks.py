"""Benchmark builders, runner, summaries and CLI on fabricated data (no real data needed).

The builders run on a tiny KITTI layout written here: a circular trajectory (radius 24 m,
1.5 loops) through a fabricated world (ground + pillars), each scan the world within
30 m in the sensor frame, poses written in the camera frame through a KITTI-like Tr.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from umereg.benchmarks import builders
from umereg.benchmarks.builders import (
    ROT_BINS,
    build_consecutive_pairs,
    build_kitti_pairs,
    build_low_overlap_pairs,
    build_rotation_pairs,
    make_benchmarks,
    overlap_ratio,
)
from umereg.benchmarks.methods import METHODS, get_method, register_method
from umereg.benchmarks.runner import compare_runs, load_results, load_run, open_benchmark, run_benchmark
from umereg.datasets import KittiOdometry, Pair, PairList, load_jsonl, read_points_file
from umereg.errors import InputError
from umereg.geometry import invert_T, make_T, rotation_angle_deg, rotation_z, transform_points, voxel_downsample

TR = np.array([[0.0, -1.0, 0.0, -0.01], [0.0, 0.0, -1.0, -0.05], [1.0, 0.0, 0.0, -0.27], [0, 0, 0, 1.0]])


def _world(rng: np.random.Generator) -> np.ndarray:
    ground = np.column_stack([rng.uniform(-70, 70, (30000, 2)), np.full(30000, -1.73)])
    centres = rng.uniform(-65, 65, (160, 2))
    k = rng.integers(0, len(centres), 24000)
    pillars = np.column_stack([centres[k] + rng.normal(0, 0.4, (len(k), 2)), rng.uniform(-1.7, 3.0, len(k))])
    return np.vstack([ground, pillars])


def make_layout(root: Path, frames: int = 120, radius: float = 24.0, loops: float = 1.5, seq: str = "00") -> KittiOdometry:
    rng = np.random.default_rng(7)
    world = _world(rng)
    vel = root / "sequences" / seq / "velodyne"
    vel.mkdir(parents=True)
    (root / "sequences" / seq / "calib.txt").write_text("Tr: " + " ".join(f"{v:.12e}" for v in TR[:3].ravel()) + "\n")
    poses = []
    for i in range(frames):
        th = 2 * np.pi * loops * i / frames
        T_velo = make_T(rotation_z(np.degrees(th) + 90.0), [radius * np.cos(th), radius * np.sin(th), 0.0])
        local = transform_points(invert_T(T_velo), world)
        local = local[np.linalg.norm(local[:, :2], axis=1) < 30.0]
        np.column_stack([local, np.zeros(len(local))]).astype(np.float32).tofile(vel / f"{i:06d}.bin")
        poses.append((TR @ T_velo @ invert_T(TR))[:3].ravel())
    (root / "poses").mkdir()
    np.savetxt(root / "poses" / f"{seq}.txt", np.array(poses))
    return KittiOdometry(root)


@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> KittiOdometry:
    return make_layout(tmp_path_factory.mktemp("layout"))


# --------------------------------------------------------------------------- builders


def test_layout_poses_roundtrip(layout: KittiOdometry):
    P = layout.poses("00")
    assert P.shape == (120, 4, 4)
    # the loader's T aligns scans: a source frame's points map onto the target's
    T = layout.T("00", 10, 3)
    s = read_points_file(layout.scan_path("00", 10))
    t = read_points_file(layout.scan_path("00", 3))
    d = cdist(transform_points(T, s[::20]), t).min(axis=1)
    assert np.median(d) < 0.5


def test_kitti_chain_pairs(layout: KittiOdometry):
    pairs = build_kitti_pairs(layout, ["00"], seed=1)
    bands = {builders.bin_label(lo, hi): (lo, hi) for lo, hi in builders.KITTI_BANDS}
    counts = {b: 0 for b in bands}
    prev = {}
    for p in pairs:
        lo, hi = bands[p.metadata["distance_band"]]
        assert lo <= p.metadata["distance_m"] < hi
        assert p.target_frame > p.source_frame
        np.testing.assert_allclose(p.T_target_source, layout.T("00", p.source_frame, p.target_frame))
        b = p.metadata["distance_band"]
        if b in prev:
            assert p.source_frame > prev[b]  # chains move forward: next source after the last target
        prev[b] = p.target_frame
        counts[b] += 1
    assert all(counts[b] > 0 for b in bands), counts
    assert build_kitti_pairs(layout, ["00"], seed=1)[5].target_frame == pairs[5].target_frame  # seeded


def _brute_candidates(layout: KittiOdometry, lo: float, hi: float, last: bool) -> int:
    P = layout.poses("00")
    n = 0
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            T = invert_T(P[j]) @ P[i]
            if np.linalg.norm(T[:3, 3]) <= 50.0:
                a = rotation_angle_deg(T[:3, :3])
                n += bool(lo <= a < hi or (last and lo <= a <= hi))
    return n


def test_rotation_bins(layout: KittiOdometry):
    counts = (6, 4, 4, 4, 4)
    pairs, comp = build_rotation_pairs(layout, ["00"], counts=counts, seed=2)
    labels = list(comp)
    assert labels == ["[30,60)", "[60,90)", "[90,120)", "[120,150)", "[150,180]"]
    for (lo, hi), lab, n in zip(ROT_BINS, labels, counts):
        got = [p for p in pairs if p.metadata["rotation_bin"] == lab]
        assert len(got) == min(n, comp[lab]["candidates"]) == comp[lab]["real"]
        for p in got:
            # binned on tr(R_j^T R_i), stored from the relative pose: equal up to round-off
            # (a pose exactly on a bin edge came out as 89.99999999999999 on an AVX2 CPU)
            assert lo - 1e-9 <= p.metadata["rotation_deg"] <= hi + 1e-9 and p.metadata["distance_m"] <= 50.0
    last = len(ROT_BINS) - 1
    for b in (0, last):
        assert comp[labels[b]]["candidates"] == _brute_candidates(layout, *ROT_BINS[b], b == last)

    # more than exist: all real candidates of the short bins, then filled by augmentation
    # (pairs >= 40 m apart on this circle turn >= 113 deg: the low bins are empty)
    big = (60, 60, 60, 60, 60)
    real, comp2 = build_rotation_pairs(layout, ["00"], counts=big, min_distance=40.0, seed=3)
    short = [lab for lab in comp2 if comp2[lab]["candidates"] < 60]
    assert comp2["[30,60)"]["candidates"] == 0 and "[60,90)" in short
    assert all(comp2[lab]["total"] == comp2[lab]["candidates"] for lab in short)
    aug, comp3 = build_rotation_pairs(layout, ["00"], counts=big, min_distance=40.0, seed=3, augment=True)
    assert all(c["total"] == 60 for c in comp3.values())
    assert comp3["[30,60)"]["augmented"] == 60
    for p in aug:
        lo, hi = ROT_BINS[labels.index(p.metadata["rotation_bin"])]
        assert lo <= p.metadata["rotation_deg"] <= hi
        if p.metadata["augmented"]:
            # the source is rotated about its own z axis by S: T' = T_pose . inv(S)
            np.testing.assert_allclose(p.T_target_source @ p.source_transform,
                                       layout.T("00", p.source_frame, p.target_frame), atol=1e-9)
            assert abs(rotation_angle_deg(p.source_transform[:3, :3]) - abs(p.metadata["extra_yaw_deg"])) < 1e-6


def _brute_overlap(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, voxel=0.3, radius=0.6) -> float:
    s = voxel_downsample(src, voxel)[0]
    t = voxel_downsample(tgt, voxel)[0]
    s = transform_points(T, s)
    hit = np.concatenate([(cdist(s[a : a + 500], t) <= radius).any(axis=1) for a in range(0, len(s), 500)])
    return float(np.mean(hit))


def test_overlap_matches_brute_force():
    rng = np.random.default_rng(0)
    src = rng.uniform(-5, 5, (3000, 3))
    tgt = np.vstack([src[:1500] + rng.normal(0, 0.2, (1500, 3)), rng.uniform(5, 15, (1500, 3))])
    T = make_T(rotation_z(20.0), [0.5, -0.2, 0.1])
    tgt = transform_points(T, tgt)
    ov = overlap_ratio(src, tgt, T)
    assert ov == pytest.approx(_brute_overlap(src, tgt, T), abs=1e-12)
    assert 0.2 < ov < 0.9
    assert overlap_ratio(src, tgt, np.eye(4)) < ov


def test_low_overlap_pairs(layout: KittiOdometry):
    pairs, comp = build_low_overlap_pairs(layout, ["00"], n=6, min_overlap=0.05, max_overlap=0.30, seed=4)
    assert comp["found"] == len(pairs) == 6 and comp["evaluated"] >= 6
    for p in pairs[:2]:
        s = read_points_file(layout.scan_path("00", p.source_frame))
        t = read_points_file(layout.scan_path("00", p.target_frame))
        ov = _brute_overlap(s, t, p.T_target_source)
        assert ov == pytest.approx(p.metadata["overlap"], abs=1e-4)
        assert 0.05 <= ov <= 0.30
        assert 10.0 <= p.metadata["distance_m"] <= 75.0


def test_make_benchmarks_files_and_determinism(layout: KittiOdometry, tmp_path: Path):
    kw = dict(kinds=["kitti", "rotkitti", "lokitti", "consecutive"], seed=5, augment_rotation=True,
              rot_counts=(8, 6, 6, 6, 6), lo_count=5, consecutive_n=10)
    a = make_benchmarks(layout, tmp_path / "a", **kw)
    b = make_benchmarks(layout, tmp_path / "b", **kw)
    for kind, path in a.items():
        assert path.read_bytes() == b[kind].read_bytes()  # bit-identical for a seed
        man = json.loads(path.with_name(f"{kind}.manifest.json").read_text())
        assert man["generator_version"] == builders.BUILDER_VERSION and man["seed"] == 5
        assert man["n_pairs"] == len(path.read_text().splitlines())
        assert "parameters" in man and man["sha256"]["jsonl"]
        pl = load_jsonl(path, base=layout.root)
        assert len(pl) == man["n_pairs"] > 0
        assert all(0 <= p.metadata["overlap"] <= 1 for p in pl)
    man = json.loads((tmp_path / "a" / "rotkitti.manifest.json").read_text())
    assert [c["total"] for c in man["composition"].values()] == [8, 6, 6, 6, 6]
    assert "txt" not in man["files"] or man["n_augmented"] == 0
    assert (tmp_path / "a" / "kitti.txt").is_file()
    # augmented pairs load rotated: T . loaded source lands where the pose pair's source lands
    pl = load_jsonl(a["rotkitti"], base=layout.root)
    aug = [p for p in pl if p.metadata.get("augmented")]
    for p in aug[:2]:
        raw = read_points_file(layout.scan_path("00", p.metadata["source_frame"]))
        T_pose = layout.T("00", p.metadata["source_frame"], p.metadata["target_frame"])
        np.testing.assert_allclose(transform_points(p.T_target_source, p.load_source()), transform_points(T_pose, raw),
                                   atol=1e-6)
    cons = build_consecutive_pairs(layout, ["00"], step=2, n=4)
    assert [(p.source_frame, p.target_frame) for p in cons] == [(0, 2), (1, 3), (2, 4), (3, 5)]


# --------------------------------------------------------------------------- runner


def _toy_pairs(n: int = 3) -> PairList:
    rng = np.random.default_rng(1)
    src = rng.uniform(-10, 10, (400, 3))
    gts = [np.eye(4), make_T(np.eye(3), [1.0, 0.0, 0.0]), make_T(rotation_z(10.0), [0.0, 0.0, 0.0]),
           make_T(np.eye(3), [0.05, 0.0, 0.0])]
    pairs = [Pair(src, transform_points(T, src), T, {"id": f"toy{k}"}) for k, T in enumerate(gts[:n])]
    return PairList("toy", pairs)


def centroid_method(source, target, options):
    """Stand-in method: translation between the centroids (exact for translation-only pairs)."""
    return make_T(np.eye(3), target.mean(axis=0) - source.mean(axis=0)), {"T_coarse": np.eye(4), "score": 1.0}


def failing_method(source, target, options):
    raise ValueError("boom")


def test_runner_metrics_with_known_answers(tmp_path: Path):
    s = run_benchmark(_toy_pairs(3), "identity", tmp_path / "run", progress=False)
    for key in ("n_pairs", "rr_normal", "rr_strict", "rr_5deg_2m", "mrre", "mrte", "median_time_s",
                "by_rotation", "by_distance", "mean_cre"):
        assert key in s
    assert s["n_pairs"] == 3 and s["n_failed"] == 0
    # errors: identity -> (0, 0); 1 m translation -> (0, 1); 10 deg rotation about the origin -> (10, 0)
    assert s["rr_normal"] == pytest.approx(1 / 3) and s["rr_strict"] == pytest.approx(1 / 3)
    assert s["rr_5deg_2m"] == pytest.approx(2 / 3)
    assert s["mrre"] == pytest.approx(10 / 3) and s["mrte"] == pytest.approx(1 / 3)
    assert s["by_rotation"]["[0,30)"]["n_pairs"] == 3
    assert s["by_distance"]["[0,5)"]["n_pairs"] == 3 and s["by_distance"]["[0,5)"]["rr_normal"] == pytest.approx(1 / 3)
    out = tmp_path / "run"
    for f in ("summary.json", "config.json", "results.jsonl", "cre_cdf.png", "errors_scatter.png"):
        assert (out / f).is_file(), f
    assert json.loads((out / "summary.json").read_text())["n_pairs"] == 3
    recs = {r["id"]: r for r in load_results(out)}
    assert recs["toy1"]["rte_m"] == pytest.approx(1.0) and recs["toy2"]["rre_deg"] == pytest.approx(10.0)
    assert recs["toy1"]["cre"] == pytest.approx(1.0)


def test_runner_resume_and_config_guard(tmp_path: Path):
    register_method("test-centroid", centroid_method)
    out = tmp_path / "run"
    s2 = run_benchmark(_toy_pairs(4), "test-centroid", out, limit=2, progress=False, plots=False)
    assert s2["n_pairs"] == 2 and s2["n_new"] == 2
    s3 = run_benchmark(_toy_pairs(4), "test-centroid", out, limit=3, progress=False, plots=False)
    assert s3["n_pairs"] == 3 and s3["n_new"] == 1 and s3["n_resumed"] == 2
    assert len(load_results(out)) == 3
    # the stand-in recovers translations exactly: toy0 and toy1 recalled, toy2 (rotation) not
    assert s3["rr_normal"] == pytest.approx(2 / 3)
    assert s3["coarse_rr_normal"] == pytest.approx(1 / 3)  # its "coarse" estimate is the identity
    with pytest.raises(InputError, match="different"):
        run_benchmark(_toy_pairs(4), "identity", out, progress=False, plots=False)
    s = run_benchmark(_toy_pairs(4), "identity", out, restart=True, progress=False, plots=False)
    assert s["n_new"] == 4
    del METHODS["test-centroid"]


def test_a_second_run_into_a_busy_folder_is_refused_and_duplicates_count_once(tmp_path: Path):
    from umereg.benchmarks.runner import _lock_run, load_run

    out = tmp_path / "run"
    out.mkdir()
    held = _lock_run(out)  # another run holds the folder
    with pytest.raises(InputError, match="another benchmark run is writing"):
        run_benchmark(_toy_pairs(2), "identity", out, progress=False, plots=False)
    held.close()
    run_benchmark(_toy_pairs(2), "identity", out, progress=False, plots=False)  # free again
    lines = (out / "results.jsonl").read_text().splitlines()
    (out / "results.jsonl").write_text("\n".join(lines + lines) + "\n")  # as two unlocked runs left it
    assert len(load_results(out)) == 2 and load_run(out)[1]["n_pairs"] == 2


def test_runner_parallel_workers(tmp_path: Path):
    # the local engine of umereg batch: two spawned worker processes, one pair per task
    s = run_benchmark(_toy_pairs(4), "identity", tmp_path / "par", workers=2, threads=2, progress=False, plots=False)
    assert s["n_pairs"] == 4 and s["n_new"] == 4
    assert sorted(r["id"] for r in load_results(tmp_path / "par")) == ["toy0", "toy1", "toy2", "toy3"]
    cfg = json.loads((tmp_path / "par" / "config.json").read_text())
    assert cfg["run"] == {"workers": 2, "threads_per_worker": 1, "engine": "local"}


def test_runner_records_method_errors(tmp_path: Path):
    register_method("test-fail", failing_method)
    s = run_benchmark(_toy_pairs(2), "test-fail", tmp_path / "f", progress=False, plots=False)
    assert s["n_failed"] == 2 and s["rr_normal"] == 0.0  # identity pair fails too: the method raised
    rec = load_results(tmp_path / "f")[0]
    assert rec["failed"] and "boom" in rec["error"]
    del METHODS["test-fail"]
    with pytest.raises(InputError, match="unknown method"):
        get_method("no-such-method")


def test_compare_runs(tmp_path: Path):
    run_benchmark(_toy_pairs(3), "identity", tmp_path / "a", progress=False, plots=False)
    register_method("test-centroid", centroid_method)
    run_benchmark(_toy_pairs(3), "test-centroid", tmp_path / "b", progress=False, plots=False)
    del METHODS["test-centroid"]
    table, sums, png = compare_runs([tmp_path / "a", tmp_path / "b"], tmp_path / "cmp.png")
    assert len(table.columns) == 3 and png.is_file()
    assert sums[0]["rr_normal"] == pytest.approx(1 / 3) and sums[1]["rr_normal"] == pytest.approx(2 / 3)
    with pytest.raises(InputError, match="not a benchmark run"):
        compare_runs([tmp_path])


def test_fpfh_baseline_optional(tmp_path: Path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_open3d(name, *a, **k):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError("No module named 'open3d'")
        return real_import(name, *a, **k)

    m = get_method("fpfh-ransac")
    opts = m.resolve({"preset": "outdoor"})
    assert opts["voxel"] == 0.3 and opts["feature_radius"] == pytest.approx(1.5) and opts["mutual_filter"]
    assert not opts["inlier_ratio"] and m.resolve({"preset": "indoor"})["inlier_ratio"]
    with pytest.raises(InputError, match="unknown option"):
        m.resolve({"overrides": {"nope": 1}})
    monkeypatch.setattr(builtins, "__import__", no_open3d)
    with pytest.raises(InputError, match=r"pip install 'umereg\[open3d\]'"):
        m(np.zeros((10, 3)), np.zeros((10, 3)), opts)


def test_fpfh_baseline_runs(layout: KittiOdometry, tmp_path: Path):
    pytest.importorskip("open3d")
    pl = layout.pairs([("00", 2, 0)])
    s = run_benchmark(pl, "fpfh-ransac", tmp_path / "fp", {"overrides": {"max_iterations": 5000, "inlier_ratio": True}},
                      progress=False, plots=False)
    rec = load_results(tmp_path / "fp")[0]
    assert not rec["failed"] and 0 <= rec["inlier_ratio"] <= 1 and rec["n_correspondences"] > 0
    assert s["rr_5deg_2m"] == 1.0, rec  # 4 m apart, clean fabricated scans


def test_umereg_method_resolves_config():
    m = get_method("umereg")
    r = m.resolve({"preset": "outdoor", "coloring": "geometric", "overrides": {"n_keypoints": 500}, "seed": 3})
    cfg = r["config"]
    assert cfg["coloring"]["kind"] == "geometric" and cfg["keypoints"]["n_keypoints"] == 500 and cfg["seed"] == 3
    with pytest.raises(InputError):
        m.resolve({"overrides": {"no_such_field": 1}})


# --------------------------------------------------------------------------- resolution + CLI


def test_open_benchmark_and_cli(layout: KittiOdometry, tmp_path: Path):
    from typer.testing import CliRunner

    from umereg.cli import app

    runner = CliRunner()
    out = tmp_path / "lists"
    res = runner.invoke(app, ["make-benchmark", "--dataset", "kitti", "--root", str(layout.root), "--out", str(out),
                              "--kinds", "consecutive,kitti", "--seed", "1"])
    assert res.exit_code == 0, res.output
    assert (out / "consecutive.jsonl").is_file() and (out / "kitti.manifest.json").is_file()
    pl = open_benchmark("kitti", str(out / "consecutive.jsonl"), layout.root)
    assert len(pl) == 100
    pl2 = open_benchmark("pairs", str(out / "kitti.txt"), layout.root)
    assert len(pl2) == len(open_benchmark("kitti", "kitti", layout.root, lists_dir=out))
    with pytest.raises(InputError, match="not found"):
        open_benchmark("kitti", "nope", layout.root)

    run = tmp_path / "run"
    args = ["bench", "--dataset", "kitti", "--root", str(layout.root), "--benchmark", str(out / "consecutive.jsonl"),
            "--method", "identity", "--limit", "3", "--out", str(run), "--quiet", "--no-plots"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "RR normal" in res.output and json.loads((run / "summary.json").read_text())["n_pairs"] == 3
    res = runner.invoke(app, ["compare", str(run), str(run), "--out", str(tmp_path / "c.png")])
    assert res.exit_code == 0, res.output and (tmp_path / "c.png").is_file()
    res = runner.invoke(app, ["bench", "--dataset", "kitti", "--root", str(layout.root), "--benchmark", "nope",
                              "--out", str(run)])
    assert res.exit_code == 2 and "not found" in res.output
    res = runner.invoke(app, args[:-4] + ["--method", "fpfh-ransac", "--set", "bogus=1", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "unknown option" in res.output


@pytest.mark.slow
def test_synthetic_benchmark_tiny_build_is_bit_identical(tmp_path: Path):
    """A tiny variant of the synthetic spec builds, loads, and rebuilds byte-identically (~1.5 min)."""
    from umereg.benchmarks.synthetic import SPEC_V1, SynthSequence, ensure_synthetic_benchmark, open_synthetic

    spec = dict(SPEC_V1, version="synthetic_tiny", rot_counts=(4, 2, 2, 2, 2), lo_count=3, consecutive_n=5,
                sequences=[SynthSequence("00", 1000, "bench40", 30, 1000), SynthSequence("01", 1002, "bench64u", 30, 1002)])
    a = ensure_synthetic_benchmark(tmp_path / "a", spec=spec)
    b = ensure_synthetic_benchmark(tmp_path / "b", spec=spec)
    assert (a / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
    man = json.loads((a / "manifest.json").read_text())
    assert man["spec"]["sequences"][0]["world_seed"] >= 1000
    pl = open_synthetic("rotkitti", a)
    assert len(pl) == man["lists"]["rotkitti"]["n_pairs"] == 12
    assert ensure_synthetic_benchmark(a, spec=spec) == a  # cached: no rebuild


def test_runner_every_selection(tmp_path: Path):
    s = run_benchmark(_toy_pairs(4), "identity", tmp_path / "e", every=2, progress=False, plots=False)
    assert s["n_pairs"] == 2 and sorted(r["id"] for r in load_results(tmp_path / "e")) == ["toy0", "toy2"]
    # a rerun with another selection resumes what it can (toy0) and runs toy1
    s2 = run_benchmark(_toy_pairs(4), "identity", tmp_path / "e", every=1, limit=2, progress=False, plots=False)
    assert s2["n_new"] == 1 and s2["n_resumed"] == 1
    _, summary, records = load_run(tmp_path / "e")  # the summary of the last selection
    assert [r["id"] for r in records] == ["toy0", "toy1"] and summary["n_pairs"] == 2


# --------------------------------------------------------------------------- KISS-Matcher baseline


def test_kiss_matcher_options_and_missing_package(monkeypatch):
    import builtins

    m = get_method("kiss-matcher")
    opts = m.resolve({"preset": "outdoor"})
    assert opts["voxel"] == 0.3 and opts["icp_distances"] == [1.5, 0.6, 0.2] and opts["icp_type"] == "ICP"
    assert m.resolve({"preset": "indoor"})["voxel"] == 0.05 and m.resolve({"preset": "indoor"})["inlier_ratio"]
    assert m.resolve({"overrides": {"icp_distances": []}})["icp_distances"] == []
    with pytest.raises(InputError, match="unknown option"):
        m.resolve({"overrides": {"nope": 1}})
    with pytest.raises(InputError, match="icp_type"):
        m.resolve({"overrides": {"icp_type": "nope"}})
    real_import = builtins.__import__

    def no_kiss(name, *a, **k):
        if name == "kiss_matcher" or name.startswith("kiss_matcher."):
            raise ImportError("No module named 'kiss_matcher'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_kiss)
    with pytest.raises(InputError, match=r"pip install 'umereg\[kiss\]'"):
        m(np.zeros((10, 3)), np.zeros((10, 3)), opts)


def test_kiss_matcher_registers_synthetic_pair(layout: KittiOdometry, tmp_path: Path):
    pytest.importorskip("kiss_matcher")
    pl = layout.pairs([("00", 2, 0)])
    s = run_benchmark(pl, "kiss-matcher", tmp_path / "km", {"overrides": {"inlier_ratio": True}}, threads=2,
                      progress=False, plots=False)
    rec = load_results(tmp_path / "km")[0]
    assert not rec["failed"], rec
    assert s["rr_normal"] == 1.0, rec  # 4 m apart, clean fabricated scans
    assert "rre_coarse_deg" in rec and 0 <= rec["inlier_ratio"] <= 1 and rec["n_correspondences"] > 0
    t = rec["extras"]["timings"]
    assert t["kiss_matcher"] > 0 and t["icp"] >= 0 and "kiss_matcher.features" in t
    assert set(rec["extras"]["cpu_times"]) == {"kiss_matcher", "icp", "total"}


# --------------------------------------------------------------------------- speed benchmark


def _tiny_kitti(root: Path) -> Path:
    """A KITTI-like folder with pairs.txt and two scans: frame 1 is frame 0 moved by T (1 m, 5 deg)."""
    rng = np.random.default_rng(3)
    world = _world(rng)[::8]
    vel = root / "sequences" / "00" / "velodyne"
    vel.mkdir(parents=True)
    T = make_T(rotation_z(5.0), [1.0, 0.2, 0.0])  # maps frame 1 (source) into frame 0 (target)
    scan0 = world[np.linalg.norm(world[:, :2], axis=1) < 40]
    scan1 = transform_points(invert_T(T), scan0)
    for i, pts in enumerate((scan0, scan1)):
        np.column_stack([pts, np.zeros(len(pts))]).astype(np.float32).tofile(vel / f"{i:06d}.bin")
    row = " ".join(f"{v:.9f}" for v in T[:3].ravel())
    (root / "pairs.txt").write_text(f"# seq src tgt dist rot T\n00 000001 000000 1.02 5.00 {row}\n")
    return root


def test_speed_pairs_and_specs(tmp_path: Path):
    from umereg.benchmarks.speed import kitti_pairs, method_specs, parse_method_sets, parse_pids

    root = _tiny_kitti(tmp_path / "kitti")
    pl = kitti_pairs(root, [("00", 1, 0)])
    assert pl[0]["id"] == "00:000001->000000" and np.asarray(pl[0]["T_target_source"]).shape == (4, 4)
    assert len(kitti_pairs(root, all_pairs=True)) == 1
    with pytest.raises(InputError, match="not in"):
        kitti_pairs(root, [("00", 5, 0)])
    sets = parse_method_sets(["umereg:n_keypoints=500", "kiss-matcher:voxel=0.5"])
    assert sets == {"umereg": {"n_keypoints": 500}, "kiss-matcher": {"voxel": 0.5}}
    specs = method_specs(["umereg", "kiss-matcher"], coloring="geometric", sets=sets)
    assert specs[0]["options"]["config"]["keypoints"]["n_keypoints"] == 500 and specs[1]["options"]["voxel"] == 0.5
    with pytest.raises(InputError, match="METHOD:KEY=VALUE"):
        parse_method_sets(["n_keypoints=5"])
    with pytest.raises(InputError, match="not benchmarked"):
        method_specs(["identity"], sets={"umereg": {"n_keypoints": 5}})
    with pytest.raises(InputError, match="unknown option"):
        method_specs(["kiss-matcher"], sets={"kiss-matcher": {"bogus": 1}})
    assert parse_pids("12, 34,") == [12, 34]
    with pytest.raises(InputError):
        parse_pids("12,abc")


def test_pause_stops_and_always_resumes():
    import os
    import subprocess

    from umereg.benchmarks.speed import _proc_stat, paused

    child = subprocess.Popen(["sleep", "60"])
    try:
        with paused([child.pid], log=lambda m: None) as stopped:
            assert stopped == [child.pid]
            for _ in range(100):  # SIGSTOP is delivered asynchronously
                if _proc_stat(child.pid)[0] == "T":
                    break
                time.sleep(0.01)
            assert _proc_stat(child.pid)[0] == "T"
        assert _proc_stat(child.pid)[0] != "T"
        with pytest.raises(RuntimeError):  # resumed on an exception too
            with paused([child.pid], log=lambda m: None):
                raise RuntimeError("boom")
        time.sleep(0.05)
        assert _proc_stat(child.pid)[0] != "T"
        with pytest.raises(InputError, match="refusing"):
            with paused([os.getpid()]):
                pass
        with pytest.raises(InputError, match="no process"):
            with paused([2**22 + 12345]):
                pass
    finally:
        child.kill()
        child.wait()


def test_bench_speed_end_to_end(tmp_path: Path):
    """``umereg bench-speed`` over a tiny pair: one child process, JSON + markdown, pause/resume (~5 s)."""
    import subprocess

    from typer.testing import CliRunner

    from umereg.cli import app
    from umereg.cli import bench_speed_cmd  # noqa: F401  (registers the command)

    root = _tiny_kitti(tmp_path / "kitti")
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        res = CliRunner().invoke(app, ["bench-speed", "--root", str(root), "--pairs", "1:0", "--methods", "identity",
                                       "--runs", "2", "--threads", "1", "--out", str(tmp_path / "sp"),
                                       "--pause-pids", str(sleeper.pid), "--omp-wait-policy", "passive"])
        assert res.exit_code == 0, res.output
        from umereg.benchmarks.speed import _proc_stat

        assert _proc_stat(sleeper.pid)[0] != "T"
    finally:
        sleeper.kill()
        sleeper.wait()
    rep = json.loads((tmp_path / "sp" / "speed.json").read_text())
    assert rep["paused_pids"] == [sleeper.pid] and rep["threads"] == 1 and len(rep["cpus"]) == 1
    assert rep["env"]["OMP_WAIT_POLICY"] == "PASSIVE" and rep["env"]["OMP_NUM_THREADS"] == "1"
    m = rep["methods"]["identity"]
    assert "error" not in m, m
    s = m["summary"]
    assert s["n_runs"] == 2 and s["rr_normal"] == 0.0  # the identity is 1 m / 5 deg off
    assert s["median_wall_s"] >= 0 and s["p90_wall_s"] >= s["median_wall_s"] and s["median_cpu_s"] >= 0
    assert m["peak_rss_mib"] > 10 and m["affinity"] == rep["cpus"] and m["warmup_wall_s"] >= 0
    assert s["per_pair"]["00:000001->000000"]["rre_deg"] == pytest.approx(5.0, abs=1e-4)
    md = (tmp_path / "sp" / "speed.md").read_text()
    assert "| identity | 2 |" in md and "peak RSS" in md
    # an unknown method is a one-line error before any child starts
    res = CliRunner().invoke(app, ["bench-speed", "--root", str(root), "--pairs", "1:0", "--methods", "nope",
                                   "--out", str(tmp_path / "sp2")])
    assert res.exit_code == 2 and "unknown method" in res.output
    res = CliRunner().invoke(app, ["bench-speed", "--root", str(root), "--pairs", "1:0", "--methods", "identity",
                                   "--omp-wait-policy", "spin", "--out", str(tmp_path / "sp3")])
    assert res.exit_code == 2 and "omp_wait_policy" in res.output


def test_runner_on_ray_matches_local(tmp_path: Path):
    pytest.importorskip("ray")
    a = run_benchmark(_toy_pairs(4), "identity", tmp_path / "local", progress=False, plots=False)
    b = run_benchmark(_toy_pairs(4), "identity", tmp_path / "ray", workers=2, threads=2, progress=False, plots=False,
                      engine="ray")
    assert a["n_pairs"] == b["n_pairs"] == 4

    def strip(rows):
        return sorted(({k: v for k, v in r.items() if k != "time_s"} for r in rows), key=lambda r: r["id"])

    assert strip(load_results(tmp_path / "local")) == strip(load_results(tmp_path / "ray"))


def test_feature_match_recall_counts_pairs_above_five_percent():
    from umereg.benchmarks.summary import summarize

    recs = [{"index": k, "rre_deg": 0.0, "rte_m": 0.0, "rmse_m": 0.0, "inlier_ratio": ir, "metadata": {}}
            for k, ir in enumerate([0.01, 0.2, 0.06, None])]
    s = summarize(recs, "3dmatch")
    assert s["feature_match_recall"] == pytest.approx(2 / 3)  # of the pairs that report matches
    assert s["inlier_ratio"] == pytest.approx(0.09)
    assert "feature_match_recall" not in summarize(recs, "kitti")  # a 3DMatch metric
