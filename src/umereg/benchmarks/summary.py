"""Benchmark summaries (method.md §4) and their tables.

``summarize(records)`` turns the runner's per-pair records into ``summary.json``:

* ``rr_normal`` (1.5 deg, 0.6 m), ``rr_strict`` (1 deg, 0.1 m), ``rr_5deg_2m`` — shares of
  all pairs (a pair whose method raised counts as a failure);
* ``mrre`` / ``mrte`` — means over ALL pairs, failures included (a raised error counts
  with the identity estimate); ``mrre_recalled`` / ``mrte_recalled`` — means over the
  pairs recalled at normal precision (the other common convention);
* medians, mean CRE, timings (``median_time_s`` is the method's wall time per pair,
  loading excluded), the same for the coarse estimate when the method reports one;
* ``by_rotation`` / ``by_distance`` / ``by_overlap`` — the same block per GT bin;
  ``by_source_rotation`` (``as_given`` / ``rotated``) when the pairs come from
  ``umereg bench --rotations N`` (``umereg.datasets.rotations``);
  ``by_distance_wide`` ([0,10), [10,20), [20,30), [30,50), [50,inf)) and
  ``by_overlap_wide`` ([0,0.3), [0.3,0.5), [0.5,1]) repeat it in the hard-pairs issue's
  wider bins (overlap ones only when the pairs' metadata has ``overlap``);
* for 3DMatch: ``inlier_ratio`` (putative correspondences within 10 cm under GT, mean
  over pairs), ``feature_match_recall`` (share of those pairs with an inlier ratio above
  5 %) and ``rr_rmse`` (share with RMSE < 0.2 m under GT, RMSE over the source
  points).
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from umereg.metrics import KITTI_5DEG_2M, NORMAL_PRECISION, STRICT_PRECISION

ROTATION_BINS = ((0, 30), (30, 60), (60, 90), (90, 120), (120, 150), (150, 180))
DISTANCE_BINS = ((0, 5), (5, 10), (10, 20), (20, 30), (30, 40), (40, 50), (50, float("inf")))
OVERLAP_BINS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 1.0))
DISTANCE_BINS_WIDE = ((0, 10), (10, 20), (20, 30), (30, 50), (50, float("inf")))
OVERLAP_BINS_WIDE = ((0.0, 0.3), (0.3, 0.5), (0.5, 1.0))
RMSE_THRESHOLD_3DMATCH = 0.2
FMR_INLIER_RATIO = 0.05  # feature-match recall: share of pairs with an inlier ratio above this


def _f(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def _block(recs: Sequence[dict[str, Any]], dataset_kind: str | None = None) -> dict[str, Any]:
    n = len(recs)
    rre = np.array([_f(r.get("rre_deg")) for r in recs])
    rte = np.array([_f(r.get("rte_m")) for r in recs])
    cre = np.array([_f(r.get("cre")) for r in recs])
    tm = np.array([_f(r.get("time_s")) for r in recs])
    failed = np.array([bool(r.get("failed")) for r in recs])

    def rr(th: tuple[float, float], a: np.ndarray = rre, b: np.ndarray = rte) -> float:
        if n == 0:
            return float("nan")
        ok = (a <= th[0]) & (b <= th[1]) & ~failed
        return float(np.mean(ok))

    def mean(a: np.ndarray) -> float:
        a = a[np.isfinite(a)]
        return float(np.mean(a)) if len(a) else float("nan")

    def med(a: np.ndarray) -> float:
        a = a[np.isfinite(a)]
        return float(np.median(a)) if len(a) else float("nan")

    ok_normal = (rre <= NORMAL_PRECISION[0]) & (rte <= NORMAL_PRECISION[1]) & ~failed
    out: dict[str, Any] = {
        "n_pairs": n,
        "n_failed": int(failed.sum()),
        "rr_normal": rr(NORMAL_PRECISION),
        "rr_strict": rr(STRICT_PRECISION),
        "rr_5deg_2m": rr(KITTI_5DEG_2M),
        "mrre": mean(rre),
        "mrte": mean(rte),
        "mrre_recalled": mean(rre[ok_normal]),
        "mrte_recalled": mean(rte[ok_normal]),
        "median_rre": med(rre),
        "median_rte": med(rte),
        "mean_cre": mean(cre),
        "median_time_s": med(tm),
        "mean_time_s": mean(tm),
    }
    if any("rre_coarse_deg" in r for r in recs):
        rc = np.array([_f(r.get("rre_coarse_deg")) for r in recs])
        tc = np.array([_f(r.get("rte_coarse_m")) for r in recs])
        out["coarse_rr_normal"] = rr(NORMAL_PRECISION, rc, tc)
        out["coarse_rr_5deg_2m"] = rr(KITTI_5DEG_2M, rc, tc)
    irs = np.array([_f(r.get("inlier_ratio")) for r in recs])
    if np.isfinite(irs).any():
        out["inlier_ratio"] = mean(irs)
        if dataset_kind == "3dmatch":  # FMR: pairs whose matches are > 5 % inliers (tau2; tau1 = 10 cm)
            has = np.isfinite(irs)
            out["feature_match_recall"] = float(np.mean(irs[has] > FMR_INLIER_RATIO))
    if dataset_kind == "3dmatch":
        rmse = np.array([_f(r.get("rmse_m")) for r in recs])
        out["rr_rmse"] = float(np.mean((rmse < RMSE_THRESHOLD_3DMATCH) & ~failed)) if n else float("nan")
    return out


def _binned(recs: Sequence[dict[str, Any]], key: str, bins: Iterable[tuple[float, float]], kind: str | None) -> dict[str, Any]:
    bins = list(bins)
    out: dict[str, Any] = {}
    for k, (lo, hi) in enumerate(bins):
        last = k == len(bins) - 1
        label = f"[{lo:g},{hi:g}{']' if last and np.isfinite(hi) else ')'}"
        sel = []
        for r in recs:
            v = _f((r.get("metadata") or {}).get(key))
            if np.isfinite(v) and lo <= v and (v < hi or (last and v <= hi)):
                sel.append(r)
        if sel:
            b = _block(sel, kind)
            out[label] = {k2: b[k2] for k2 in ("n_pairs", "rr_normal", "rr_strict", "rr_5deg_2m", "mrre", "mrte")}
    return out


def summarize(records: Sequence[dict[str, Any]], kind: str | None = None, **info: Any) -> dict[str, Any]:
    """The summary of a run (see the module docstring); ``info`` is copied in first."""
    recs = sorted(records, key=lambda r: r.get("index", 0))
    out: dict[str, Any] = dict(info)
    out.update(_block(recs, kind))
    out["total_time_s"] = float(np.nansum([_f(r.get("time_s")) for r in recs])) if recs else 0.0
    out["by_rotation"] = _binned(recs, "rotation_deg", ROTATION_BINS, kind)
    out["by_distance"] = _binned(recs, "distance_m", DISTANCE_BINS, kind)
    if any("overlap" in (r.get("metadata") or {}) for r in recs):
        out["by_overlap"] = _binned(recs, "overlap", OVERLAP_BINS, kind)
    out["by_distance_wide"] = _binned(recs, "distance_m", DISTANCE_BINS_WIDE, kind)
    if any("overlap" in (r.get("metadata") or {}) for r in recs):
        out["by_overlap_wide"] = _binned(recs, "overlap", OVERLAP_BINS_WIDE, kind)
    if any("rotation_trial" in (r.get("metadata") or {}) for r in recs):  # umereg bench --rotations
        out["by_source_rotation"] = _by_trial(recs, kind)
    return json_clean(out)


def _by_trial(recs: Sequence[dict[str, Any]], kind: str | None) -> dict[str, Any]:
    """The pairs as given (trial 0) and with a turned source (trials >= 1), each summarised."""
    out: dict[str, Any] = {}
    for label, keep in (("as_given", lambda t: t == 0), ("rotated", lambda t: t > 0)):
        sel = [r for r in recs if keep(int((r.get("metadata") or {}).get("rotation_trial", 0)))]
        if sel:
            b = _block(sel, kind)
            out[label] = {k: b[k] for k in ("n_pairs", "rr_normal", "rr_strict", "rr_5deg_2m", "mrre", "mrte", "rr_rmse")
                          if k in b}
    return out


def json_clean(obj: Any) -> Any:
    """Recursively replace non-finite floats by None and numpy scalars by Python ones."""
    if isinstance(obj, dict):
        return {str(k): json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_clean(obj.tolist())
    if isinstance(obj, np.generic):
        return json_clean(obj.item())
    return _clean(obj)


# --------------------------------------------------------------------------- tables

TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("n_pairs", "pairs", "d"),
    ("n_failed", "errors raised", "d"),
    ("rr_normal", "RR normal (1.5°, 0.6 m) %", "pct"),
    ("rr_strict", "RR strict (1°, 0.1 m) %", "pct"),
    ("rr_5deg_2m", "RR (5°, 2 m) %", "pct"),
    ("coarse_rr_normal", "RR normal before refinement %", "pct"),
    ("mrre", "mRRE ° (all pairs)", "f2"),
    ("mrte", "mRTE m (all pairs)", "f3"),
    ("mrre_recalled", "mRRE ° (recalled)", "f3"),
    ("mrte_recalled", "mRTE m (recalled)", "f3"),
    ("mean_cre", "mean CRE m", "f3"),
    ("inlier_ratio", "inlier ratio %", "pct"),
    ("feature_match_recall", "feature-match recall (IR > 5 %) %", "pct"),
    ("rr_rmse", "RR (RMSE < 0.2 m) %", "pct"),
    ("median_time_s", "median time s / pair", "f2"),
)


def fmt(v: Any, how: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if how == "d":
        return str(int(v))
    if how == "pct":
        return f"{100 * float(v):.1f}"
    return f"{float(v):.{how[1]}f}"


def summary_table(summaries: Sequence[dict[str, Any]], labels: Sequence[str], title: str | None = None):
    """A rich Table with one column per run, one row per metric, then RR normal per bin."""
    from rich.table import Table

    table = Table(title=title, show_lines=False)
    table.add_column("metric", style="bold")
    for lab in labels:
        table.add_column(lab, justify="right")
    for key, name, how in TABLE_ROWS:
        if any(s.get(key) is not None for s in summaries):
            table.add_row(name, *[fmt(s.get(key), how) for s in summaries])
    for group, title_ in (("by_rotation", "rotation"), ("by_distance", "distance m"), ("by_overlap", "overlap"),
                          ("by_distance_wide", "distance m (wide)"), ("by_overlap_wide", "overlap (wide)")):
        labels_ = []
        for s in summaries:
            for b in (s.get(group) or {}):
                if b not in labels_:
                    labels_.append(b)
        if len(labels_) <= 1 and group != "by_rotation":
            continue
        for b in labels_:
            cells = []
            for s in summaries:
                e = (s.get(group) or {}).get(b)
                cells.append("–" if e is None else f"{fmt(e['rr_normal'], 'pct')} (n={e['n_pairs']})")
            table.add_row(f"RR normal, {title_} {b}", *cells)
    for b, name in (("as_given", "as given"), ("rotated", "source rotated")):  # umereg bench --rotations
        entries = [(s.get("by_source_rotation") or {}).get(b) for s in summaries]
        if not any(entries):
            continue
        for key, what in (("rr_normal", "RR normal"), ("rr_rmse", "RR (RMSE < 0.2 m)")):
            if any(e and e.get(key) is not None for e in entries):
                table.add_row(f"{what}, {name}", *["–" if not e or e.get(key) is None else
                                                   f"{fmt(e[key], 'pct')} (n={e['n_pairs']})" for e in entries])
    return table
