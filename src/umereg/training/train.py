"""The training loop of the learned coloring (``umereg train``), method.md section 3.

One optimiser step = ``grad_accum`` pairs; per pair the source and target voxels go through
the network in one batched forward pass (batch index 0 / 1), the three UME losses
(``umereg.training.losses``) are computed on the per-point features, and Adam steps.

Everything that decides a step is a function of (seed, step): the pair (``PairSource``),
the loss's random index sets (``np.random.default_rng([seed, step, k])``); the rest of
the state (model incl. BatchNorm statistics, optimiser, torch RNG) is in the checkpoint,
so ``--resume`` continues exactly where an uninterrupted run would be.

Output folder::

    last.pt                 checkpoint (model, optimiser, step, RNG states, config)
    weights_last.pt         fp16 network weights (umereg.nn format) of the last checkpoint
    weights_best.pt         those of the best validation RR (then hypothesis share) so far
    log.jsonl               {"kind": "train", ...} per step, {"kind": "val", ...} per validation
    config.json             the resolved config
    training_curves.png     loss and validation curves
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from umereg.errors import InputError
from umereg.training.config import TrainConfig

__all__ = ["Trainer", "train", "resolve_device", "TRAIN_LOG_KEYS", "VAL_LOG_KEYS"]

TRAIN_LOG_KEYS = ("kind", "step", "total", "pw", "ume", "reg", "n_keypoints", "n_src", "n_tgt", "lr",
                  "grad_norm", "step_s", "wall_s", "pair")
VAL_LOG_KEYS = ("kind", "step", "inlier_ratio", "hyp_share", "rr", "rr_pairs", "val_total", "val_pw", "val_ume",
                "val_reg", "val_s", "wall_s")
CKPT_FORMAT = "umereg-train-checkpoint"
STATE_FORMAT = "umereg-train-state"  # the compact, committed resume state
STATE_LOG_EVERY = 10  # the committed log keeps every validation and every 10th train record


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    x = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * x))


def compact_state(model: torch.nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    """Model (fp32, incl. BatchNorm statistics) and Adam state with its moments in bf16:
    about 4 + 2 + 2 bytes per weight (14.4 MB for the 1.8 M-weight half network)."""
    osd = opt.state_dict()
    state = {}
    for k, v in osd["state"].items():
        state[k] = {name: (t.to(torch.bfloat16) if torch.is_tensor(t) and t.dim() > 0 else t) for name, t in v.items()}
    return {"model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": {"state": state, "param_groups": osd["param_groups"]}}


def expand_optimizer_state(osd: dict[str, Any]) -> dict[str, Any]:
    state = {k: {name: (t.float() if torch.is_tensor(t) and t.dtype == torch.bfloat16 else t) for name, t in v.items()}
             for k, v in osd["state"].items()}
    return {"state": state, "param_groups": osd["param_groups"]}


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"unknown device {name!r}: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name!r} asked for but CUDA is not available")
    return dev


def _use_bf16(cfg: TrainConfig, dev: torch.device) -> bool:
    if cfg.bf16 == "on":
        return True
    if cfg.bf16 == "off":
        return False
    from umereg.nn import bf16_supported

    return bf16_supported(dev)


def _features(model, pairs_pts: list[np.ndarray], rho: float, dev: torch.device, bf16: bool) -> list[torch.Tensor]:
    """Per-point features (on the CPU, with grad) of several clouds in one batched forward."""
    from umereg.nn import voxelize

    coords, batch, p2v, sizes = [], [], [], []
    for b, pts in enumerate(pairs_pts):
        c, inv = voxelize(pts, rho)
        coords.append(torch.from_numpy(c.astype(np.int64)))
        batch.append(torch.full((len(c),), b, dtype=torch.int64))
        p2v.append(torch.from_numpy(inv))
        sizes.append(len(c))
    C = torch.cat(coords).to(dev)
    B = torch.cat(batch).to(dev)
    ctx = torch.autocast(dev.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    with ctx:
        f = model(C, batch=B)
    f = f.float().cpu()  # the losses index with CPU tensors
    out, start = [], 0
    for n, inv in zip(sizes, p2v):
        out.append(f[start : start + n][inv])
        start += n
    return out


class _Log:
    def __init__(self, path: Path):
        self.path = path

    def write(self, rec: dict) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    def read(self) -> list[dict]:
        if not self.path.is_file():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if line:
                with contextlib.suppress(json.JSONDecodeError):
                    out.append(json.loads(line))
        return out

    def truncate_after(self, step: int) -> None:
        """Drop records of steps after ``step`` (a resumed run redoes them)."""
        keep = [r for r in self.read() if int(r.get("step", 0)) <= step]
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
        os.replace(tmp, self.path)


_NOTHING = object()  # no prefetched pair


class _Prefetcher:
    """The pairs of consecutive steps, the next one made in a background thread while the
    current step trains (``TrainConfig.prefetch``).

    A step's pair is a function of its index alone (:meth:`PairSource.for_step`), so the run
    sees the same pairs as without prefetching. At most one pair is made at a time: the
    main thread waits for a running fetch before it makes another pair itself, so the
    ``PairSource`` is never used by two threads at once. The fetch runs numba with one
    thread (its SEM kernels release the GIL) beside the network's torch threads. Measured
    on the indoor run (2 cores): a pair takes 0.03-0.3 s of a ~0.9 s step (docs/training.md)."""

    def __init__(self, data, enabled: bool):
        self.data = data
        self.pool = None
        if enabled:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(1, thread_name_prefix="umereg-prefetch")
        self.pending: tuple[int, Any] | None = None  # (index, future)

    @staticmethod
    def _fetch(data, index: int):
        import numba

        numba.set_num_threads(1)  # this thread's parallel regions only
        return data.for_step(index)

    def get(self, index: int):
        """The pair of ``index`` (PairSource.for_step), then start making ``index + 1``'s."""
        if self.pool is None:
            return self.data.for_step(index)
        pair = _NOTHING
        if self.pending is not None:
            i, fut = self.pending
            self.pending = None
            if i == index:
                pair = fut.result()  # its exception, if any, surfaces at its own step
            else:  # another index (resume, skipped steps): let it finish, then make ours
                with contextlib.suppress(Exception):
                    fut.result()
        if pair is _NOTHING:
            pair = self.data.for_step(index)
        self.pending = (index + 1, self.pool.submit(self._fetch, self.data, index + 1))
        return pair

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool, self.pending = None, None


class Trainer:
    """Holds model, optimiser and data of one run; ``run()`` trains to ``cfg.steps``."""

    def __init__(self, cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = False,
                 progress: bool | None = None, log_fn: Callable[[str], None] | None = None,
                 background: bool | None = None):
        from umereg.nn import build_network, load_weights
        from umereg.training.data import PairSource

        self.cfg = cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        self.bf16 = _use_bf16(cfg, self.device)
        self.progress = sys.stderr.isatty() if progress is None else progress
        self._print = log_fn or (lambda msg: print(msg, flush=True))
        self.log = _Log(self.out / "log.jsonl")
        self.loss_cfg = cfg.loss_config()
        self.ckpt_path = self.out / "last.pt"
        self.state_dir = Path(cfg.state_dir) if cfg.state_dir else None

        torch.manual_seed(cfg.seed)
        self.model = build_network(cfg.network, out_dim=cfg.out_dim).to(self.device)
        if cfg.init_weights:
            init, _ = load_weights(cfg.init_weights)
            self.model.load_state_dict(init.state_dict())
        self.model.train()
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=0.0)
        self.step = 0
        self.wall_before = 0.0  # wall time of earlier sessions (resume)
        self.best = None
        if resume:
            self._load_checkpoint()
            self.log.truncate_after(self.step)
        else:
            if self.ckpt_path.is_file():
                raise InputError(f"{self.out} already holds a run (last.pt): pass --resume or choose another --out")
            if self.state_dir is not None and (self.state_dir / "state.pt").is_file():
                raise InputError(f"{self.state_dir} already holds a run's state (state.pt): pass --resume to continue it")
            if self.log.path.is_file():
                self.log.path.unlink()
        cfg.save(self.out / "config.json")
        self.data = PairSource(cfg.data, cfg.seed, "train", background=background, log=self._print,
                               start_step=self.step * cfg.grad_accum)
        self.pairs = _Prefetcher(self.data, cfg.prefetch)
        self.val = None
        if cfg.validation.every and cfg.validation.n_pairs:
            self.val = PairSource(cfg.data, cfg.seed, "val", cfg.validation.n_pairs, background=background,
                                  log=self._print)

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint(self) -> None:
        from umereg.nn import save_weights

        payload = {
            "format": CKPT_FORMAT,
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy_rng": np.random.get_state(),
            "wall_s": self.wall_before + (time.time() - self._t_session),
            "best": self.best,
            "config": self.cfg.model_dump(mode="json"),
        }
        tmp = self.ckpt_path.with_name("last.pt.tmp")
        torch.save(payload, tmp)
        os.replace(tmp, self.ckpt_path)
        save_weights(self.model, self.out / "weights_last.pt", fp16=True, meta=self._weights_meta())
        if self.state_dir is not None:
            self._write_state(payload)

    def _write_state(self, payload: dict[str, Any]) -> None:
        """The committed copy of the run: state.pt (compact, overwritten in place), fp16
        weights and the thinned log."""
        import shutil

        from umereg.nn import save_weights

        d = self.state_dir
        d.mkdir(parents=True, exist_ok=True)
        small = {k: v for k, v in payload.items() if k not in ("model", "optimizer")}
        small.update(compact_state(self.model, self.opt), format=STATE_FORMAT)
        tmp = d / "state.pt.tmp"
        torch.save(small, tmp)
        os.replace(tmp, d / "state.pt")
        save_weights(self.model, d / "weights_last.pt", fp16=True, meta=self._weights_meta())
        if (self.out / "weights_best.pt").is_file():
            shutil.copyfile(self.out / "weights_best.pt", d / "weights_best.pt")
        recs = [r for r in self.log.read()
                if r.get("kind") != "train" or int(r.get("step", 0)) % STATE_LOG_EVERY == 0]
        tmp = d / "log.jsonl.tmp"
        tmp.write_text("".join(json.dumps(r) + "\n" for r in recs))
        os.replace(tmp, d / "log.jsonl")
        self.cfg.save(d / "config.json")

    def _resume_source(self) -> tuple[Path, Any]:
        """``(path, loaded checkpoint)``: last.pt, or the committed compact state when it is
        newer or last.pt is absent (a fresh machine: the run continues from what the
        repository holds). Each file is read once."""
        state = self.state_dir / "state.pt" if self.state_dir is not None else None
        have_state = state is not None and state.is_file()
        if not self.ckpt_path.is_file() and not have_state:
            where = f" or {state}" if state is not None else ""
            raise InputError(f"--resume: no checkpoint {self.ckpt_path}{where}")

        def read(path: Path) -> Any:
            try:
                return torch.load(path, map_location="cpu", weights_only=False)
            except Exception as exc:  # noqa: BLE001
                raise InputError(f"cannot read checkpoint {path}: {exc}") from None

        if not self.ckpt_path.is_file():
            return state, read(state)
        ck = read(self.ckpt_path)
        if have_state:
            with contextlib.suppress(InputError, KeyError, TypeError, ValueError):
                st = read(state)
                if int(st["step"]) > int(ck["step"]):
                    return state, st
        return self.ckpt_path, ck

    def _load_checkpoint(self) -> None:
        path, ck = self._resume_source()
        if not isinstance(ck, dict) or ck.get("format") not in (CKPT_FORMAT, STATE_FORMAT):
            raise InputError(f"{path} is not a umereg training checkpoint")
        if ck["format"] == STATE_FORMAT:
            ck["optimizer"] = expand_optimizer_state(ck["optimizer"])
            log = self.state_dir / "log.jsonl"
            if log.is_file() and (not self.log.path.is_file() or path != self.ckpt_path):
                self.log.path.write_text(log.read_text())
            self._print(f"resuming from the compact state {path} (step {ck['step']})")
        if ck["config"].get("network") != self.cfg.network:
            raise InputError(f"checkpoint network {ck['config'].get('network')!r} differs from the config's "
                             f"{self.cfg.network!r}")
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        for g in self.opt.param_groups:  # the config may change the learning rate on resume
            g["lr"] = learning_rate(self.cfg, int(ck["step"]))
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        np.random.set_state(ck["numpy_rng"])
        self.step = int(ck["step"])
        self.wall_before = float(ck.get("wall_s", 0.0))
        self.best = ck.get("best")

    def _weights_meta(self) -> dict[str, Any]:
        d = self.cfg.data
        if d.kind == "indoor":
            ind = d.indoor
            return {
                "voxel_size": d.voxel_size,
                "trained_steps": int(self.step),
                "train_config": self.cfg.name,
                "data_kind": "indoor",
                "preset": "indoor",
                "sem_method": d.sem_method,
                "camera": ind.camera,
                "rotation": ind.rotation,
                "n_world_seeds": len(d.world_seeds),
                "crop_radius": d.crop_radius,
                "descriptor_radius": self.cfg.loss.radius,
            }
        return {
            "voxel_size": d.voxel_size,
            "trained_steps": int(self.step),
            "train_config": self.cfg.name,
            "sem_method": d.sem_method,
            "sensors": list(d.sensors),
            "n_world_seeds": len(d.world_seeds),
            "crop_radius": d.crop_radius,
            "kitti_share": d.kitti_share,
        }

    def _curve_labels(self) -> dict[str, str] | None:
        v = self.cfg.validation
        indoor = self.cfg.data.kind == "indoor"
        crit = v.rr_criterion if v.rr_criterion != "auto" else ("rmse" if indoor else "normal")
        if not indoor and crit == "normal" and v.inlier_radius == 0.6 and (v.hyp_rre_deg, v.hyp_rte_m) == (5.0, 0.6):
            return None
        return {"inlier_ratio": f"mutual-NN inlier ratio ({v.inlier_radius:g} m)",
                "hyp_share": f"hypotheses within ({v.hyp_rre_deg:g} deg, {v.hyp_rte_m:g} m)",
                "rr": f"RR (RMSE < {v.rmse_max:g} m)" if crit == "rmse" else "RR (1.5 deg, 0.6 m)"}

    # ------------------------------------------------------------------ one step
    def train_step(self) -> dict[str, Any] | None:
        """One optimiser step; returns the logged record (None: no usable pair, skipped)."""
        from umereg.training.losses import ume_losses

        cfg = self.cfg
        t0 = time.time()
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        acc: dict[str, float] = {}
        used, names, n_src, n_tgt = 0, [], 0, 0
        for k in range(cfg.grad_accum):
            pair = self.pairs.get(self.step * cfg.grad_accum + k)
            if pair is None or len(pair.src) < 10 or len(pair.tgt) < 10:
                continue
            f_s, f_t = _features(self.model, [pair.src, pair.tgt], cfg.data.voxel_size, self.device, self.bf16)
            rng = np.random.default_rng([cfg.seed, self.step, k, 0x1055])
            out = ume_losses(f_s, f_t, pair.src, pair.tgt, pair.T, self.loss_cfg, rng,
                             use_ume_losses=cfg.loss.use_ume_losses)
            total = out["total"]
            if not torch.isfinite(total):
                self._print(f"step {self.step}: non-finite loss on {pair.key}, pair skipped")
                continue
            (total / cfg.grad_accum).backward()
            used += 1
            names.append(pair.key)
            n_src, n_tgt = n_src + len(pair.src), n_tgt + len(pair.tgt)
            for key in ("total", "pw", "ume", "reg", "n_keypoints"):
                acc[key] = acc.get(key, 0.0) + float(out[key].detach())
        if used == 0:
            self.step += 1
            return None
        if used < cfg.grad_accum:  # rescale so that skipped pairs do not shrink the step
            for p in self.model.parameters():
                if p.grad is not None:
                    p.grad.mul_(cfg.grad_accum / used)
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        gnorm = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))
        if not math.isfinite(gnorm):
            self._print(f"step {self.step}: non-finite gradient, step skipped")
            self.opt.zero_grad(set_to_none=True)
            self.step += 1
            return None
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        for g in self.opt.param_groups:
            g["lr"] = learning_rate(cfg, self.step)
        self.opt.step()
        self.step += 1
        rec = {"kind": "train", "step": self.step}
        rec.update({k: acc[k] / used for k in ("total", "pw", "ume", "reg", "n_keypoints")})
        rec.update(n_src=n_src // used, n_tgt=n_tgt // used, lr=self.opt.param_groups[0]["lr"], grad_norm=gnorm,
                   step_s=time.time() - t0, wall_s=self.wall_before + (time.time() - self._t_session),
                   pair=",".join(names))
        return rec

    # ------------------------------------------------------------------ validation
    def validate(self) -> dict[str, Any]:
        t0 = time.time()
        pairs = self.val.all_pairs() if self.val is not None else []
        res = validate_pairs(self.model, pairs, self.cfg, self.device, self.bf16, seed=self.cfg.seed)
        rec = {"kind": "val", "step": self.step, **res, "val_s": time.time() - t0,
               "wall_s": self.wall_before + (time.time() - self._t_session)}
        return rec

    def _is_better(self, rec: dict) -> bool:
        key = (rec.get("rr") if rec.get("rr") is not None else -1.0, rec.get("hyp_share") or 0.0,
               rec.get("inlier_ratio") or 0.0)
        if self.best is None or tuple(key) > tuple(self.best):
            self.best = list(key)
            return True
        return False

    def _save_best(self, rec: dict) -> None:
        from umereg.nn import save_weights

        save_weights(self.model, self.out / "weights_best.pt", fp16=True,
                     meta={**self._weights_meta(), "val": {k: rec[k] for k in ("inlier_ratio", "hyp_share", "rr")}})

    # ------------------------------------------------------------------ loop
    def run(self) -> dict[str, Any]:
        from umereg.nn import count_parameters

        cfg = self.cfg
        self._t_session = time.time()
        self._print(
            f"training {cfg.network} ({count_parameters(self.model) / 1e6:.2f} M weights) on {self.device}"
            f"{' bf16' if self.bf16 else ''}: steps {self.step} -> {cfg.steps}, {len(self.data)} train pairs "
            f"({self.data.n_cached()} cached), out {self.out}"
        )
        vcfg = cfg.validation
        stop_reason = "steps"
        bar = _progress(self.progress, cfg.steps, self.step)
        last_line = time.time()
        old_handlers = _sigterm_as_interrupt()  # `kill PID` (and SIGINT of nohup'd jobs) still checkpoints
        try:
            with bar as prog:
                task = prog.add_task("train", total=cfg.steps, completed=self.step, loss="-", val="-")
                if vcfg.every and vcfg.at_start and self.step == 0:
                    rec = self.validate()
                    self.log.write(rec)
                    if self._is_better(rec):
                        self._save_best(rec)
                    prog.update(task, val=_val_str(rec))
                    self._print(f"validation @0: {_val_str(rec)}")
                while self.step < cfg.steps:
                    rec = self.train_step()
                    if rec is not None and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                        self.log.write(rec)
                    if rec is not None:
                        prog.update(task, completed=self.step,
                                    loss=f"{rec['total']:.3f} (pw {rec['pw']:.2f} ume {rec['ume']:.2f} reg {rec['reg']:.1f})")
                        if not self.progress and time.time() - last_line > 60:
                            self._print(f"step {self.step}/{cfg.steps}: loss {rec['total']:.3f} pw {rec['pw']:.3f} "
                                        f"ume {rec['ume']:.3f} reg {rec['reg']:.2f}, {rec['step_s']:.1f} s/step")
                            last_line = time.time()
                    did_val = False
                    if vcfg.every and self.step % vcfg.every == 0:
                        vrec = self.validate()
                        self.log.write(vrec)
                        did_val = True
                        prog.update(task, val=_val_str(vrec))
                        self._print(f"validation @{self.step}: {_val_str(vrec)}")
                        if self._is_better(vrec):
                            self._save_best(vrec)
                    if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps or did_val:
                        self._checkpoint()
                    if did_val:  # the curves with each validation (~0.9 s a plot: not at every checkpoint)
                        with contextlib.suppress(Exception):
                            plot_curves(self.log.read(), self.out / "training_curves.png", labels=self._curve_labels())
                    if cfg.max_wall_s and time.time() - self._t_session > cfg.max_wall_s:
                        stop_reason = "max_wall_s"
                        break
        except KeyboardInterrupt:
            stop_reason = "interrupted"
        finally:
            _restore_handlers(old_handlers)
            self._checkpoint()
            with contextlib.suppress(Exception):
                plot_curves(self.log.read(), self.out / "training_curves.png", labels=self._curve_labels())
            self.pairs.close()
            self.data.close()
            if self.val is not None:
                self.val.close()
        wall = self.wall_before + (time.time() - self._t_session)
        self._print(f"stopped at step {self.step} ({stop_reason}), {wall / 60:.1f} min in all; checkpoint {self.ckpt_path}")
        return {"step": self.step, "stop": stop_reason, "wall_s": wall, "out": str(self.out)}


def _sigterm_as_interrupt() -> dict:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = {signal.SIGTERM: signal.getsignal(signal.SIGTERM)}
    signal.signal(signal.SIGTERM, handler)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        old[signal.SIGINT] = signal.SIG_IGN
        signal.signal(signal.SIGINT, handler)
    return old


def _restore_handlers(old: dict) -> None:
    import signal

    for sig, h in old.items():
        signal.signal(sig, h)


def _val_str(rec: dict) -> str:
    def f(v, pct=True):
        if v is None:
            return "-"
        return f"{100 * v:.1f}%" if pct else f"{v:.3f}"

    return f"IR {f(rec.get('inlier_ratio'))} hyp {f(rec.get('hyp_share'))} RR {f(rec.get('rr'))} loss {f(rec.get('val_total'), False)}"


def _progress(enabled: bool, total: int, done: int):
    if not enabled:
        return _NoProgress()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TimeRemainingColumn(), TextColumn("loss {task.fields[loss]}"), TextColumn("| {task.fields[val]}"),
        transient=False,
    )


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *a, **k):
        return 0

    def update(self, *a, **k):
        pass


def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = False, progress: bool | None = None,
          background: bool | None = None, log_fn=None) -> dict[str, Any]:
    """Train (or continue) a run; returns ``{"step", "stop", "wall_s", "out"}``."""
    return Trainer(cfg, out_dir, resume=resume, progress=progress, background=background, log_fn=log_fn).run()


# ---------------------------------------------------------------------------- validation


def _eval_features(model, pts: np.ndarray, rho: float, dev: torch.device, bf16: bool) -> np.ndarray:
    from umereg.nn import features_for_points

    return features_for_points(model, pts, rho, device=dev, bf16=bf16)


def mutual_nn_inlier_ratio(src: np.ndarray, f_src: np.ndarray, tgt: np.ndarray, f_tgt: np.ndarray, T: np.ndarray,
                           n_points: int, radius: float, rng: np.random.Generator) -> float | None:
    """Inlier ratio of mutual-NN feature matches: ``n_points`` random source points of the
    overlap (a target point within ``radius`` after GT) and as many random target points
    of the overlap; each takes its feature-space nearest neighbour in the other set, mutual
    pairs are kept, and the share within ``radius`` under GT is returned (None: no match)."""
    from umereg.geometry import KDTree, transform_points

    s_in_t = transform_points(T, src)
    d, _ = KDTree(tgt).nearest(s_in_t)
    cand_s = np.where(d <= radius)[0]
    t_in_s = transform_points(np.linalg.inv(T), tgt)
    d2, _ = KDTree(src).nearest(t_in_s)
    cand_t = np.where(d2 <= radius)[0]
    if len(cand_s) < 2 or len(cand_t) < 2:
        return None
    i_s = rng.choice(cand_s, min(n_points, len(cand_s)), replace=False)
    i_t = rng.choice(cand_t, min(n_points, len(cand_t)), replace=False)
    fs = torch.from_numpy(np.ascontiguousarray(f_src[i_s], dtype=np.float32))
    ft = torch.from_numpy(np.ascontiguousarray(f_tgt[i_t], dtype=np.float32))
    sim = fs @ ft.T
    nn_st = sim.argmax(dim=1).numpy()
    nn_ts = sim.argmax(dim=0).numpy()
    mutual = nn_ts[nn_st] == np.arange(len(i_s))
    if not mutual.any():
        return 0.0
    a = s_in_t[i_s[mutual]]
    b = tgt[i_t[nn_st[mutual]]]
    return float((np.linalg.norm(a - b, axis=1) <= radius).mean())


def hypothesis_share(src: np.ndarray, f_src: np.ndarray, tgt: np.ndarray, f_tgt: np.ndarray, T: np.ndarray,
                     loss_cfg, rre_max: float, rte_max: float, rng: np.random.Generator) -> float | None:
    """Share of RTUME hypotheses at GT-matched keypoints (those of L_UME / L_reg: overlap
    keypoints with >= min_nn neighbours, target descriptor at the GT-transformed keypoint)
    within (``rre_max`` deg, ``rte_max`` m)."""
    from umereg.estimation import rtume
    from umereg.metrics import registration_errors
    from umereg.training.losses import make_batch_indices
    from umereg.ume.descriptors import full_rank_mask, ume_from_neighbourhoods

    ix = make_batch_indices(src, tgt, T, loss_cfg, rng)
    if len(ix.kp_src) == 0:
        return None
    G = ume_from_neighbourhoods(src, f_src, ix.kp_src, ix.nbr_src, ix.cnt_src)
    H = ume_from_neighbourhoods(tgt, f_tgt, ix.kp_tgt, ix.nbr_tgt, ix.cnt_tgt)
    ok = full_rank_mask(G) & full_rank_mask(H) & (ix.cnt_tgt >= 4)
    if not ok.any():
        return None
    R, t = rtume(G[ok], H[ok], ix.kp_src[ok], ix.kp_tgt[ok])
    Ts = np.tile(np.eye(4), (len(R), 1, 1))
    Ts[:, :3, :3], Ts[:, :3, 3] = R, t
    rre, rte_m = registration_errors(Ts, np.broadcast_to(T, Ts.shape))
    return float(((rre <= rre_max) & (rte_m <= rte_max)).mean())


class _ModelColoring:
    """A coloring over an in-memory model (the pipeline's LearnedColoring, minus the file)."""

    name = "learned"

    def __init__(self, model, rho: float, dev: torch.device, bf16: bool):
        self.model, self.voxel_size, self.dev, self.bf16 = model, rho, dev, bf16
        self.dim = int(model.out_dim)

    def __call__(self, points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if origin is not None:
            o = np.asarray(origin, dtype=np.float64)
            p = p + (o - self.voxel_size * np.floor(o / self.voxel_size))
        return _eval_features(self.model, p, self.voxel_size, self.dev, self.bf16)


def _rmse(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, n_max: int = 5000) -> float:
    """RMSE of (at most ``n_max`` seeded random) source points under ``T_est`` vs ``T_gt``
    (the benchmark runner's ``rmse_m``; 3DMatch's RR counts RMSE < 0.2 m)."""
    from umereg.geometry import transform_points

    sub = pts if len(pts) <= n_max else pts[np.random.default_rng(0).choice(len(pts), n_max, replace=False)]
    diff = transform_points(T_est, sub) - transform_points(T_gt, sub)
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1)))) if len(sub) else float("inf")


def register_recall(pairs, coloring, overrides: dict, seed: int = 0, preset: str = "outdoor",
                    criterion: str = "normal", rmse_max: float = 0.2) -> tuple[float | None, list[dict]]:
    """RR of ``umereg.register`` with ``preset`` on SEM'd ``pairs`` (already equalised, so
    SEM is a plain voxel grid here unless overridden): ``criterion`` "normal" = normal
    precision (1.5 deg, 0.6 m); "rmse" = RMSE of the source points under the estimate vs
    GT below ``rmse_max`` (3DMatch's RR)."""
    import warnings

    import umereg
    from umereg.metrics import NORMAL_PRECISION, registration_errors

    if not pairs:
        return None, []
    if criterion not in ("normal", "rmse"):
        raise InputError(f"unknown RR criterion {criterion!r}")
    ov = {"sem.method": "voxel", "seed": seed, **overrides}
    rows = []
    for p in pairs:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = umereg.register(p.src, p.tgt, preset, coloring=coloring, **ov)
            rre, rte_m = registration_errors(res.T_target_source, p.T)
            row = {"pair": p.key, "rre": float(rre), "rte": float(rte_m)}
            if criterion == "rmse":
                row["rmse"] = _rmse(res.T_target_source, p.T, p.src)
            rows.append(row)
        except Exception as exc:  # noqa: BLE001 - a failed registration is a miss
            rows.append({"pair": p.key, "rre": None, "rte": None, "error": f"{type(exc).__name__}: {exc}"})
    if criterion == "rmse":
        ok = [r.get("rmse") is not None and r["rmse"] < rmse_max for r in rows]
    else:
        ok = [r["rre"] is not None and r["rre"] <= NORMAL_PRECISION[0] and r["rte"] <= NORMAL_PRECISION[1]
              for r in rows]
    return float(np.mean(ok)), rows


def validate_pairs(model, pairs, cfg: TrainConfig, dev: torch.device, bf16: bool, seed: int = 0) -> dict[str, Any]:
    """Validation figures of ``model`` on held-out-world ``pairs`` (see VAL_LOG_KEYS)."""
    from umereg.training.losses import ume_losses

    v = cfg.validation
    loss_cfg = cfg.loss_config()
    rho = cfg.data.voxel_size
    irs, hyps, losses = [], [], []
    for i, p in enumerate(pairs[: v.n_pairs]):
        f_s = _eval_features(model, p.src, rho, dev, bf16)
        f_t = _eval_features(model, p.tgt, rho, dev, bf16)
        rng = np.random.default_rng([seed, i, 0x7A1])
        ir = mutual_nn_inlier_ratio(p.src, f_s, p.tgt, f_t, p.T, v.n_points, v.inlier_radius, rng)
        hs = hypothesis_share(p.src, f_s, p.tgt, f_t, p.T, loss_cfg, v.hyp_rre_deg, v.hyp_rte_m, rng)
        with torch.no_grad():
            out = ume_losses(torch.from_numpy(f_s), torch.from_numpy(f_t), p.src, p.tgt, p.T, loss_cfg, rng,
                             use_ume_losses=cfg.loss.use_ume_losses)
        if ir is not None:
            irs.append(ir)
        if hs is not None:
            hyps.append(hs)
        losses.append({k: float(out[k]) for k in ("total", "pw", "ume", "reg")})
    rr, rows = (None, [])
    if v.n_register:
        model_eval = copy.deepcopy(model).eval()
        indoor = cfg.data.kind == "indoor"
        preset = v.preset or ("indoor" if indoor else "outdoor")
        criterion = v.rr_criterion if v.rr_criterion != "auto" else ("rmse" if indoor else "normal")
        rr, rows = register_recall(pairs[: v.n_register], _ModelColoring(model_eval, rho, dev, bf16),
                                   v.register_overrides, seed, preset=preset, criterion=criterion,
                                   rmse_max=v.rmse_max)
    mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
    return {
        "inlier_ratio": mean(irs),
        "hyp_share": mean(hyps),
        "rr": rr,
        "rr_pairs": rows,
        "val_total": mean([x["total"] for x in losses]),
        "val_pw": mean([x["pw"] for x in losses]),
        "val_ume": mean([x["ume"] for x in losses]),
        "val_reg": mean([x["reg"] for x in losses]),
    }


# ---------------------------------------------------------------------------- curves


def plot_curves(records: list[dict], path: str | os.PathLike, reference: dict | None = None,
                labels: dict | None = None) -> None:
    """Loss (raw and smoothed) and validation curves from the JSONL records, as a PNG.
    ``reference``: optional {"inlier_ratio", "hyp_share", "rr"} of the geometric coloring;
    ``labels``: legend texts of those keys (default: the LiDAR thresholds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = [r for r in records if r.get("kind") == "train"]
    va = [r for r in records if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    if tr:
        steps = np.array([r["step"] for r in tr])
        for key, col in (("total", "k"), ("pw", "tab:blue"), ("ume", "tab:orange")):
            y = np.array([r[key] for r in tr], dtype=float)
            ax.plot(steps, y, color=col, alpha=0.2, lw=0.8)
            ax.plot(steps, _smooth(y), color=col, lw=1.8, label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("training losses (smoothed)")
    ax.legend()
    ax = axes[1]
    if tr:
        y = np.array([r["reg"] for r in tr], dtype=float)
        ax.plot(steps, y, color="tab:green", alpha=0.2, lw=0.8)
        ax.plot(steps, _smooth(y), color="tab:green", lw=1.8, label="reg (cube error, m)")
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("L_reg (cube reprojection, m)")
    ax.legend()
    ax = axes[2]
    if va:
        vs = [r["step"] for r in va]
        names = {"inlier_ratio": "mutual-NN inlier ratio", "hyp_share": "hypotheses within (5 deg, 0.6 m)",
                 "rr": "RR (1.5 deg, 0.6 m)", **(labels or {})}
        # RR (a few pairs: steps of 25 % or so) on its own axis, so that the shares of a few
        # per cent stay readable
        ax_rr = ax.twinx()
        for key, col in (("inlier_ratio", "tab:blue"), ("hyp_share", "tab:orange"), ("rr", "tab:green")):
            lab = names[key] + (" (right axis)" if key == "rr" else "")
            target = ax_rr if key == "rr" else ax
            pts = [(s, r.get(key)) for s, r in zip(vs, va) if r.get(key) is not None]
            if pts:
                target.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o-" if key != "rr" else "s--",
                            color=col, label=lab, ms=4)
            if reference and reference.get(key) is not None:
                target.axhline(100 * reference[key], color=col, ls="--", lw=1)
        ax_rr.set_ylim(-3, 103)
        ax_rr.set_ylabel("RR %", color="tab:green")
        ax.set_ylim(bottom=0)
        handles = ax.get_legend_handles_labels()[0] + ax_rr.get_legend_handles_labels()[0]
        if handles:
            ax.legend(handles, [h.get_label() for h in handles], fontsize=8, loc="upper left")
    ax.set_xlabel("step")
    ax.set_ylabel("%")
    ax.set_title("validation (held-out worlds)" + ("; dashed: geometric" if reference else ""))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _smooth(y: np.ndarray, k: int | None = None) -> np.ndarray:
    if len(y) < 3:
        return y
    k = k or max(1, min(25, len(y) // 5))
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = np.empty_like(y)
    for i in range(len(y)):
        lo = max(0, i - k + 1)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


# ---------------------------------------------------------------------------- held-out comparison


def heldout_sim_specs(n: int = 20, seed: int = 7, first_world: int = 910):
    """``n`` held-out-world pairs (worlds ``first_world..``, < 1000, never trained on) with
    large independent yaws (|yaw| in [30, 180] deg on each cloud)."""
    from umereg.training.data import PairSpec

    rng = np.random.default_rng([seed, 0xE7A1])
    specs = []
    for i in range(n):
        w = first_world + i
        if w >= 1000:
            raise InputError("held-out worlds must stay below 1000 (>= 1000 is the synthetic benchmark)")
        ys, yt = rng.uniform(30, 180, 2) * rng.choice([-1, 1], 2)
        specs.append(PairSpec(w, ("hdl64", "hdl32")[i % 2], round(float(rng.uniform(5, 25)), 3),
                              float(rng.choice([0.0, 0.0, 90.0, 180.0])), int(rng.integers(1 << 30)),
                              round(float(ys), 3), round(float(yt), 3)))
    return specs


def compare_on_sim(kind: str, weights: str | None, out_json: str | os.PathLike, cache_dir: str | os.PathLike,
                   n: int = 20, seed: int = 7, overrides: dict | None = None) -> dict:
    """Register the held-out sim pairs (raw scans, yawed; the pipeline's own SEM) with the
    ``kind`` coloring ("learned" with ``weights``, or "geometric"); writes ``out_json``."""
    import warnings
    from dataclasses import asdict

    import umereg
    from umereg.metrics import KITTI_5DEG_2M, NORMAL_PRECISION, registration_errors
    from umereg.sim import simulate_pair
    from umereg.training.data import yaw_pair

    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, spec in enumerate(heldout_sim_specs(n, seed)):
        f = cache / f"heldout_{seed}_{i:02d}.npz"
        if f.is_file():
            with np.load(f) as z:
                s, t, T = z["src"].astype(np.float64), z["tgt"].astype(np.float64), z["T"]
        else:
            s, t, T = simulate_pair(spec.world_seed, spec.sensor, spec.distance_m, spec.heading_deg, spec.sim_seed)
            s, t, T = yaw_pair(s[:, :3].astype(np.float64), t[:, :3].astype(np.float64), T, spec.yaw_src, spec.yaw_tgt)
            tmp = f.with_name(f".{f.stem}.{os.getpid()}.npz")
            np.savez(tmp, src=s.astype(np.float32), tgt=t.astype(np.float32), T=T)
            os.replace(tmp, f)
        ov = {"coloring.kind": kind, "coloring.weights": weights, **(overrides or {})}
        t0 = time.time()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = umereg.register(s, t, "outdoor", **ov)
            rre, rte_m = registration_errors(res.T_target_source, T)
            rre_c, rte_c = registration_errors(res.T_target_source_coarse, T)
            row = {"i": i, **asdict(spec), "rre": float(rre), "rte": float(rte_m), "rre_coarse": float(rre_c),
                   "rte_coarse": float(rte_c), "time_s": time.time() - t0}
        except Exception as exc:  # noqa: BLE001
            row = {"i": i, **asdict(spec), "rre": None, "rte": None, "error": f"{type(exc).__name__}: {exc}",
                   "time_s": time.time() - t0}
        rows.append(row)
        print(json.dumps(row), flush=True)

    def rr(th, coarse=False):
        a, b = ("rre_coarse", "rte_coarse") if coarse else ("rre", "rte")
        return float(np.mean([r.get(a) is not None and r[a] <= th[0] and r[b] <= th[1] for r in rows]))

    summary = {"kind": kind, "weights": weights, "n_pairs": len(rows), "rr_normal": rr(NORMAL_PRECISION),
               "rr_5deg_2m": rr(KITTI_5DEG_2M), "rr_normal_coarse": rr(NORMAL_PRECISION, True),
               "median_time_s": float(np.median([r["time_s"] for r in rows])), "rows": rows}
    Path(out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(out_json).write_text(json.dumps(summary, indent=1) + "\n")
    return summary
