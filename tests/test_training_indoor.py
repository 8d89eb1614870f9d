"""``umereg train`` on simulated indoor fragment pairs (``data.kind = "indoor"``).

Tiny simulator settings (3 fragments of 6 depth frames at pixel stride 4, clouds cropped
to 3 m around the fragment origin (the first camera)) keep the whole file to a few tens of seconds: pair
specs and keys, the generated pairs' ground truth, the held-out scenes, the LiDAR keys
staying as they were, and a 3-step training run whose weights the ``indoor`` preset loads.
"""

import json
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from umereg.errors import InputError
from umereg.geometry import transform_points
from umereg.training.config import apply_overrides, load_train_config, parse_train_config
from umereg.training.data import PairCache, PairSource, generate_cli, generate_pair, pair_specs, spec_key

RHO = 0.025


def _config_dict(cache_dir, **over) -> dict:
    d = {
        "name": "indoor_test",
        "network": "resunet_small2_half",
        "seed": 0,
        "steps": 2,
        "lr": 1e-3,
        "checkpoint_every": 1,
        "threads": 2,
        "device": "cpu",
        "data": {
            "kind": "indoor",
            "cache_dir": str(cache_dir),
            "world_seeds": [3, 7],
            "val_world_seeds": [900],
            "n_pairs": 2,
            "n_val_pairs": 1,
            "sem_method": "mls",
            "voxel_size": RHO,
            "crop_radius": 3.0,
            "generate_in_background": False,
            "indoor": {"n_fragments": 3, "frames_per_fragment": 6, "camera_stride": 4, "lo_share": 0.5},
        },
        "validation": {"every": 2, "at_start": False, "n_pairs": 1, "n_register": 1, "n_points": 300,
                       "inlier_radius": 0.1, "hyp_rte_m": 0.05},
        "loss": {"w_reg": 3.0, "positive_radius": 0.0125, "negative_min_distance": 0.3, "n_keypoints": 16,
                 "n_positives": 64, "overlap_radius": 0.05, "radius": 0.3, "max_nn": 200, "min_nn": 50,
                 "cube_half_side": 2.5},
    }
    apply_overrides(d, over)
    return d


@pytest.fixture(scope="module")
def filled(tmp_path_factory):
    """A config and its cache, filled by the sharded generator CLI (shard 0/1)."""
    root = tmp_path_factory.mktemp("indoor")
    cfg_file = root / "cfg.json"
    cfg_file.write_text(json.dumps(_config_dict(root / "cache")))
    generate_cli([str(cfg_file), "0/1"])
    return root, cfg_file, load_train_config(cfg_file)


def _quiet(msg):
    pass


def test_specs_are_deterministic_and_keys_follow_every_parameter(tmp_path):
    cfg = parse_train_config(_config_dict(tmp_path)).data
    a = pair_specs(cfg, "train", 12, 0)
    assert a == pair_specs(cfg, "train", 12, 0)
    assert a != pair_specs(cfg, "train", 12, 1) and a != pair_specs(cfg, "val", 12, 0)
    keys = [spec_key(s, cfg) for s in a]
    assert keys == [spec_key(s, cfg) for s in pair_specs(cfg, "train", 12, 0)] and len(set(keys)) == 12
    assert [s.scene_seed for s in a[:4]] == [3, 7, 3, 7]  # round robin over the scenes
    assert {s.band for s in a} == {"match", "lomatch"}
    for s in a:  # independent uniform rotations: unit quaternions, different per cloud
        assert np.isclose(np.linalg.norm(s.rot_src), 1.0, atol=1e-6) and s.rot_src != s.rot_tgt
    changes = {"sem_method": "voxel", "voxel_size": 0.03, "crop_radius": 4.0, "indoor.n_fragments": 4,
               "indoor.frames_per_fragment": 7, "indoor.camera_stride": 2, "indoor.fusion": "mean",
               "indoor.min_views": 2, "indoor.fragment_voxel": 0.02, "indoor.min_overlap": 0.4,
               "indoor.lo_overlap": [0.15, 0.3], "indoor.n_rooms": 2, "indoor.camera": "kinect-full"}
    for field, value in changes.items():
        other = parse_train_config(_config_dict(tmp_path, **{f"data.{field}": value})).data
        assert spec_key(a[0], other) != keys[0], field
    for field, value in (("walk_seed", 1), ("lo_share", 0.0), ("rotation", "none")):  # these change the specs
        other = parse_train_config(_config_dict(tmp_path, **{f"data.indoor.{field}": value})).data
        b = pair_specs(other, "train", 12, 0)
        assert b != a and [spec_key(s, other) for s in b] != keys, field
    no_rot = parse_train_config(_config_dict(tmp_path, **{"data.indoor.rotation": "none"})).data
    assert all(s.rot_src == s.rot_tgt == (0.0, 0.0, 0.0, 1.0) for s in pair_specs(no_rot, "train", 4, 0))
    # reaugment_sem only changes later epochs, not the cached pairs
    resnap = parse_train_config(_config_dict(tmp_path, **{"data.indoor.reaugment_sem": False})).data
    assert spec_key(a[0], resnap) == keys[0]


def test_lidar_configs_and_keys_are_unchanged():
    """The LiDAR default: every committed config loads as before and keeps its pair keys."""
    golden = {  # spec_key of the first 3 train / val pairs, computed before indoor data existed
        "configs/train_outdoor_hard.json": (["51f400c55a9e489e", "57c6afe2b54d0f63", "91847c9014a86b9b"],
                                            ["054e1357133b9889", "5c0af5f9812558cc", "cdec15d194c459e4"]),
        "configs/train_smoke.json": (["4af30a0cee5dcbbe", "d769dc5db73b6c86", "2926dda5c881052f"],
                                     ["6e5fe49de2871d64", "681a9080210f2bd4", "3d692d838e67df37"]),
        "configs/train_outdoor.json": (["956918d061d53b3c", "2da67901734a69d1", "db19c7e7742f07d0"],
                                       ["fc3a4ebd4ce810c8", "a15fe5471662a0cb", "a163fc4b4b85c110"]),
    }
    for path, (train, val) in golden.items():
        cfg = load_train_config(path)
        assert cfg.data.kind == "lidar" and cfg.data.indoor is None
        assert [spec_key(s, cfg.data) for s in pair_specs(cfg.data, "train", 3, cfg.seed)] == train, path
        assert [spec_key(s, cfg.data) for s in pair_specs(cfg.data, "val", 3, cfg.seed)] == val, path
    state = load_train_config("training/outdoor_hard/config.json")  # the committed run's resolved config
    assert state.data.kind == "lidar"
    assert [spec_key(s, state.data) for s in pair_specs(state.data, "train", 3, state.seed)] == \
        golden["configs/train_outdoor_hard.json"][0]


def test_held_out_scenes_are_never_used(tmp_path, monkeypatch):
    from umereg.sim.indoor.lists import HELD_OUT_SCENES
    from umereg.training import indoor_data

    for field, seeds in (("data.world_seeds", [3, 1000]), ("data.val_world_seeds", [1003]),
                         ("data.world_seeds", [2000])):
        with pytest.raises(InputError, match="held-out|1000"):
            parse_train_config(_config_dict(tmp_path, **{field: seeds}))
    with pytest.raises(InputError, match="below 1000"):
        indoor_data.scene_fragments(1001, 0, parse_train_config(_config_dict(tmp_path)).data, tmp_path)
    for path in ("configs/train_indoor.json", "configs/train_indoor_smoke.json"):
        cfg = load_train_config(path)
        used = {s.scene_seed for split, n in (("train", cfg.data.n_pairs), ("val", cfg.data.n_val_pairs))
                for s in pair_specs(cfg.data, split, n, cfg.seed)}
        assert used <= set(cfg.data.world_seeds) | set(cfg.data.val_world_seeds)
        assert max(used) < 1000 and not used & set(HELD_OUT_SCENES)
        assert not set(cfg.data.world_seeds) & set(cfg.data.val_world_seeds)
    # generation simulates only the spec's scene
    seen = []
    real = indoor_data.scene_fragments
    monkeypatch.setattr(indoor_data, "scene_fragments", lambda s, w, c, r: seen.append(s) or real(s, w, c, r))
    cfg = parse_train_config(_config_dict(tmp_path / "c")).data
    spec = pair_specs(cfg, "val", 1, 0)[0]
    generate_pair(spec, cfg)
    assert seen == [900]


def test_generated_pairs_are_deterministic_and_ground_truth_aligns_them(filled, tmp_path):
    from umereg.training import indoor_data

    root, _, cfg = filled
    src = PairSource(cfg.data, cfg.seed, "train", background=False)
    assert src.n_cached() == len(src) == 2
    meta = []
    for i, spec in enumerate(src.specs):
        p = src.pair(i)
        with np.load(PairCache(cfg.data.cache_dir).path(src.keys[i])) as z:
            meta.append(json.loads(str(z["meta"])))
        assert meta[-1]["scene_seed"] == spec.scene_seed and meta[-1]["src_fragment"] != meta[-1]["tgt_fragment"]
        assert meta[-1]["overlap"] > 0.1
        assert 300 < len(p.src) and 300 < len(p.tgt)
        assert np.linalg.norm(p.src, axis=1).max() <= 3.0 + 1e-9  # cropped around the fragment origin
        # the GT maps source onto target: the overlap's points lie within a voxel
        d, _ = cKDTree(p.tgt).query(transform_points(p.T, p.src))
        within = float((d <= RHO).mean())
        assert within >= 0.5 * meta[-1]["overlap"], (within, meta[-1])
        assert np.median(d) < RHO
        # ... and a T off by 10 deg (about the source centroid) does not
        c = p.src.mean(axis=0)
        R = Rotation.from_rotvec(np.radians(10.0) * np.ones(3) / np.sqrt(3)).as_matrix()
        d_bad, _ = cKDTree(p.tgt).query(transform_points(p.T, (p.src - c) @ R.T + c))
        assert float((d_bad <= RHO).mean()) < 0.6 * within
        # T is exactly the fragments' relative pose with the two rotations folded in
        sd = indoor_data.scene_fragments(spec.scene_seed, spec.walk_seed, cfg.data, cfg.data.cache_dir)
        T_ts = np.linalg.inv(sd.T_world[meta[-1]["tgt_fragment"]]) @ sd.T_world[meta[-1]["src_fragment"]]
        Rs, Rt = np.eye(4), np.eye(4)
        Rs[:3, :3], Rt[:3, :3] = indoor_data.quat_matrix(spec.rot_src), indoor_data.quat_matrix(spec.rot_tgt)
        assert np.allclose(p.T, Rt @ T_ts @ Rs.T, atol=1e-9)
        # the fragments are rotated: T is far from the camera-to-camera motion of a walk
        assert np.degrees(np.arccos(np.clip((np.trace(p.T[:3, :3]) - 1) / 2, -1, 1))) > 5
    # deterministic: generated again from scratch (another cache) the pair is the same
    cfg2 = cfg.data.model_copy(update={"cache_dir": str(tmp_path / "again")})
    again = generate_pair(src.specs[0], cfg2)
    first = src.pair(0)
    assert np.allclose(again.src, first.src, atol=1e-6) and np.allclose(again.tgt, first.tgt, atol=1e-6)
    assert np.array_equal(again.T, first.T)
    # the tiny scenes have no 3DLoMatch-band pair: the band falls back (and says so)
    assert all(m["band"] == "match" for m in meta)
    # re-augmentation: the same fragments under fresh rotations, SEM'd again; GT still holds
    from umereg.training.indoor_data import reaugment_pair

    for resem in (True, False):
        c = cfg.data.model_copy(deep=True)
        c.indoor.reaugment_sem = resem
        q = reaugment_pair(src.specs[0], first, c, np.random.default_rng(5), "k@e1")
        assert not np.allclose(q.T, first.T)
        d, _ = cKDTree(q.tgt).query(transform_points(q.T, q.src))
        assert np.median(d) < RHO
    # shards split by scene: disjoint, complete, no scene in two shards
    big = PairSource(cfg.data.model_copy(update={"n_pairs": 9}), 0, "train", background=False)
    shards = [big.shard(k, 2) for k in range(2)]
    assert sorted(shards[0] + shards[1]) == list(range(9))
    assert not {big.specs[i].scene_seed for i in shards[0]} & {big.specs[i].scene_seed for i in shards[1]}


def test_a_short_indoor_run_writes_weights_the_indoor_preset_loads(filled):
    import umereg
    from umereg.coloring.learned import LearnedColoring
    from umereg.training.train import Trainer

    root, _, cfg = filled
    cfg = cfg.model_copy(deep=True, update={"steps": 3})  # 2 pairs: step 3 is epoch 1 (re-augmented)
    cfg.validation.every = 3
    tr = Trainer(cfg, root / "run", progress=False, log_fn=_quiet, background=False)
    tr.run()
    recs = [json.loads(x) for x in (root / "run" / "log.jsonl").read_text().splitlines()]
    train = [r for r in recs if r["kind"] == "train"]
    assert [r["step"] for r in train] == [1, 2, 3] and all(np.isfinite(r["total"]) for r in train)
    assert train[2]["pair"].endswith("@e1") and not train[1]["pair"].endswith("@e1")
    assert all(r["n_keypoints"] > 0 for r in train)
    val = [r for r in recs if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["rr"] is not None and "rmse" in val[0]["rr_pairs"][0]
    for name in ("weights_best.pt", "weights_last.pt"):
        col = LearnedColoring.from_weights(root / "run" / name)
        assert col.voxel_size == RHO and col.meta["voxel_size"] == RHO and col.meta["data_kind"] == "indoor"
    assert col.meta["trained_steps"] == 3
    pair = PairSource(cfg.data, cfg.seed, "val", background=False).pair(0)
    res = umereg.register(pair.src, pair.tgt, "indoor", n_keypoints=500, n_hypotheses=500, seed=0,
                          **{"coloring.kind": "learned", "coloring.weights": str(root / "run" / "weights_last.pt"),
                             "sem.method": "voxel"})
    assert res.T_target_source.shape == (4, 4) and np.isfinite(res.T_target_source).all()


def test_indoor_config_errors(tmp_path):
    with pytest.raises(InputError, match="range_image"):
        parse_train_config(_config_dict(tmp_path, **{"data.sem_method": "range_image"}))
    with pytest.raises(InputError, match="loss lengths"):
        d = _config_dict(tmp_path)
        d["loss"] = {}  # the outdoor defaults: 5 m neighbourhoods on 2.5 cm voxels
        parse_train_config(d)
    with pytest.raises(InputError, match="lo_overlap"):
        parse_train_config(_config_dict(tmp_path, **{"data.indoor.lo_overlap": [0.3, 0.1]}))
    with pytest.raises(InputError, match="camera"):
        parse_train_config(_config_dict(tmp_path, **{"data.indoor.camera": "lidar"}))
    with pytest.raises(InputError, match="validation.preset"):
        parse_train_config(_config_dict(tmp_path, **{"validation.preset": "cave"}))
    cfg = load_train_config("configs/train_indoor.json")
    assert cfg.data.voxel_size == 0.025 and cfg.init_weights == "training/outdoor_hard/weights_last.pt" and cfg.state_dir == "training/indoor"
    assert cfg.data.n_pairs >= 2000 and len(cfg.data.world_seeds) >= 100
    smoke = load_train_config("configs/train_indoor_smoke.json")
    assert smoke.data.kind == "indoor" and smoke.steps <= 20
