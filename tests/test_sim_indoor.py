"""Tests of the indoor RGB-D simulator ``umereg.sim.indoor`` (small frame counts and a
stride-4 camera, well under 30 s with a warm numba cache; the very first run also
compiles the kernels)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from umereg.datasets.threedmatch import load_3dmatch, read_gt_log
from umereg.errors import InputError
from umereg.io import read_points
from umereg.sim import indoor
from umereg.sim.indoor import _raycast as rc
from umereg.sim.raycast import PRIM_BOX, PRIM_CYLINDER

SCENE = 3  # a 4-room apartment
FAST = indoor.get_camera("kinect", stride=4)  # 160 x 120 samples


def _look(x, y, z, yaw, pitch=0.0):
    """T_world_camera at (x, y, z) looking along heading ``yaw`` (rad), pitched up by ``pitch``."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, np.cross(f, r), f, (x, y, z)
    return T


@pytest.fixture(scope="module")
def scene():
    return indoor.cached_scene(SCENE)


@pytest.fixture(scope="module")
def frags():
    return indoor.make_scene_fragments(SCENE, 4, frames_per_fragment=10, camera=FAST)


# ----------------------------------------------------------------------------- rooms


def test_scene_deterministic_and_varied():
    a, b = indoor.generate_scene(7), indoor.generate_scene(7)
    for k in a.prims:
        assert np.array_equal(a.prims[k], b.prims[k]), k
    assert a.bounds == b.bounds and a.height == b.height
    c = indoor.generate_scene(8)
    assert c.n_prims != a.n_prims or not np.array_equal(c.prims["center"], a.prims["center"])
    for s in range(6):
        for n in (1, 4):
            sc = indoor.generate_scene(s, n_rooms=n)
            assert sc.n_rooms == n and len(sc.rooms) == n
            assert len([d for d in sc.doors if not d["outer"]]) == n - 1  # one door per interior cut
            assert 2.4 <= sc.height <= 3.0
            kinds = {indoor.KIND_NAMES[k] for k in np.unique(sc.prims["kind"])}
            assert "wall" in kinds and len(kinds) >= 6


def _interior_points(p, k, rng, n=150):
    h, t = p["half"][k], p["ptype"][k]
    u = rng.uniform(-1, 1, (3 * n, 3))
    if t == PRIM_CYLINDER:
        u = u[u[:, 0] ** 2 + u[:, 1] ** 2 <= 1]
    elif t != PRIM_BOX:
        u = u[(u ** 2).sum(1) <= 1]
    return (u[:n] * h * 0.98) @ p["rot"][k].T + p["center"][k]


def test_objects_do_not_interpenetrate():
    rng = np.random.default_rng(0)
    for seed in (SCENE, 5, 11):
        sc = indoor.cached_scene(seed)
        p = sc.prims
        args = lambda m: (p["ptype"][m], p["center"][m], p["rot"][m], p["half"][m])  # noqa: E731
        objs = np.unique(p["obj"][p["obj"] >= 0])
        assert len(objs) >= 15
        for o in objs:
            mine = p["obj"] == o
            pts = np.concatenate([_interior_points(p, k, rng) for k in np.flatnonzero(mine)])
            assert rc.inside_any(pts, *args(mine), 0.0).all()  # the check itself works
            assert not rc.inside_any(pts, *args(~mine), -0.001).any(), (seed, o)
        # every object lies inside the apartment, below the ceiling
        pts = p["center"][p["obj"] >= 0]
        x0, x1, y0, y1 = sc.bounds
        assert (pts[:, 0] > x0).all() and (pts[:, 0] < x1).all() and (pts[:, 1] > y0).all() and (pts[:, 1] < y1).all()
        assert (pts[:, 2] > 0).all() and (pts[:, 2] < sc.height).all()


# ----------------------------------------------------------------------------- camera


def test_camera_wall_at_2m_noise_and_range():
    room = indoor.empty_room(8.0, 4.0, 2.6)
    cam = indoor.get_camera("kinect")
    T = _look(6.0, 2.0, 1.3, 0.0)  # the wall x = 8 is 2 m ahead, perpendicular to the optical axis
    ideal, ids = indoor.render_depth(room, T, cam, ideal=True, return_ids=True)
    assert ideal.shape == cam.shape == (240, 320)
    wall = (ids >= 0) & (room.kind_of(ids) == indoor.KIND_NAMES.index("wall"))
    assert wall.mean() > 0.5
    np.testing.assert_allclose(ideal[wall], 2.0, atol=1e-6)
    d = indoor.render_depth(room, T, cam, np.random.default_rng(0))
    w = wall & (d > 0)
    assert w.sum() > 0.9 * wall.sum()
    sig = cam.sigma(2.0)
    assert abs(sig - (0.0012 + 0.0019 * 1.6 ** 2)) < 1e-12
    err = d[w] - 2.0
    assert abs(err.mean()) < 0.3 * sig
    assert 0.85 * sig < err.std() < 1.2 * sig
    assert np.allclose(d[w] * 1000, np.round(d[w] * 1000), atol=1e-3)  # 1 mm quantisation
    # looking down the long room from 1 m: the far wall (7 m) is out of range
    T2 = _look(1.0, 2.0, 1.3, 0.0)
    d2 = indoor.render_depth(room, T2, cam, np.random.default_rng(1))
    assert d2.max() <= cam.max_depth and (d2 == 0).mean() > 0.2
    pts = indoor.depth_to_points(d2, cam)
    assert np.linalg.norm(pts, axis=1).max() < cam.max_ray_length() and pts[:, 2].max() <= 4.5


def test_camera_grazing_dark_and_flying_pixels():
    cam = indoor.get_camera("kinect")
    # grazing: standing next to the side wall y = 0 and looking along it
    room = indoor.empty_room(4.5, 4.0, 2.6)
    T = _look(1.0, 0.4, 1.3, math.radians(20.0))
    z, cosi, _, ids = indoor.cast_frame(room, T, cam)
    valid = np.isfinite(z) & (z > cam.min_depth) & (z < cam.max_depth)
    inc = np.degrees(np.arccos(np.clip(cosi, 0, 1)))
    d = indoor.render_depth(room, T, cam, np.random.default_rng(2))
    graze = valid & (inc > 80.5)
    assert graze.sum() > 500
    assert (d[graze] == 0).all()
    ok = valid & (inc < 60)
    assert (d[ok] > 0).mean() > 0.97
    # dark walls lose most of their depth
    dark = indoor.empty_room(8.0, 4.0, 2.6, wall_albedo=0.03)
    T2 = _look(6.0, 2.0, 1.3, 0.0)
    d_dark, ids_dark = indoor.render_depth(dark, T2, cam, np.random.default_rng(3), return_ids=True)
    _, _, _, ids_all = indoor.cast_frame(dark, T2, cam)
    on_wall = ids_all >= 0
    assert 0.8 < (d_dark[on_wall] == 0).mean() < 0.97
    # flying pixels: a box 1 m in front of the wall, depths mixed between the two surfaces
    boxed = indoor.empty_room(8.0, 4.0, 2.6, boxes=[((7.0, 2.0, 1.3), (0.1, 0.4, 0.4), 0.6)])
    zb, _, _, _ = indoor.cast_frame(boxed, T2, cam)
    d_b = indoor.render_depth(boxed, T2, cam, np.random.default_rng(4))
    mixed = (d_b > 0.9 + 0.05) & (d_b < 2.0 - 0.05) & (np.abs(d_b - zb) > 0.05)
    pad = np.pad(zb, 1, mode="edge")
    jump = np.max([np.abs(pad[1 + dy:1 + dy + zb.shape[0], 1 + dx:1 + dx + zb.shape[1]] - zb)
                   for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0))], axis=0)
    edge = jump > 0.5
    assert 500 < edge.sum() < 5000 and mixed[~edge].sum() == 0  # only at depth edges
    assert 0.5 * cam.flying_prob < mixed.sum() / edge.sum() < 1.2 * cam.flying_prob
    assert indoor.render_depth(boxed, T2, indoor.get_camera("kinect", flying_prob=0.0),
                               np.random.default_rng(4))[mixed].tolist() != d_b[mixed].tolist()


def test_depth_back_projection_is_exact(scene):
    poses = indoor.generate_walk(scene, 30, seed=1)
    for k in (0, 29):
        d = indoor.render_depth(scene, poses[k], FAST, ideal=True)
        p = indoor.depth_to_points(d, FAST)
        w = p @ poses[k][:3, :3].T + poses[k][:3, 3]
        assert len(w) > 0.5 * d.size
        assert scene.surface_distance(w).max() < 1e-5


# ----------------------------------------------------------------------------- walks


def test_walk_is_smooth_clear_and_prefix_stable(scene):
    T = indoor.generate_walk(scene, 600, seed=0)
    assert T.shape == (600, 4, 4)
    R = T[:, :3, :3]
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-9
    p = T[:, :3, 3]
    assert p[:, 2].min() >= 1.2 - 0.02 and p[:, 2].max() <= 1.7 + 0.02
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert step.max() < 0.04 and 0.004 < step.mean() < 0.025
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 2.0 and ang.mean() > 0.2
    assert scene.surface_distance(p).min() >= 0.3
    assert np.array_equal(indoor.generate_walk(scene, 250, seed=0), T[:250])
    assert not np.array_equal(indoor.generate_walk(scene, 250, seed=1), T[:250])


# ----------------------------------------------------------------------------- fragments


def test_fragments_deterministic_and_exact(frags, scene):
    again = indoor.make_scene_fragments(SCENE, 4, frames_per_fragment=10, camera=FAST, indices=[2])
    f2 = frags.fragments[2]
    assert np.array_equal(again.fragments[0].points, f2.points)
    assert np.array_equal(again.fragments[0].T_world_fragment, f2.T_world_fragment)
    np.testing.assert_array_equal(f2.T_world_fragment, frags.poses[20])  # frame = first camera
    x0, x1, y0, y1 = scene.bounds
    for f in frags.fragments:
        assert f.points.dtype == np.float64 and f.points.shape[1] == 3 and len(f) > 2000
        w = f.world_points()
        e = 0.2 + 0.05  # window / door recesses reach through the 20 cm outer walls
        assert (w[:, 0] > x0 - e).all() and (w[:, 0] < x1 + e).all()
        assert (w[:, 1] > y0 - e).all() and (w[:, 1] < y1 + e).all()
        assert (w[:, 2] > -0.05).all() and (w[:, 2] < scene.height + 0.05).all()
        inside = (w[:, 0] > x0 - 0.03) & (w[:, 0] < x1 + 0.03) & (w[:, 1] > y0 - 0.03) & (w[:, 1] < y1 + 0.03)
        assert inside.mean() > 0.97
        dist = scene.surface_distance(w)
        assert np.median(dist) < 0.006 and np.quantile(dist, 0.95) < 0.03, f
        # one point per 2.5 cm voxel
        keys = np.floor(f.points / 0.025).astype(np.int64)
        assert len(np.unique(keys, axis=0)) == len(keys)


# ----------------------------------------------------------------------------- pairs


def test_overlap_self_far_and_pairs(frags):
    f0, f1 = frags.fragments[0], frags.fragments[1]
    assert indoor.fragment_overlap(f0, f0) == 1.0
    far = indoor.Fragment(index=99, points=f0.points, T_world_fragment=f0.T_world_fragment @ np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 100.0], [0, 0, 0, 1]]), frames=(0, 1), n_views=f0.n_views)
    assert indoor.fragment_overlap(f0, far) == 0.0
    ov01 = indoor.fragment_overlap(f0, f1)
    assert ov01 == indoor.fragment_overlap(f1, f0) and 0.3 < ov01 <= 1.0  # consecutive fragments overlap
    pairs = indoor.fragment_pairs(frags, 0.0, 1.0)
    assert [(p.i, p.j) for p in pairs] == sorted((p.i, p.j) for p in pairs) and all(p.i < p.j for p in pairs)
    fr = {f.index: f for f in frags.fragments}
    for p in pairs:
        T = np.linalg.inv(fr[p.i].T_world_fragment) @ fr[p.j].T_world_fragment
        np.testing.assert_array_equal(p.T_target_source, T)
        # T maps source j into target i: directional overlap agrees, the inverse does not
        small_is_j = len(fr[p.j]) <= len(fr[p.i])
        if small_is_j and p.overlap > 0.2:
            assert abs(indoor.overlap_ratio(fr[p.j].points, fr[p.i].points, T) - p.overlap) < 0.02
            assert indoor.overlap_ratio(fr[p.j].points, fr[p.i].points, np.linalg.inv(T)) < p.overlap - 0.05
    hi = indoor.fragment_pairs(frags, 0.3, 1.0)
    lo = indoor.fragment_pairs(frags, 0.1, 0.3)
    assert all(p.overlap > 0.3 for p in hi) and all(0.1 < p.overlap <= 0.3 for p in lo)
    assert {(p.i, p.j) for p in hi}.isdisjoint({(p.i, p.j) for p in lo})


def test_writer_gt_log_round_trip(tmp_path):
    out = indoor.write_indoor_scene(tmp_path / "sim-scene", SCENE, 3, frames_per_fragment=6, camera=FAST,
                                    min_overlap=0.0)
    meta = json.loads((out / "scene.json").read_text())
    Tw = {f["index"]: np.array(f["T_world_fragment"]) for f in meta["fragments"]}
    entries = read_gt_log(out / "gt.log")
    assert len(entries) == meta["stats"]["pairs_in_gt_log"] >= 2
    header = (out / "gt.log").read_text().splitlines()[0].split()
    assert len(header) == 3 and header[2] == "3"
    for i, j, T in entries:
        assert i < j
        np.testing.assert_array_equal(T, np.linalg.inv(Tw[i]) @ Tw[j])  # maps cloud_bin_j into cloud_bin_i
    # the files alone confirm the direction: T moves cloud_bin_j onto cloud_bin_i
    i, j, T = entries[0]
    src = np.asarray(read_points(out / f"cloud_bin_{j}.ply"), dtype=np.float64)
    tgt = np.asarray(read_points(out / f"cloud_bin_{i}.ply"), dtype=np.float64)
    assert indoor.overlap_ratio(src, tgt, T) > indoor.overlap_ratio(src, tgt, np.linalg.inv(T)) + 0.1
    pl = load_3dmatch(tmp_path, tmp_path)
    assert len(pl.pairs) == len(entries)
    p0 = pl.pairs[0]
    assert p0.metadata["source_frame"] == j and p0.metadata["target_frame"] == i
    assert abs(p0.metadata["overlap"] - float((out / "gt_overlap.log").read_text().split()[2])) < 1e-9
    np.testing.assert_array_equal(p0.T_target_source, T)
    # deterministic files (timings aside)
    out2 = indoor.write_indoor_scene(tmp_path / "again", SCENE, 3, frames_per_fragment=6, camera=FAST,
                                     min_overlap=0.0)
    for name in ("gt.log", "gt_overlap.log", "cloud_bin_0.ply", "cloud_bin_2.ply"):
        assert (out / name).read_bytes() == (out2 / name).read_bytes(), name


# ----------------------------------------------------------------------------- errors


def test_bad_arguments_raise_input_error(scene, frags, tmp_path):
    good = _look(1.0, 1.0, 1.3, 0.0)
    bad_calls = [
        lambda: indoor.generate_scene(-1),
        lambda: indoor.generate_scene(1.5),
        lambda: indoor.generate_scene(1, n_rooms=5),
        lambda: indoor.get_camera("lidar"),
        lambda: indoor.get_camera("kinect", fx=-5.0),
        lambda: indoor.get_camera("kinect", stride=0),
        lambda: indoor.get_camera("kinect", min_depth=5.0),
        lambda: indoor.get_camera("kinect", flying_prob=2.0),
        lambda: indoor.get_camera("kinect", nonsense=1),
        lambda: indoor.render_depth(scene, np.eye(3), FAST, np.random.default_rng(0)),
        lambda: indoor.render_depth(scene, good * 2, FAST, np.random.default_rng(0)),
        lambda: indoor.render_depth(scene, good, FAST, rng=0),
        lambda: indoor.depth_to_points(np.zeros((10, 10)), FAST),
        lambda: indoor.generate_walk(scene, 0),
        lambda: indoor.generate_walk(scene, 10, seed=-1),
        lambda: indoor.generate_walk(scene, 10, height_range=(1.2, 2.9)),
        lambda: indoor.make_fragments(scene, np.zeros((5, 4, 4)), FAST, frames_per_fragment=0),
        lambda: indoor.make_fragment(scene, np.tile(good, (2, 1, 1)), FAST, fusion="magic"),
        lambda: indoor.make_fragment(scene, np.tile(good, (2, 1, 1)), FAST, voxel_size=0.0),
        lambda: indoor.make_fragment(scene, np.tile(good, (2, 1, 1)), FAST, min_views=0),
        lambda: indoor.make_scene_fragments(SCENE, 0),
        lambda: indoor.make_scene_fragments(-2, 2),
        lambda: indoor.fragment_pairs(frags, 0.5, 0.3),
        lambda: indoor.fragment_pairs(frags, -0.1, 0.3),
        lambda: indoor.fragment_pairs([1, 2], 0.1, 0.3),
        lambda: indoor.overlap_ratio(np.zeros((3, 2)), np.zeros((3, 3)), np.eye(4)),
        lambda: indoor.overlap_ratio(np.zeros((3, 3)), np.zeros((3, 3)), np.eye(4), radius=0),
        lambda: indoor.empty_room(0.1, 4, 2.6),
        lambda: indoor.write_indoor_scene(tmp_path / "x", SCENE, 1, min_overlap=0.8, max_overlap=0.2),
    ]
    for k, call in enumerate(bad_calls):
        with pytest.raises(InputError):
            call()
            pytest.fail(f"call {k} did not raise")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError):
        indoor.write_indoor_scene(f, SCENE, 1, frames_per_fragment=2, camera=FAST)


def test_benchmark_lists_load_like_3dmatch(tmp_path):
    from umereg.datasets.threedmatch import load_3dmatch
    from umereg.sim.indoor.lists import build_indoor_lists

    info = build_indoor_lists(tmp_path, scene_seeds=(7,), n_fragments=3, progress=False)
    assert (tmp_path / "sim-scene-7" / "cloud_bin_2.ply").is_file()
    for lst in ("3DMatch", "3DLoMatch"):
        pairs = load_3dmatch(tmp_path, tmp_path, lst)
        assert len(pairs) == info["lists"][lst]["total"]
        lo, hi = info["lists"][lst]["overlap"]
        assert all(lo < p.metadata["overlap"] <= hi and Path(p.source.path).is_file() for p in pairs)


def test_make_benchmark_indoor_builds_once_into_the_cache(tmp_path, monkeypatch):
    """``umereg make-benchmark --dataset indoor``: the held-out lists into $UMEREG_CACHE,
    built once and then reused (a stand-in builder: the real one takes minutes)."""
    from typer.testing import CliRunner

    from umereg.cli import app
    from umereg.sim.indoor import lists

    calls = []

    def fake_build(root, *a, **k):
        calls.append(Path(root))
        info = {"scene_seeds": list(lists.HELD_OUT_SCENES), "lists": {"3DMatch": {"total": 5}, "3DLoMatch": {"total": 2}}}
        Path(root).mkdir(parents=True, exist_ok=True)
        (Path(root) / "lists.json").write_text(json.dumps(info))
        return info

    monkeypatch.setattr(lists, "build_indoor_lists", fake_build)
    monkeypatch.setenv("UMEREG_CACHE", str(tmp_path / "cache"))
    runner = CliRunner()
    for rebuild in ([], [], ["--rebuild"]):
        res = runner.invoke(app, ["make-benchmark", "--dataset", "indoor", *rebuild])
        assert res.exit_code == 0, res.output
        assert '"3DMatch": 5' in res.output and "--dataset 3dmatch" in res.output
    assert calls == [tmp_path / "cache" / "indoor_lists_v1"] * 2  # first run and --rebuild
    res = runner.invoke(app, ["make-benchmark", "--dataset", "indoor", "--root", str(tmp_path / "mine")])
    assert res.exit_code == 0 and calls[-1] == tmp_path / "mine"
    res = runner.invoke(app, ["make-benchmark", "--dataset", "cave"])
    assert res.exit_code == 2 and "indoor" in res.output
