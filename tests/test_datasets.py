"""Dataset loaders: every list format's transform direction, checked on real KITTI scans.

For each format a tiny list with frames among 0-5 / 15 of the real sequence 00 is written
in that format's own convention (with the GT of ``kitti/pairs.txt``); the loader must give
back source = the right scan, T = pairs.txt's T, and T must align the scans (the inverse
must not). The shipped benchmark lists are checked against the SemanticKITTI poses.
"""

from __future__ import annotations

import json
import pickle
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from umereg.datasets import (
    KittiOdometry,
    Pair,
    PairDataset,
    PairList,
    load_3dmatch,
    load_3dmatch_pickle,
    load_fcgf_pickle,
    load_jsonl,
    load_loop_closure_list,
    load_pair_list,
    load_umeregrobust_list,
    nuscenes_layout,
    open_pairs,
    read_gt_log,
    read_kitti_calib,
    read_kitti_poses,
)
from umereg.errors import InputError
from umereg.geometry import KDTree, invert_T, transform_points, voxel_downsample

# pairs (source, target) among the real frames, chosen to include the largest motion (15 -> 0, 8.9 m)
TEST_PAIRS = [(15, 0), (1, 0), (3, 5)]


def _kitti_pairs_txt(shared: Path) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for line in (shared / "kitti" / "pairs.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        tok = line.split()
        T = np.eye(4)
        T[:3] = np.array(tok[5:], dtype=float).reshape(3, 4)
        out[(int(tok[1]), int(tok[2]))] = T
    return out


def _gt(shared: Path, src: int, tgt: int) -> np.ndarray:
    table = _kitti_pairs_txt(shared)
    if (src, tgt) in table:
        return table[(src, tgt)]
    return invert_T(table[(tgt, src)])


@lru_cache(maxsize=16)
def _scan(path: str) -> np.ndarray:
    raw = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    return raw


def _alignment(src: np.ndarray, tgt: np.ndarray, T: np.ndarray) -> float:
    """Median NN distance (m) of non-ground source points (0.3 m voxels, < 30 m) after T."""
    s = src[src[:, 2] > -1.3]
    s = voxel_downsample(s, 0.3)[0]
    s = s[np.linalg.norm(s, axis=1) < 30]
    d, _ = KDTree(tgt).nearest(transform_points(T, s))
    return float(np.median(d))


@lru_cache(maxsize=64)
def _alignment_of(src_name: str, tgt_name: str, T_bytes: bytes) -> tuple[float, float]:
    """(after T, after inv(T)) alignment of two real scans, keyed by file name (the same file in every layout)."""
    vel = _VELODYNE[0]
    s, t = _scan(str(vel / src_name)), _scan(str(vel / tgt_name))
    T = np.frombuffer(T_bytes).reshape(4, 4)
    return _alignment(s, t, T), _alignment(s, t, invert_T(T))


_VELODYNE: list[Path] = []


def _check_pair(pair: Pair, shared: Path, src: int, tgt: int) -> None:
    """Source / target are the right scans, T is pairs.txt's, and it aligns them (the inverse does not)."""
    assert Path(pair.source.path).name == f"{src:06d}.bin"
    assert Path(pair.target.path).name == f"{tgt:06d}.bin"
    assert Path(pair.source.path).resolve() == (shared / "kitti" / "sequences" / "00" / "velodyne" / f"{src:06d}.bin").resolve()
    T_ref = _gt(shared, src, tgt)
    np.testing.assert_allclose(pair.T_target_source, T_ref, atol=2e-4)
    _VELODYNE[:] = [shared / "kitti" / "sequences" / "00" / "velodyne"]
    # T is pairs.txt's to 2e-4: score with the reference, once per pair
    good, bad = _alignment_of(f"{src:06d}.bin", f"{tgt:06d}.bin", np.ascontiguousarray(T_ref).tobytes())
    assert good < 0.2, good
    assert bad > 2.5 * good, (good, bad)


@pytest.fixture(scope="module")
def kitti(shared_data: Path) -> KittiOdometry:
    return KittiOdometry(shared_data / "kitti")


# --------------------------------------------------------------------------- KITTI layout + poses


def test_kitti_layout_and_poses_match_pairs_txt(kitti: KittiOdometry, shared_data: Path):
    assert kitti.sequences == ["00"]
    assert kitti.frames("00") == [0, 1, 2, 3, 4, 5, 15]
    table = _kitti_pairs_txt(shared_data)
    assert len(table) == 21
    for (src, tgt), T in table.items():
        np.testing.assert_allclose(kitti.T("00", src, tgt), T, atol=2e-4)
    pl = kitti.pairs([("00", s, t) for s, t in TEST_PAIRS])
    assert isinstance(pl, PairDataset) and len(pl) == len(TEST_PAIRS)
    for p, (s, t) in zip(pl, TEST_PAIRS):
        _check_pair(p, shared_data, s, t)
        assert p.metadata["sequence"] == "00" and p.metadata["source_frame"] == s
        src_pts = p.load_source()
        assert src_pts.dtype == np.float64 and src_pts.shape[1] == 3 and len(src_pts) > 100_000


def test_kitti_separate_poses_dir_and_errors(shared_data: Path, tmp_path: Path):
    root = tmp_path / "kitti"
    (root / "sequences" / "00").mkdir(parents=True)
    (root / "sequences" / "00" / "velodyne").symlink_to(shared_data / "kitti" / "sequences" / "00" / "velodyne")
    (root / "sequences" / "00" / "calib.txt").symlink_to(shared_data / "kitti" / "sequences" / "00" / "calib.txt")
    with pytest.raises(InputError, match="no poses"):
        KittiOdometry(root).T("00", 1, 0)
    odo = KittiOdometry(root, poses_dir=shared_data / "kitti" / "poses")
    _check_pair(odo.pair(0, 15, 0), shared_data, 15, 0)  # '0' -> folder '00'
    with pytest.raises(InputError, match="sequence"):
        odo.pair("07", 1, 0)
    with pytest.raises(InputError, match="sequences"):
        KittiOdometry(tmp_path / "nowhere")


# --------------------------------------------------------------------------- list formats


def test_umeregrobust_npy_list(kitti: KittiOdometry, shared_data: Path, tmp_path: Path):
    meta = np.array([[0, s, t] for s, t in TEST_PAIRS], dtype=np.int64)  # [seq, src, tgt]
    gt = np.stack([_gt(shared_data, s, t) for s, t in TEST_PAIRS]).astype(np.float32)  # src -> tgt
    np.save(tmp_path / "mini_metadata.npy", meta)
    np.save(tmp_path / "mini_gt_tforms.npy", gt)
    for pl in (load_umeregrobust_list(kitti, tmp_path, "mini"),
               open_pairs(tmp_path / "mini_metadata.npy", odometry=kitti),
               load_umeregrobust_list(kitti, tmp_path / "mini_gt_tforms.npy", gt="poses")):
        assert len(pl) == 3
        for p, (s, t) in zip(pl, TEST_PAIRS):
            _check_pair(p, shared_data, s, t)


def test_nuscenes_layout_and_string_metadata(kitti: KittiOdometry, shared_data: Path, tmp_path: Path):
    # a nuScenes-style export: log-named sequence, LiDAR poses (no calib), string metadata
    log = "n015-2018-11-14-19-52-02+0800"
    root = tmp_path / "nusc"
    (root / "sequences" / log).mkdir(parents=True)
    (root / "sequences" / log / "velodyne").symlink_to(shared_data / "kitti" / "sequences" / "00" / "velodyne")
    (root / "poses").mkdir()
    lidar_poses = kitti.poses("00")
    np.savetxt(root / "poses" / f"{log}.txt", lidar_poses[:, :3, :].reshape(len(lidar_poses), 12))
    nus = nuscenes_layout(root)
    meta = np.array([[log, str(s), str(t)] for s, t in TEST_PAIRS])
    gt = np.stack([_gt(shared_data, s, t) for s, t in TEST_PAIRS]).astype(np.float32)
    np.save(tmp_path / "lonus_metadata.npy", meta)
    np.save(tmp_path / "lonus_gt_tforms.npy", gt)
    for pl in (load_umeregrobust_list(nus, tmp_path, "lonus"), load_umeregrobust_list(nus, tmp_path, "lonus", gt="poses")):
        for p, (s, t) in zip(pl, TEST_PAIRS):
            assert p.metadata["sequence"] == log
            _check_pair(p, shared_data, s, t)


def test_fcgf_pickle(kitti: KittiOdometry, shared_data: Path, tmp_path: Path):
    # FCGF / GeoTransformer: transform maps pcd1 / frame1 (source) into pcd0 / frame0 (target)
    entries = [{"seq_id": 0, "frame0": np.int64(t), "frame1": s, "transform": _gt(shared_data, s, t),
                "pcd0": f"downsampled/00/{t:06d}.npy", "pcd1": f"downsampled/00/{s:06d}.npy"} for s, t in TEST_PAIRS]
    path = tmp_path / "mini.pkl"
    path.write_bytes(pickle.dumps(entries))
    for pl in (load_fcgf_pickle(kitti, path), open_pairs(path, odometry=kitti)):
        for p, (s, t) in zip(pl, TEST_PAIRS):
            _check_pair(p, shared_data, s, t)


def test_loop_closure_list(kitti: KittiOdometry, shared_data: Path, tmp_path: Path):
    # 'seq i seq_db j' + 16 numbers: T maps frame i (source) into frame j (target)
    lines = ["seq i seq_db j mot1 mot2 mot3 mot4 mot5 mot6 mot7 mot8 mot9 mot10 mot11 mot12 mot13 mot14 mot15"]
    for s, t in TEST_PAIRS:
        lines.append(f"0 {s} 0 {t} " + " ".join(f"{v:.9f}" for v in _gt(shared_data, s, t).ravel()))
    path = tmp_path / "lc.txt"
    path.write_text("\n".join(lines) + "\n")
    for pl in (load_loop_closure_list(kitti, path), open_pairs(path, odometry=kitti)):
        for p, (s, t) in zip(pl, TEST_PAIRS):
            _check_pair(p, shared_data, s, t)


def test_generic_pair_list_and_jsonl(shared_data: Path, tmp_path: Path):
    vel = shared_data / "kitti" / "sequences" / "00" / "velodyne"
    rows = [f"{s:06d}.bin {t:06d}.bin " + " ".join(f"{v:.9f}" for v in _gt(shared_data, s, t).ravel()) for s, t in TEST_PAIRS]
    txt = tmp_path / "pairs.txt"
    txt.write_text("# src tgt T\n" + "\n".join(rows) + "\n")
    pl = load_pair_list(txt, base=vel)
    for p, (s, t) in zip(pl, TEST_PAIRS):
        _check_pair(p, shared_data, s, t)
    # absolute paths, 12 numbers (3x4), extra columns
    rows = [f"{vel / f'{s:06d}.bin'} {vel / f'{t:06d}.bin'} extra 1.5 " + " ".join(f"{v:.9f}" for v in _gt(shared_data, s, t)[:3].ravel())
            for s, t in TEST_PAIRS]
    txt2 = tmp_path / "pairs12.txt"
    txt2.write_text("\n".join(rows) + "\n")
    pl2 = open_pairs(txt2)
    assert pl2[0].metadata["columns"] == ["extra", "1.5"]
    for p, (s, t) in zip(pl2, TEST_PAIRS):
        _check_pair(p, shared_data, s, t)
    recs = [{"id": f"p{k}", "source": f"sequences/00/velodyne/{s:06d}.bin", "target": f"sequences/00/velodyne/{t:06d}.bin",
             "T_target_source": _gt(shared_data, s, t).tolist(), "metadata": {"sequence": "00"}}
            for k, (s, t) in enumerate(TEST_PAIRS)]
    js = tmp_path / "x.jsonl"
    js.write_text("".join(json.dumps(r) + "\n" for r in recs))
    pl3 = load_jsonl(js, base=shared_data / "kitti")
    assert [p.id for p in pl3] == ["p0", "p1", "p2"]
    for p, (s, t) in zip(pl3, TEST_PAIRS):
        _check_pair(p, shared_data, s, t)
    bad = tmp_path / "bad.txt"
    bad.write_text("a.bin b.bin 1 2 3\n")
    with pytest.raises(InputError, match="16 numbers"):
        load_pair_list(bad)


def test_shipped_example_lists_load(shared_data: Path):
    pl = load_pair_list(shared_data / "bunny" / "pairs.txt")
    assert len(pl) == 1 and pl[0].id == "bun045->bun000"
    assert abs(pl[0].metadata["rotation_deg"] - 34.28) < 0.1


# --------------------------------------------------------------------------- 3DMatch


def _threedmatch_pairs(shared: Path) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for line in (shared / "3dmatch" / "pairs.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        tok = line.split()
        src = int(tok[0].rsplit("_", 1)[1].split(".")[0])
        tgt = int(tok[1].rsplit("_", 1)[1].split(".")[0])
        out[(src, tgt)] = np.array(tok[-16:], dtype=float).reshape(4, 4)
    return out


def _fragment_alignment(pair: Pair) -> tuple[float, float]:
    """NN distances (m) of the overlapping fragment points after T and after its inverse."""
    s, t = pair.load()
    s = voxel_downsample(s, 0.05)[0]
    tree = KDTree(t)
    # the overlapping share (~half): the 25th percentile of NN distances
    good = np.quantile(tree.nearest(transform_points(pair.T_target_source, s))[0], 0.25)
    bad = np.quantile(tree.nearest(transform_points(invert_T(pair.T_target_source), s))[0], 0.25)
    return float(good), float(bad)


def test_3dmatch_gt_log_direction(shared_data: Path):
    gt_dir = shared_data / "benchmarks" / "3dmatch" / "gt_logs"
    entries = read_gt_log(gt_dir / "3DMatch" / "7-scenes-redkitchen" / "gt.log")
    assert all(i < j for i, j, _ in entries)
    pl = load_3dmatch(shared_data / "3dmatch", gt_dir, "3DMatch", scenes=["7-scenes-redkitchen"])
    assert len(pl) == len(entries)
    by_id = {p.id: p for p in pl}
    ref = _threedmatch_pairs(shared_data)
    assert set(ref) == {(5, 0), (6, 0)}
    for (src, tgt), T in ref.items():
        p = by_id[f"7-scenes-redkitchen/{src}-{tgt}"]  # gt.log "0 5": T maps cloud_bin_5 into cloud_bin_0
        assert Path(p.source.path).name == f"7-scenes-redkitchen_{src}.ply"
        np.testing.assert_allclose(p.T_target_source, T, atol=1e-6)
        assert 0 < p.metadata["overlap"] <= 1
        good, bad = _fragment_alignment(p)
        assert good < 0.02 and bad > 2.5 * good, (good, bad)
    pk = load_3dmatch_pickle(shared_data / "3dmatch", shared_data / "benchmarks" / "3dmatch" / "3DMatch.pkl")
    pk_ids = {p.id: p for p in pk}
    for (src, tgt), T in ref.items():
        np.testing.assert_allclose(pk_ids[f"7-scenes-redkitchen/{src}-{tgt}"].T_target_source, T, atol=1e-3)


# --------------------------------------------------------------------------- shipped KITTI lists vs poses


@pytest.fixture(scope="module")
def kitti_all(shared_data: Path, tmp_path_factory) -> KittiOdometry:
    """All SemanticKITTI sequences' poses (no scans); seq 00's Tr for every sequence (close enough
    to tell a transform from its inverse: the shipped lists' GT is ICP-refined anyway)."""
    root = tmp_path_factory.mktemp("kitti_all")
    for s in range(11):
        (root / "sequences" / f"{s:02d}" / "velodyne").mkdir(parents=True)
    Tr = read_kitti_calib(shared_data / "kitti" / "sequences" / "00" / "calib.txt")
    return KittiOdometry(root, poses_dir=shared_data / "benchmarks" / "semantickitti_poses", calib=Tr)


def _agrees(T_list: np.ndarray, T_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from umereg.metrics import registration_errors

    return registration_errors(T_list, T_pose)


def test_shipped_kitti_lists_direction_vs_poses(kitti_all: KittiOdometry, shared_data: Path):
    bench = shared_data / "benchmarks"
    lists: list[PairList] = [
        load_umeregrobust_list(kitti_all, bench / "umeregrobust" / "kitti", "test"),
        load_umeregrobust_list(kitti_all, bench / "umeregrobust" / "kitti", "rotkitti"),
        load_umeregrobust_list(kitti_all, bench / "umeregrobust" / "kitti", "lokitti"),
        load_fcgf_pickle(kitti_all, bench / "kitti_10m_fcgf" / "test.pkl"),
        load_loop_closure_list(kitti_all, bench / "kitti_loop_closure" / "test_0_10.txt"),
        open_pairs(bench / "kitti_10m" / "test.txt", odometry=kitti_all),
    ]
    for pl in lists:
        assert len(pl) > 100
        T_list = np.stack([p.T_target_source for p in pl])
        T_pose = np.stack([kitti_all.poses(p.metadata["sequence"])[p.metadata["target_frame"]] for p in pl])
        T_pose = invert_T(T_pose) @ np.stack([kitti_all.poses(p.metadata["sequence"])[p.metadata["source_frame"]] for p in pl])
        rre, rte = _agrees(T_list, T_pose)
        _, rte_inv = _agrees(T_list, invert_T(T_pose))
        rot = np.array([p.metadata["rotation_deg"] for p in pl])
        far = (np.linalg.norm(T_pose[:, :3, 3], axis=1) > 3) & (rot < 150)  # near 180 deg, T ~ inv(T)
        # the lists' GT is ICP-refined and a few entries disagree with the poses by a few degrees
        # (one LoKITTI entry by 179 deg): the direction must hold for (nearly) all
        assert np.mean((rre < 2.0) & (rte < 1.0)) > 0.8, pl.name
        assert np.mean(rte[far] < rte_inv[far]) > 0.99, pl.name
    rot = lists[1]
    assert min(p.metadata["rotation_deg"] for p in rot) > 28


def test_pair_validation():
    with pytest.raises(InputError, match="4x4"):
        Pair(np.zeros((5, 3)), np.zeros((5, 3)), np.eye(3))
    p = Pair(np.zeros((5, 3)), lambda: np.ones((4, 3)), np.eye(4)[:3])
    assert p.T_target_source.shape == (4, 4) and p.load_target().shape == (4, 3)
    pl = PairList("x", [Pair(np.zeros((2, 3)), np.zeros((2, 3)), np.eye(4), {"id": "a"}) for _ in range(3)])
    assert [q.id for q in pl] == ["a", "a#2", "a#3"]
    with pytest.raises(InputError, match="poses"):
        read_kitti_poses("/nonexistent/poses.txt")


def test_nuscenes_pcd_bin_scans(shared_data: Path, tmp_path: Path):
    sweep = next((shared_data / "nuscenes").glob("*.pcd.bin"))
    vel = tmp_path / "sequences" / "scene-0001" / "velodyne"
    vel.mkdir(parents=True)
    for i in range(2):
        (vel / f"{i:06d}.pcd.bin").symlink_to(sweep)
    (tmp_path / "poses").mkdir()
    np.savetxt(tmp_path / "poses" / "scene-0001.txt", np.tile(np.eye(4)[:3].ravel(), (2, 1)))
    nus = nuscenes_layout(tmp_path)
    p = nus.pair("scene-0001", 1, 0)
    assert p.source.path.endswith("000001.pcd.bin")
    np.testing.assert_allclose(p.T_target_source, np.eye(4))
    pts = p.load_source()
    raw = np.fromfile(sweep, dtype=np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(pts, raw[:, :3].astype(np.float64))
