"""``umereg train``: loss goes down, checkpoint/resume is exact, log keys, config errors.

The simulator is not needed: the pair cache is pre-filled with a tiny synthetic pair under
the keys the trainer will look up, so every test runs on a few thousand voxels.
"""

import json

import numpy as np
import pytest
import torch

from umereg.errors import InputError
from umereg.geometry import invert_T, make_T, rotation_z, transform_points, voxel_downsample
from umereg.training.config import TrainConfig, apply_overrides, load_train_config, parse_train_config
from umereg.training.data import PairCache, TrainPair, pair_specs, spec_key, yaw_pair
from umereg.training.train import TRAIN_LOG_KEYS, VAL_LOG_KEYS, Trainer
from scenes import sample_scene


def _tiny_pair(seed: int = 0) -> TrainPair:
    rng = np.random.default_rng(seed)
    T_ws = make_T(rotation_z(40), [2.0, 1.0, 0.0])
    world_a = sample_scene(rng, 2500, extent=3.5, scene_seed=3)
    world_b = sample_scene(rng, 2500, extent=3.5, scene_seed=3)
    src, _ = voxel_downsample(transform_points(invert_T(T_ws), world_a), 0.3, snap_to_centre=True)
    tgt, _ = voxel_downsample(world_b, 0.3, snap_to_centre=True)
    return TrainPair(src.astype(np.float64), tgt.astype(np.float64), T_ws)


def _config(tmp_path, **over) -> TrainConfig:
    d = {
        "name": "test",
        "network": "resunet_small2_half",
        "seed": 0,
        "steps": 3,
        "lr": 1e-3,
        "checkpoint_every": 1,
        "threads": 2,
        "device": "cpu",
        "data": {
            "cache_dir": str(tmp_path / "cache"),
            "world_seeds": [0],
            "val_world_seeds": [900],
            "n_pairs": 1,
            "n_val_pairs": 1,
            "reaugment": False,
            "generate_in_background": False,
        },
        "validation": {"every": 0, "n_pairs": 1, "n_register": 0, "n_points": 200},
        "loss": {"n_keypoints": 16, "min_nn": 30, "max_nn": 150, "n_positives": 64, "radius": 2.0,
                 "negative_min_distance": 2.0},
    }
    apply_overrides(d, over)
    cfg = parse_train_config(d)
    cache = PairCache(cfg.data.cache_dir)
    pair = _tiny_pair()
    for split, n in (("train", cfg.data.n_pairs), ("val", cfg.data.n_val_pairs)):
        for spec in pair_specs(cfg.data, split, n, cfg.seed):
            cache.save(spec_key(spec, cfg.data), pair)
    return cfg


def _quiet(msg):
    pass


def test_a_few_steps_reduce_the_loss(tmp_path):
    import time

    from umereg.training.losses import ume_losses
    from umereg.training.train import _features

    cfg = _config(tmp_path, steps=3, **{"loss.use_ume_losses": False})
    tr = Trainer(cfg, tmp_path / "run", progress=False, log_fn=_quiet)
    tr._t_session = time.time()
    pair = _tiny_pair()

    def loss_now():  # the loss of step 0's index set, with the current weights
        with torch.no_grad():
            f_s, f_t = _features(tr.model, [pair.src, pair.tgt], 0.3, tr.device, False)
            rng = np.random.default_rng([cfg.seed, 0, 0, 0x1055])
            return float(ume_losses(f_s, f_t, pair.src, pair.tgt, pair.T, tr.loss_cfg, rng, use_ume_losses=False)["total"])

    recs = [tr.train_step() for _ in range(cfg.steps)]
    assert all(np.isfinite(r["total"]) for r in recs)
    assert loss_now() < recs[0]["total"] - 0.01, (recs[0]["total"], [r["total"] for r in recs])


def test_resume_gives_the_same_next_step_loss(tmp_path):
    cfg = _config(tmp_path, steps=2)
    # uninterrupted: 2 steps
    a = Trainer(cfg, tmp_path / "a", progress=False, log_fn=_quiet)
    a.run()
    log_a = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    # interrupted after 1 step, then resumed to 2
    cfg2 = cfg.model_copy(update={"steps": 1})
    Trainer(cfg2, tmp_path / "b", progress=False, log_fn=_quiet).run()
    assert (tmp_path / "b" / "last.pt").is_file()
    with pytest.raises(InputError, match="--resume"):
        Trainer(cfg2, tmp_path / "b", progress=False, log_fn=_quiet)
    (tmp_path / "b" / "log.jsonl").write_text((tmp_path / "b" / "log.jsonl").read_text() + '{"kind": "train", "step": 7}\n')
    Trainer(cfg, tmp_path / "b", resume=True, progress=False, log_fn=_quiet).run()
    log_b = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    ta = [r for r in log_a if r["kind"] == "train"]
    tb = [r for r in log_b if r["kind"] == "train"]
    assert [r["step"] for r in tb] == [1, 2]  # the stale record of step 7 is dropped on resume
    # step 1 is bitwise the same run; the resumed step 2 agrees to float32 reduction noise
    # (~1e-6 relative: GEMM / index_add_ summation order in a fresh process)
    assert ta[0]["total"] == tb[0]["total"]
    for key in ("total", "pw", "ume", "reg"):
        assert ta[1][key] == pytest.approx(tb[1][key], rel=1e-4, abs=1e-6), (key, ta[1], tb[1])
    # the packaged-weights file of the run loads and colours points
    from umereg.coloring.learned import LearnedColoring

    col = LearnedColoring.from_weights(tmp_path / "b" / "weights_last.pt")
    f = col(_tiny_pair().src[:500])
    assert f.shape == (500, 32) and np.isfinite(f).all()
    assert col.meta["voxel_size"] == 0.3 and col.meta["trained_steps"] == 2


def test_log_has_expected_keys(tmp_path):
    cfg = _config(tmp_path, steps=1, **{"validation.every": 1, "validation.at_start": False})
    Trainer(cfg, tmp_path / "run", progress=False, log_fn=_quiet).run()
    recs = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in recs]
    assert kinds == ["train", "val"]
    assert set(TRAIN_LOG_KEYS) <= set(recs[0])
    assert set(VAL_LOG_KEYS) <= set(recs[1])
    assert recs[1]["inlier_ratio"] is not None and 0.0 <= recs[1]["inlier_ratio"] <= 1.0
    assert recs[1]["hyp_share"] is not None and 0.0 <= recs[1]["hyp_share"] <= 1.0
    assert (tmp_path / "run" / "training_curves.png").stat().st_size > 1000
    assert (tmp_path / "run" / "weights_best.pt").is_file()


@pytest.mark.parametrize(
    "data, match",
    [
        ({"network": "resunet_huge"}, "unknown network"),
        ({"lr": -1}, "lr"),
        ({"steps": 0}, "steps"),
        ({"data": {"world_seeds": [5, 1200]}}, "1000"),
        ({"data": {"world_seeds": [1, 2], "val_world_seeds": [2]}}, "overlap"),
        ({"data": {"sensors": ["hdl128"]}}, "sensors"),
        ({"bogus": 1}, "bogus"),
        ([1, 2], "JSON object"),
    ],
)
def test_bad_config_is_a_clear_input_error(data, match):
    with pytest.raises(InputError, match=match):
        parse_train_config(data)


def test_config_files_and_cli_errors(tmp_path):
    from typer.testing import CliRunner

    from umereg.cli import app

    for name in ("train_outdoor", "train_smoke"):
        cfg = load_train_config(f"configs/{name}.json")
        assert all(s < 1000 for s in cfg.data.world_seeds + cfg.data.val_world_seeds)
    bad = tmp_path / "bad.json"
    bad.write_text('{"steps": "many"}')
    res = CliRunner().invoke(app, ["train", "--config", str(bad), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "steps" in res.output
    res = CliRunner().invoke(app, ["train", "--config", str(tmp_path / "nope.json"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "does not exist" in res.output
    (tmp_path / "junk.json").write_text("{not json")
    res = CliRunner().invoke(app, ["train", "--config", str(tmp_path / "junk.json"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "JSON" in res.output


def test_yaw_folds_into_the_transform():
    rng = np.random.default_rng(0)
    src = rng.uniform(-10, 10, (100, 3))
    T = make_T(rotation_z(25), [3.0, -1.0, 0.2])
    tgt = transform_points(T, src)
    s2, t2, T2 = yaw_pair(src, tgt, T, 130.0, -70.0)
    np.testing.assert_allclose(transform_points(T2, s2), t2, atol=1e-9)


def test_kitti_pairs_never_use_frame_15(shared_data):
    from umereg.training.data import kitti_pairs

    root = shared_data / "kitti"
    if not (root / "pairs.txt").is_file():
        pytest.skip("no KITTI pairs")
    pairs = kitti_pairs(root)
    assert pairs and all(int(a) <= 5 and int(b) <= 5 for _, a, b, _ in pairs)


def test_a_fresh_machine_resumes_from_the_compact_committed_state(tmp_path):
    """Only state_dir survives (the repository): --resume continues the same run from it."""
    import shutil

    state = tmp_path / "committed"
    cfg = _config(tmp_path, steps=2, state_dir=str(state))
    Trainer(cfg, tmp_path / "a", progress=False, log_fn=_quiet).run()
    log_a = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]

    cfg1 = cfg.model_copy(update={"steps": 1, "state_dir": str(tmp_path / "committed_b")})
    Trainer(cfg1, tmp_path / "b", progress=False, log_fn=_quiet).run()
    ck = torch.load(tmp_path / "committed_b" / "state.pt", weights_only=False)
    assert ck["format"] == "umereg-train-state" and ck["step"] == 1
    assert all(t.dtype == torch.bfloat16 for s in ck["optimizer"]["state"].values()
               for t in s.values() if torch.is_tensor(t) and t.dim() > 0)
    with pytest.raises(InputError, match="--resume"):  # a new run must not overwrite a committed state
        Trainer(cfg1.model_copy(update={"steps": 2}), tmp_path / "other", progress=False, log_fn=_quiet)
    shutil.rmtree(tmp_path / "b")  # the fresh machine: no runs/ folder
    cfg2 = cfg1.model_copy(update={"steps": 2})
    Trainer(cfg2, tmp_path / "b", resume=True, progress=False, log_fn=_quiet).run()
    log_b = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    ta = [r for r in log_a if r["kind"] == "train"]
    tb = [r for r in log_b if r["kind"] == "train"]
    assert [r["step"] for r in tb][-1] == 2
    # Adam moments travel in bf16: the resumed step agrees closely, not bitwise
    assert ta[1]["total"] == pytest.approx(tb[-1]["total"], rel=2e-2)
    assert (tmp_path / "committed_b" / "weights_last.pt").is_file()
    assert (tmp_path / "committed_b" / "log.jsonl").is_file()


def test_cosine_schedule_warms_up_and_decays():
    from umereg.training.train import learning_rate

    cfg = parse_train_config({"steps": 100, "lr": 1e-3, "lr_schedule": "cosine", "warmup_steps": 10, "lr_min": 1e-5})
    lrs = [learning_rate(cfg, s) for s in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    assert learning_rate(cfg, 100) == pytest.approx(1e-5)
    assert learning_rate(parse_train_config({"lr": 3e-4}), 50) == 3e-4


def test_tilted_and_limited_fov_specs_are_deterministic_and_keep_old_keys():
    from umereg.sim import limit_fov, mount_tilt_T
    from umereg.training.config import DataConfig

    base = DataConfig(world_seeds=[0, 1], n_pairs=20)
    hard = DataConfig(world_seeds=[0, 1], n_pairs=20, tilt_share=0.5, fov_share=0.5)
    a, b = pair_specs(base, "train", 20, 0), pair_specs(hard, "train", 20, 0)
    # the base draws are unchanged; only tilt / field of view are added
    assert [(s.distance_m, s.yaw_src) for s in a] == [(s.distance_m, s.yaw_src) for s in b]
    assert pair_specs(hard, "train", 20, 0) == b
    assert all(s.tilt_src == (0.0, 0.0) and s.fov_src[0] == 360.0 for s in a)
    assert any(s.tilt_src != (0.0, 0.0) for s in b) and any(s.fov_tgt[0] < 360.0 for s in b)
    assert all(abs(v) <= 20.0 for s in b for v in s.tilt_src + s.tilt_tgt)
    assert "tilt_src" not in a[0].key_dict()
    R = mount_tilt_T(10.0, -5.0)[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.7, -0.7, 0.0]])
    assert len(limit_fov(pts, 100.0)) == 2 and len(limit_fov(pts, 360.0)) == 4
    assert np.allclose(limit_fov(pts, 10.0, centre_deg=180.0), [[-1.0, 0.0, 0.0]])


def test_sigterm_during_train_leaves_a_resumable_checkpoint(tmp_path):
    """`kill PID` (SIGTERM, what nohup'd runs get) mid-run: a checkpoint and a clean log;
    --resume continues to the end."""
    import signal
    import subprocess
    import sys
    import time

    cfg = _config(tmp_path, steps=500, checkpoint_every=1000, **{"loss.use_ume_losses": False})
    cfg_file = tmp_path / "cfg.json"
    cfg.save(cfg_file)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "umereg", "train", "--config", str(cfg_file), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "log.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.is_file() and log.read_text().count('"train"') >= 2):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert "interrupted" in stdout + stderr, stdout + stderr
    ck = torch.load(out / "last.pt", weights_only=False)
    steps = [json.loads(x)["step"] for x in log.read_text().splitlines()]  # whole records only
    assert 2 <= ck["step"] < 500 and max(steps) <= ck["step"]
    res = subprocess.run(cmd + ["--resume", "--set", f"steps={ck['step'] + 2}"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert torch.load(out / "last.pt", weights_only=False)["step"] == ck["step"] + 2


def test_world_grouped_order_builds_each_world_once_per_window_and_keeps_every_pair():
    from types import SimpleNamespace

    import pytest

    from umereg.errors import InputError
    from umereg.training.data import world_grouped

    worlds = [3, 1, 3, 2, 1, 3, 2, 2, 1, 3]
    specs = [SimpleNamespace(world_seed=w) for w in worlds]
    order = [9, 0, 4, 1, 7, 2, 5, 3, 8, 6]  # need order: worlds 3 3 1 1 2 3 3 2 1 2
    assert world_grouped(order, specs, lookahead=1) == order
    out = world_grouped(order, specs, lookahead=4)
    assert sorted(out) == sorted(order)
    # windows of 4: 9 pulls in 0 (world 3), 4 pulls in 1 (world 1), 7 pulls in 3 (world 2,
    # 3 places on) but not 6 (5 places on), 2 pulls in 5 (world 3)
    assert out == [9, 0, 4, 1, 7, 3, 2, 5, 8, 6]
    full = world_grouped(order, specs, lookahead=len(order))
    assert [worlds[i] for i in full] == [3, 3, 3, 3, 1, 1, 1, 2, 2, 2]
    # specs without a world (indoor) keep the order
    assert world_grouped(order, [SimpleNamespace(scene_seed=0)] * 10, lookahead=4) == order
    with pytest.raises(InputError):
        world_grouped(order, specs, lookahead=0)


def test_pairs_are_generated_in_the_order_a_resumed_run_needs_them(tmp_path):
    from umereg.training.config import DataConfig
    from umereg.training.data import PairSource

    cfg = DataConfig(world_seeds=[0, 1], n_pairs=9, cache_dir=str(tmp_path))
    src = PairSource(cfg, 0, "train", background=False)
    assert src.need_order(0) == list(range(9))
    for start in (3, 9, 13, 30):
        need = src.need_order(start)
        assert sorted(need) == list(range(9))  # every pair once
        # the first pairs are exactly those of steps start, start + 1, ... (this epoch, then the next)
        steps = [int(src.order(s // 9)[s % 9]) for s in range(start, start + 9)]
        first = list(dict.fromkeys(steps))
        assert need[:len(first)] == first
    val = PairSource(cfg, 0, "val", 3, background=False)
    assert val.need_order(50) == [0, 1, 2]


def test_prefetching_the_next_pair_changes_no_step(tmp_path):
    # re-augmented pairs differ from step to step; with and without prefetching the run gets
    # bitwise the same ones, so its losses agree (to the float32 reduction noise that two
    # runs without prefetching show too, ~1e-7 relative)
    from umereg.training.data import PairSource
    from umereg.training.train import _Prefetcher

    cfg = _config(tmp_path, steps=3, **{"data.reaugment": True})
    direct = PairSource(cfg.data, cfg.seed, "train", background=False, log=_quiet)
    pf = _Prefetcher(PairSource(cfg.data, cfg.seed, "train", background=False, log=_quiet), enabled=True)
    for i in range(4):
        a, b = direct.for_step(i), pf.get(i)
        assert a.key == b.key and np.array_equal(a.src, b.src) and np.array_equal(a.tgt, b.tgt)
        assert np.array_equal(a.T, b.T)
    pf.close()
    logs = {}
    for on in (True, False):
        out = tmp_path / f"run_{on}"
        Trainer(cfg.model_copy(update={"prefetch": on}), out, progress=False, log_fn=_quiet).run()
        logs[on] = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["pair"] for r in logs[True]] == [r["pair"] for r in logs[False]]
    assert len({r["pair"] for r in logs[True]}) == 3  # three different (re-augmented) pairs
    for key in ("total", "pw", "ume", "reg"):
        assert [r[key] for r in logs[True]] == pytest.approx([r[key] for r in logs[False]], rel=1e-5), key


def test_prefetcher_makes_one_pair_at_a_time_and_raises_at_its_own_step():
    import threading
    import time

    from umereg.training.train import _Prefetcher

    class Source:
        def __init__(self):
            self.busy, self.calls, self.overlap = 0, [], False
            self.lock = threading.Lock()

        def for_step(self, index):
            with self.lock:
                self.busy += 1
                self.overlap |= self.busy > 1
            time.sleep(0.02)
            self.calls.append(index)
            with self.lock:
                self.busy -= 1
            if index == 4:
                raise ValueError("pair 4 is broken")
            return f"pair {index}"

    src = Source()
    pf = _Prefetcher(src, enabled=True)
    assert [pf.get(i) for i in (0, 1, 2)] == ["pair 0", "pair 1", "pair 2"]
    assert pf.get(7) == "pair 7"  # out of order (a resumed or skipped step): made on demand
    with pytest.raises(ValueError, match="pair 4"):
        pf.get(4)
    assert pf.get(5) == "pair 5"
    pf.close()
    assert not src.overlap
    assert src.calls[:4] == [0, 1, 2, 3]  # 3 was prefetched before 7 was asked for
    off = _Prefetcher(Source(), enabled=False)
    assert off.get(3) == "pair 3" and off.pending is None
