"""The hard synthetic lists (``synthetic_hard_v1``: tilted, fov, beams32, beams16), the wide
summary bins (the real-KITTI variants: tests/test_kitti_pairs.py).

The build test uses a tiny variant of the spec (one 16-frame sequence of the cheap
16-beam sensor in world 1003, every list on it): ~5 s for the first build (world
generation), ~2 s for the second.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from umereg.benchmarks.summary import summarize
from umereg.benchmarks.synthetic import (
    HARD_LIST_NAMES,
    SPEC_HARD_V1,
    SPEC_V1,
    SynthSequence,
    ensure_synthetic_benchmark,
    held_out_sensors,
    held_out_sensors_hard,
    open_synthetic,
    spec_for_lists,
    tilt_roll_pitch,
)
from umereg.errors import InputError

def tiny_spec(version: str = "hard_tiny") -> dict:
    lists = {}
    for name, cfg in SPEC_HARD_V1["lists"].items():
        c = dict(cfg, sequences=["03"])
        if "counts" in c:
            c["counts"] = [2, 1, 1, 1, 1]
        if "n" in c:
            c["n"] = 3
        lists[name] = c
    return dict(SPEC_HARD_V1, version=version, sequences=[SynthSequence("03", 1003, "bench16", 16, 1003)], lists=lists)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return ensure_synthetic_benchmark(tmp_path_factory.mktemp("hard") / "a", spec=tiny_spec())


def _ground_normal(pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Unit normal (z > 0) of the dominant plane within 20 m: RANSAC, then a least-squares refit."""
    p = pts[np.linalg.norm(pts[:, :2], axis=1) < 20.0]
    best, inl = -1, None
    for _ in range(300):
        s = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        ok = np.abs((p - s[0]) @ n) < 0.08
        if ok.sum() > best:
            best, inl = int(ok.sum()), ok
    q = p[inl] - p[inl].mean(0)
    n = np.linalg.svd(q, full_matrices=False)[2][-1]
    return n if n[2] > 0 else -n


def test_hard_tiny_build_is_deterministic_and_loads(tiny: Path, tmp_path: Path):
    b = ensure_synthetic_benchmark(tmp_path / "b", spec=tiny_spec())
    assert (tiny / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
    for name in HARD_LIST_NAMES:
        assert (tiny / f"benchmarks/{name}.jsonl").read_bytes() == (b / f"benchmarks/{name}.jsonl").read_bytes()
    man = json.loads((tiny / "manifest.json").read_text())
    assert man["version"] == "hard_tiny" and set(man["lists"]) == set(HARD_LIST_NAMES)
    assert all(s["world_seed"] >= 1003 for s in man["spec"]["sequences"])
    for name in HARD_LIST_NAMES:
        pl = open_synthetic(name, tiny)
        assert len(pl) == man["lists"][name]["n_pairs"] > 0
        assert len({p.id for p in pl}) == len(pl)
        for p in pl:
            assert "overlap" in p.metadata and p.metadata["sensor"] == "bench16"
            src, tgt = p.load()
            assert len(src) > 100 and len(tgt) > 100
    rot = open_synthetic("beams32", tiny)
    assert all(p.metadata["rotation_deg"] >= 30.0 and p.metadata["distance_m"] <= 30.0 for p in rot)
    assert all(p.metadata["distance_m"] < 30.0 for p in open_synthetic("beams16", tiny))
    assert ensure_synthetic_benchmark(tiny, spec=tiny_spec()) == tiny  # cached: no rebuild
    with pytest.raises(InputError, match="holds no list"):
        _open_v1_as_hard(tmp_path)


def _open_v1_as_hard(tmp_path: Path):
    fake = tmp_path / "v1like"
    fake.mkdir()
    (fake / "manifest.json").write_text(json.dumps({"generator": "umereg.benchmarks.synthetic", "version": "synthetic_v1",
                                                    "lists": {"kitti": {}}, "simulator": {}}))
    return open_synthetic("tilted", fake)


def test_tilted_sources_are_cast_from_a_tilted_sensor(tiny: Path):
    """The ground plane's normal in the tilted source frame leans by the mount's tilt; in the
    level scan of the same frame it is within the terrain's slope of vertical."""
    rng = np.random.default_rng(0)
    pl = open_synthetic("tilted", tiny)
    for p in pl:
        md = p.metadata
        assert 5.0 - 1e-3 <= md["tilt_deg"] <= 20.0 + 1e-3
        tilted = np.fromfile(p.source.path, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
        level = np.fromfile(tiny / f"sequences/03/velodyne/{md['source_frame']:06d}.bin", dtype="<f4").reshape(-1, 4)
        n_t = _ground_normal(tilted, rng)
        n_l = _ground_normal(level[:, :3].astype(np.float64), rng)
        lean_t, lean_l = np.degrees(np.arccos(n_t[2])), np.degrees(np.arccos(n_l[2]))
        assert lean_l < 3.0
        assert abs(lean_t - md["tilt_deg"]) < 3.0, (p.id, lean_t, md["tilt_deg"])
        # the GT holds the tilt: the source's ground normal, rotated into the target frame, is
        # (nearly) the target's vertical
        tgt_pts = p.target()
        n_tgt = _ground_normal(tgt_pts, rng)
        R = p.T_target_source[:3, :3]
        if p.source.transform is not None:  # an augmented pair: the loader rotates the source
            R = R @ np.asarray(p.source.transform)[:3, :3]
        assert np.degrees(np.arccos(np.clip(abs((R @ n_t) @ n_tgt), -1, 1))) < 4.0


def test_fov_sources_keep_only_the_azimuth_window(tiny: Path):
    pl = open_synthetic("fov", tiny)
    for p in pl:
        md = p.metadata
        assert 120.0 <= md["fov_deg"] <= 180.0
        cut = np.fromfile(p.source.path, dtype="<f4").reshape(-1, 4)
        full = np.fromfile(tiny / f"sequences/03/velodyne/{md['source_frame']:06d}.bin", dtype="<f4").reshape(-1, 4)
        az = (np.degrees(np.arctan2(cut[:, 1], cut[:, 0])) - md["fov_centre_deg"] + 180.0) % 360.0 - 180.0
        assert np.abs(az).max() <= md["fov_deg"] / 2 + 1e-3
        az_full = (np.degrees(np.arctan2(full[:, 1], full[:, 0])) - md["fov_centre_deg"] + 180.0) % 360.0 - 180.0
        inside = np.abs(az_full) <= md["fov_deg"] / 2
        np.testing.assert_array_equal(cut, full[inside])  # the same points, nothing else
        assert md["n_points_source"] == len(cut) < md["n_points_full"] == len(full)
        assert p.source.transform is None  # GT is the pose pair's


def test_hard_sensors_differ_from_the_training_sensors():
    from umereg.sim.sensors import SENSORS

    hard = held_out_sensors_hard()
    assert {k: s.n_beams for k, s in hard.items()} == {"bench32": 32, "bench16": 16}
    others = list(SENSORS.values()) + list(held_out_sensors().values())
    for s in hard.values():
        assert s.name not in SENSORS
        for o in others:
            same_table = s.n_beams == o.n_beams and np.allclose(s.elevations_deg, o.elevations_deg)
            assert not same_table and s.azimuth_steps != o.azimuth_steps and s.mount_height != o.mount_height
    names = {s.sensor for s in SPEC_HARD_V1["sequences"]}
    assert names.isdisjoint(SENSORS) and names <= set(hard) | set(held_out_sensors())
    v1_worlds = {s.world_seed for s in SPEC_V1["sequences"]}
    assert all(s.world_seed >= 1000 and s.world_seed not in v1_worlds for s in SPEC_HARD_V1["sequences"])


def test_tilt_roll_pitch_matches_mount_tilt():
    from umereg.sim import mount_tilt_T

    rng = np.random.default_rng(1)
    tilt, az = rng.uniform(5, 20, 50), rng.uniform(-180, 180, 50)
    roll, pitch = tilt_roll_pitch(tilt, az)
    for t, r, p in zip(tilt, roll, pitch):
        z = mount_tilt_T(r, p)[:3, 2]
        assert np.degrees(np.arccos(z[2])) == pytest.approx(t, abs=1e-9)


def test_spec_for_lists():
    assert spec_for_lists(["kitti", "rotkitti"]) is None and spec_for_lists(None) is None
    assert spec_for_lists(["tilted", "fov", "beams32", "beams16"]) is SPEC_HARD_V1
    with pytest.raises(InputError, match="own benchmark"):
        spec_for_lists(["kitti", "tilted"])


def test_summary_wide_bins():
    recs = []
    for k, (d, ov, ok) in enumerate([(3, 0.8, True), (9, 0.6, False), (15, 0.4, True), (25, 0.2, True), (45, 0.1, False)]):
        recs.append({"index": k, "rre_deg": 0.1 if ok else 20.0, "rte_m": 0.05 if ok else 9.0, "time_s": 1.0,
                     "metadata": {"distance_m": d, "overlap": ov}})
    s = summarize(recs)
    assert {b: v["n_pairs"] for b, v in s["by_distance_wide"].items()} == {"[0,10)": 2, "[10,20)": 1, "[20,30)": 1,
                                                                         "[30,50)": 1}
    assert s["by_distance_wide"]["[0,10)"]["rr_normal"] == pytest.approx(0.5)
    assert {b: v["n_pairs"] for b, v in s["by_overlap_wide"].items()} == {"[0,0.3)": 2, "[0.3,0.5)": 1, "[0.5,1]": 2}
    assert s["by_overlap_wide"]["[0,0.3)"]["rr_normal"] == pytest.approx(0.5)
    assert "by_overlap_wide" not in summarize([{k: v for k, v in r.items() if k != "metadata"} for r in recs])
