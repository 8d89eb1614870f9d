"""Trust: the probability that a registration's answer is right, from its own evidence.

    from umereg.trust import assess
    p, verdict = assess(result.info["signals"], result.info["passes"], config)

``p`` (``RegistrationResult.p_correct``) is a calibrated estimate of
P(RRE <= 1.5 deg and RTE <= 0.6 m | the pipeline's signals) (``indoor``: P(RMSE < 0.2 m),
``criterion``): a logistic regression on a
few scale-free transforms of ``info["signals"]`` (``umereg.pipeline._signals``), fitted
on registrations of simulated training-world pairs *and of pairs that do not overlap at
all* (their answer is wrong whatever comes back), by ``python -m umereg.training.trust_fit``.
``verdict`` is ``"ok"`` (p >= thresholds.ok: accept), ``"fail"`` (p < thresholds.fail:
treat as no answer) or ``"uncertain"`` (check it some other way). How it was fitted and
how well it is calibrated on held-out data: docs/confidence.md.

Lengths in the features are divided by the config's own scales (the ICP distance
``refinement.max_correspondence`` and the agreement box ``selection.agree_*``), so the
features mean the same thing for every preset; the coefficients are fitted for one
preset (``weights/trust_<preset>.json``). A preset without a coefficients file gets
``(nan, "unknown")``.

Some signals are *optional* (``OPTIONAL``: the free-space violations and the tilt of
``umereg.freespace``, computed only for single-viewpoint scans): a feature whose signal is
absent or NaN is NaN, and a coefficients file may carry a ``fallback`` model fitted on the
same rows without those features, which then gives ``p_correct`` and the verdict (its own
thresholds). Without a fallback a NaN feature gives ``(nan, "unknown")``.

Pure numpy; this module never imports the training or benchmark code.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from umereg.errors import InputError

__all__ = ["FEATURES", "OPTIONAL", "TrustModel", "assess", "features", "load_model", "model_path", "VERDICTS"]

VERDICTS = ("ok", "uncertain", "fail")
UNKNOWN = "unknown"
_EPS = 1e-3  # shares are clipped to [eps, 1 - eps] before a logit


@dataclass(frozen=True)
class Scales:
    """The config lengths the features are measured in (outdoor: 0.2 m, 5 deg, 2 m)."""

    max_correspondence: float = 0.2
    agree_rre_deg: float = 5.0
    agree_rte_m: float = 2.0

    @staticmethod
    def of(config: Any = None) -> "Scales":
        if config is None:
            return Scales()
        try:
            return Scales(float(config.refinement.max_correspondence), float(config.selection.agree_rre_deg),
                          float(config.selection.agree_rte_m))
        except AttributeError:
            raise InputError("trust: config must be a RegistrationConfig (or None for the outdoor scales)") from None


def _logit(p: float) -> float:
    p = min(max(float(p), _EPS), 1.0 - _EPS)
    return math.log(p / (1.0 - p))


def _fitness_at(signals: Mapping[str, float], r: float) -> float:
    """``signals["fitness@r"]``, found by value (the key's formatting is ``f"{r:g}"``)."""
    key = f"fitness@{r:g}"
    if key in signals:
        return float(signals[key])
    for k, v in signals.items():
        if k.startswith("fitness@") and k != "fitness@":
            try:
                rk = float(k[len("fitness@"):])
            except ValueError:
                continue
            if abs(rk - r) <= 0.01 * r:
                return float(v)
    raise InputError(f"trust: the signals have no fitness at {r:g} (keys: {', '.join(sorted(signals))})")


def _get(signals: Mapping[str, float], name: str) -> float:
    if name not in signals:
        raise InputError(f"trust: the signals have no {name!r} (keys: {', '.join(sorted(signals))})")
    return float(signals[name])


# Each feature: (signals, passes, scales) -> float. Scale-free by construction.
def _f_fit(s, passes, sc):  # share of source points on the target after the final transform (logit)
    return _logit(_fitness_at(s, sc.max_correspondence))


def _f_fit_rev(s, passes, sc):  # the same from the target's side (logit)
    return _logit(_get(s, "fitness_reverse"))


def _f_sharp(s, passes, sc):  # of the points within 3 d, the share within d: a right answer is sharp
    f1 = _fitness_at(s, sc.max_correspondence)
    f3 = _fitness_at(s, 3.0 * sc.max_correspondence)
    return _logit(f1 / max(f3, _EPS))


def _f_rmse(s, passes, sc):  # RMS distance of the inliers, in units of d (nan when there are none)
    v = _get(s, "inlier_rmse")
    return 1.0 if not math.isfinite(v) else v / sc.max_correspondence


def _f_agree(s, passes, sc):  # share of the 10 best hypotheses that agree with the winner
    return _get(s, "agreement")


def _f_margin(s, passes, sc):  # winner's relative score lead over the best disagreeing hypothesis
    return min(max(_get(s, "score_margin"), 0.0), 1.0)


def _f_move_deg(s, passes, sc):  # how far ICP turned the coarse answer, in agreement boxes
    return math.log1p(max(_get(s, "icp_move_deg"), 0.0) / sc.agree_rre_deg)


def _f_move_m(s, passes, sc):  # how far ICP moved the coarse answer, in agreement boxes
    return math.log1p(max(_get(s, "icp_move_m"), 0.0) / sc.agree_rte_m)


def _f_second(s, passes, sc):  # 1 when the first pass's top hypotheses disagreed
    return 1.0 if int(passes) >= 2 else 0.0


def _optional(s, name: str) -> float:
    v = s.get(name)
    return float(v) if v is not None and math.isfinite(float(v)) else float("nan")


def _f_free(s, passes, sc):  # share of the seen source points lying in the target's free space (logit)
    v = _optional(s, "freespace_violation")
    return _logit(v) if math.isfinite(v) else v


def _f_free_rev(s, passes, sc):  # the same from the target's side (logit)
    v = _optional(s, "freespace_violation_reverse")
    return _logit(v) if math.isfinite(v) else v


def _f_upside_down(s, passes, sc):  # 1 when the answer turns the source's up axis below the target's horizon
    v = _optional(s, "tilt_deg")
    return (1.0 if v > 90.0 else 0.0) if math.isfinite(v) else v


FEATURES: dict[str, Any] = {
    "logit_fitness": _f_fit,
    "logit_fitness_reverse": _f_fit_rev,
    "logit_sharpness": _f_sharp,
    "inlier_rmse_rel": _f_rmse,
    "agreement": _f_agree,
    "score_margin": _f_margin,
    "log_icp_move_deg": _f_move_deg,
    "log_icp_move_m": _f_move_m,
    "second_pass": _f_second,
    "logit_freespace_violation": _f_free,
    "logit_freespace_violation_reverse": _f_free_rev,
    "upside_down": _f_upside_down,
}

# features of signals that not every registration has (NaN when absent: see ``fallback``)
OPTIONAL = ("logit_freespace_violation", "logit_freespace_violation_reverse", "upside_down")


def features(signals: Mapping[str, float], passes: int, config: Any = None,
             names: tuple[str, ...] | list[str] | None = None) -> dict[str, float]:
    """The model's inputs, by name (all of ``FEATURES`` unless ``names`` is given)."""
    sc = config if isinstance(config, Scales) else Scales.of(config)
    out = {}
    for name in (names or FEATURES):
        if name not in FEATURES:
            raise InputError(f"trust: unknown feature {name!r} (known: {', '.join(FEATURES)})")
        out[name] = float(FEATURES[name](signals, passes, sc))
    return out


@dataclass(frozen=True)
class TrustModel:
    """Standardised logistic regression: p = sigmoid(b + sum_i w_i (x_i - mean_i) / scale_i)."""

    features: tuple[str, ...]
    coef: tuple[float, ...]
    intercept: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    ok: float
    fail: float
    preset: str = "outdoor"
    source: str = ""
    fallback: "TrustModel | None" = None  # used when one of the features is NaN (an optional signal is absent)

    @staticmethod
    def from_dict(obj: Any, source: str = "<dict>") -> "TrustModel":
        def bad(msg: str) -> InputError:
            return InputError(f"trust coefficients {source}: {msg}")

        if not isinstance(obj, dict):
            raise bad("expected a JSON object")
        for key in ("features", "coef", "intercept", "mean", "scale", "thresholds"):
            if key not in obj:
                raise bad(f"missing key {key!r}")
        names = obj["features"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise bad("'features' must be a non-empty list of names")
        unknown = [n for n in names if n not in FEATURES]
        if unknown:
            raise bad(f"unknown feature(s) {', '.join(unknown)} (known: {', '.join(FEATURES)})")
        vecs = {}
        for key in ("coef", "mean", "scale"):
            v = obj[key]
            if not isinstance(v, list) or len(v) != len(names):
                raise bad(f"{key!r} must be a list of {len(names)} numbers (one per feature)")
            try:
                arr = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                raise bad(f"{key!r} must hold numbers") from None
            if not np.all(np.isfinite(arr)):
                raise bad(f"{key!r} holds a non-finite number")
            vecs[key] = tuple(float(x) for x in arr)
        if any(s <= 0 for s in vecs["scale"]):
            raise bad("'scale' must be positive")
        try:
            intercept = float(obj["intercept"])
            th = obj["thresholds"]
            ok, fail = float(th["ok"]), float(th["fail"])
        except (TypeError, ValueError, KeyError) as exc:
            raise bad(f"'intercept' must be a number and 'thresholds' an object with numbers 'ok' and 'fail' ({exc})") \
                from None
        if not (math.isfinite(intercept) and 0.0 <= fail <= ok <= 1.0):
            raise bad(f"need a finite intercept and 0 <= thresholds.fail <= thresholds.ok <= 1 (got {fail}, {ok})")
        fallback = None
        if obj.get("fallback") is not None:
            fallback = TrustModel.from_dict(obj["fallback"], f"{source} (fallback)")
            if any(n in OPTIONAL for n in fallback.features):
                raise bad(f"the fallback model must not use the optional features ({', '.join(OPTIONAL)})")
        return TrustModel(tuple(names), vecs["coef"], intercept, vecs["mean"], vecs["scale"], ok, fail,
                          str(obj.get("preset", "outdoor")), source, fallback)

    @staticmethod
    def load(path: str | Path) -> "TrustModel":
        path = Path(path)
        try:
            obj = json.loads(path.read_text())
        except OSError as exc:
            raise InputError(f"cannot read trust coefficients {path}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"trust coefficients {path} are not valid JSON: {exc}") from None
        return TrustModel.from_dict(obj, str(path))

    def logit(self, x: Mapping[str, float]) -> float:
        z = self.intercept
        for name, w, m, s in zip(self.features, self.coef, self.mean, self.scale):
            v = float(x[name])
            if not math.isfinite(v):
                return float("nan")
            z += w * (v - m) / s
        return z

    def evaluate(self, signals: Mapping[str, float], passes: int, config: Any = None) -> tuple[float, str]:
        """``(p_correct, verdict)``; by the fallback model (and its thresholds) when a feature
        of this one is NaN (an optional signal is absent) and there is a fallback."""
        z = self.logit(features(signals, passes, config, self.features))
        if not math.isfinite(z):
            if self.fallback is not None:
                return self.fallback.evaluate(signals, passes, config)
            return float("nan"), UNKNOWN
        p = 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))
        return p, self.verdict(p)

    def probability(self, signals: Mapping[str, float], passes: int, config: Any = None) -> float:
        return self.evaluate(signals, passes, config)[0]

    def verdict(self, p: float) -> str:
        if not math.isfinite(p):
            return UNKNOWN
        if p >= self.ok:
            return "ok"
        if p < self.fail:
            return "fail"
        return "uncertain"


# what p_correct is the probability of, per preset (the label its coefficients were fitted on)
CRITERIA = {"outdoor": "within 1.5 deg / 0.6 m",
            "indoor": "RMSE of the source points under it < 0.2 m, 3DMatch's criterion"}


def criterion(preset: str) -> str:
    """The event ``p_correct`` estimates the probability of, for ``preset``, in words."""
    return CRITERIA.get(preset, CRITERIA["outdoor"])


def model_path(preset: str = "outdoor") -> Path:
    """Where the shipped coefficients of ``preset`` live (they may not exist)."""
    return Path(__file__).parent / "weights" / f"trust_{preset}.json"


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime: float) -> TrustModel:
    return TrustModel.load(path)


def load_model(preset: str = "outdoor", path: str | Path | None = None) -> TrustModel | None:
    """The coefficients of ``preset`` (or of the file ``path``); None when ``preset`` ships none.
    A malformed file raises InputError."""
    p = Path(path) if path is not None else model_path(preset)
    if not p.is_file():
        if path is not None:
            raise InputError(f"trust coefficients {p} do not exist")
        return None
    return _load_cached(str(p), p.stat().st_mtime)


def assess(signals: Mapping[str, float] | None, passes: int, config: Any = None,
           model: TrustModel | str | Path | None = None) -> tuple[float, str]:
    """``(p_correct, verdict)`` of one registration from ``info["signals"]`` and ``info["passes"]``.

    ``config``: the RegistrationConfig used (its preset picks the coefficients and its
    lengths scale the features); None = outdoor. ``model``: a TrustModel or a path to
    use instead of the shipped coefficients. ``(nan, "unknown")`` when there are no
    signals or no coefficients for the preset.
    """
    if not signals:
        return float("nan"), UNKNOWN
    if model is None:
        model = load_model(getattr(config, "preset", "outdoor") if config is not None else "outdoor")
    elif not isinstance(model, TrustModel):
        model = load_model(path=model)
    if model is None:
        return float("nan"), UNKNOWN
    return model.evaluate(signals, passes, config)
