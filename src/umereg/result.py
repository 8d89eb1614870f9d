"""The result of one registration."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RegistrationResult:
    """What ``umereg.register`` returns.

    Attributes
    ----------
    T_target_source:
        4x4 float64 rigid transform mapping source points into the target frame
        (x_target = R x_source + t), after refinement.
    T_target_source_coarse:
        The selected RTUME hypothesis before refinement (the verification's choice, when it
        replaced the answer).
    score:
        PC-FCHT feature-correlation score of the selected hypothesis (higher is better;
        comparable between hypotheses of one pair, not across pairs); when the free-space
        verification replaced the answer (``info["verification"]["replaced"]``), the exact
        score of the replacement after its wide ICP.
    confidence:
        In [0, 1]: the share of the ten best-scoring hypotheses that agree with the selected
        one within (selection.agree_rre_deg, selection.agree_rte_m), i.e. (5 deg, 2 m) outdoors.
        Wrong hypotheses scatter at random, so agreement means several independent
        descriptor matches voted for the same answer: 1.0 = all ten agree; 0.1 = only the
        winner. See docs/confidence.md for how it separates correct from failed pairs.
    n_hypotheses:
        Number of RTUME hypotheses scored.
    timings:
        Seconds per stage (``sem``, ``coloring``, ``keypoints``, ``descriptors``,
        ``matching``, ``estimation``, ``selection``, ``verification`` (unsure pairs only),
        ``refinement``, ``total``).
    fitness:
        Share of (voxelised) source points with a target point within
        ``refinement.max_correspondence`` after the final transform.
    info:
        Extra diagnostics (counts of points per stage, coloring used, ...);
        ``info["signals"]`` holds the evidence ``p_correct`` is computed from.
    p_correct:
        Calibrated probability that the transform is right at normal precision
        (RRE <= 1.5 deg and RTE <= 0.6 m), from ``umereg.trust`` (docs/confidence.md);
        NaN when the preset ships no trust coefficients.
    verdict:
        ``"ok"`` (p_correct >= the model's ``ok`` threshold: accept), ``"uncertain"``
        (check it), ``"fail"`` (p_correct < the ``fail`` threshold: treat as no answer), or
        ``"unknown"`` (no p_correct).
    diagnostics:
        Only with ``register(..., diagnostics=True)``: every hypothesis (local frames),
        its scores and match, and the prepared clouds. Not part of ``to_dict``.
    """

    T_target_source: np.ndarray
    T_target_source_coarse: np.ndarray
    score: float
    confidence: float
    n_hypotheses: int
    timings: dict[str, float] = field(default_factory=dict)
    fitness: float = float("nan")
    info: dict[str, Any] = field(default_factory=dict)
    p_correct: float = float("nan")
    verdict: str = "unknown"
    diagnostics: dict[str, Any] | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the CLI's ``--json`` object)."""
        return {
            "transform": np.asarray(self.T_target_source, dtype=float).tolist(),
            "transform_coarse": np.asarray(self.T_target_source_coarse, dtype=float).tolist(),
            "score": _json_float(self.score),
            "confidence": _json_float(self.confidence),
            "fitness": _json_float(self.fitness),
            "p_correct": _json_float(self.p_correct),
            "verdict": str(self.verdict),
            "n_hypotheses": int(self.n_hypotheses),
            "timings": {k: _json_float(v) for k, v in self.timings.items()},
            "info": _json_safe(self.info),
        }


def _json_float(v: float) -> float | None:
    """A float for JSON: NaN becomes null (strict JSON has no NaN)."""
    v = float(v)
    return v if v == v else None


def _json_safe(obj: Any) -> Any:
    """``obj`` with every NaN / Inf float made null, numpy scalars made Python ones (so
    ``json.dumps`` writes strict JSON: the signals hold NaN when a stage had nothing)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
