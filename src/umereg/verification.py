"""Free-space verification of an unsure answer (docs/failures.md, "Free-space verification as a stage").

On far, low-overlap pairs the PC-FCHT winner is often a symmetric wrong answer - the
road the other way (~180 deg), a quarter turn, or the right road shifted tens of metres
along itself - while a hypothesis near the truth ranks among the first few by coarse
score. A wrong answer of that kind puts walls and cars of one scan where the other scan's
beams passed freely; a right one does not. So, for an unsure pair, each candidate
(``VerificationConfig.top_k`` per pass, and the pipeline's answer) is

1. moved into its basin by a cheap wide ICP (``umereg.refinement.wide_icp``: the source
   voxelised at ``voxel_size``, ``correspondences`` stages of ``max_iterations``),
2. tested against both scans' free space (``umereg.freespace``: both range images are
   built once per pair) and for a flip (the source's up axis more than ``max_tilt_deg``
   from the target's),
3. scored exactly by the pass's PC-FCHT scorer (its ``fine_points``) if it passed;

and the best-scored candidate that passes becomes the answer (none passes: the answer
stays). With ``answer_first`` (the default) the answer is tested first and, when it
passes, stands without the other candidates being refined: on every synthetic list, no
answer that passed was ever improved on (docs/failures.md), and a pair whose answer passes
then costs one wide ICP. The pipeline refines the result as any
answer.

The free-space and tilt tests need single-viewpoint scans in their sensors' frames
(``RegistrationConfig.sensor_frame``). Without sensors (``source_sensor=None``: fused depth
fragments, maps, objects) steps 1 and 3 run for every candidate, the answer among them, and
the best exact score wins (``VerificationConfig.without_sensors``) - weighed, with
``VerificationConfig.interior``, by ``1 - u``, ``u`` the larger of the two shares of
``umereg.interior`` (points put inside the other cloud's hull but on nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umereg.config import VerificationConfig
from umereg.freespace import DEFAULT, FreeSpaceConfig, range_image, tilt_deg, violations
from umereg.interior import interior_shares, prepare_interior
from umereg.refinement import IcpCloud, wide_icp

__all__ = ["VerificationResult", "verify"]


@dataclass
class VerificationResult:
    T_target_source: np.ndarray  # (C, 4, 4) the candidates after the wide ICP (NaN: not refined)
    exact: np.ndarray  # (C,) exact PC-FCHT score at those transforms (NaN: not scored - it failed the
    #                    tests, or it is an answer that passed with answer_first)
    violation: np.ndarray  # (C,) share of the source's tested points in the target's free space (NaN: none
    #                        seen, or not refined)
    violation_reverse: np.ndarray  # (C,) the same, target points in the source's free space
    tilt_deg: np.ndarray  # (C,) angle between the two up axes
    passed: np.ndarray  # (C,) bool: within max_violation both ways and max_tilt_deg
    best: int  # the best-scored candidate that passed (0 when answer_first and the answer passed); -1: none did
    interior: np.ndarray | None = None  # (C, 2) without sensors: umereg.interior's shares both ways (NaN: not
    #                                     measured); None with sensors


def verify(T_candidates: np.ndarray, source: IcpCloud, target: IcpCloud, scorer, source_sensor: np.ndarray | None,
           target_sensor: np.ndarray | None, d: float, config: VerificationConfig, n_threads: int = 1,
           freespace: FreeSpaceConfig = DEFAULT) -> VerificationResult:
    """Verify candidate transforms ``T_candidates`` (C, 4, 4) of ``source`` into ``target``.

    ``scorer``: the pass's :class:`umereg.selection.FeatureCorrelationScorer` (same local
    frames as the ICP clouds); ``*_sensor``: each sensor's position in its cloud's frame;
    ``d``: the ICP distance, the free-space margins' length unit. A violation that cannot
    be measured (no tested point seen by the other sensor) counts as failed. Both sensors
    None: no test (violations and tilts stay NaN), every candidate is refined and scored."""
    T0 = np.asarray(T_candidates, dtype=np.float64)
    if T0.ndim != 3 or T0.shape[1:] != (4, 4) or len(T0) == 0:
        raise ValueError(f"T_candidates must be (C, 4, 4) with C >= 1, got shape {T0.shape}")
    n = len(T0)
    T = np.full((n, 4, 4), np.nan)
    viol, viol_rev, tilt = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    if (source_sensor is None) != (target_sensor is None):
        raise ValueError("give both sensor positions or neither")
    sensors = source_sensor is not None
    if sensors:
        image_target = range_image(target.points, target_sensor, d, freespace)
        image_source = range_image(source.points, source_sensor, d, freespace)

    def test(c: int) -> bool:
        T[c] = wide_icp(source, target, T0[c], config.voxel_size, tuple(config.correspondences),
                        config.max_iterations, n_threads)
        if not sensors:  # nothing to test: every refined candidate is scored
            return bool(np.all(np.isfinite(T[c])))
        viol[c], _ = violations(source.points, T[c], target_sensor, image_target, d, freespace)
        viol_rev[c], _ = violations(target.points, np.linalg.inv(T[c]), source_sensor, image_source, d, freespace)
        tilt[c] = tilt_deg(T[c])
        with np.errstate(invalid="ignore"):  # NaN compares false: not passed
            return bool(viol[c] <= config.max_violation and viol_rev[c] <= config.max_violation
                        and tilt[c] <= config.max_tilt_deg)

    passed = np.zeros(n, bool)
    answer_first = config.answer_first and sensors  # without a test, the answer would always "pass"
    if answer_first and test(0):  # the answer passes: it stands (unscored), nothing else is refined
        passed[0] = True
        return VerificationResult(T, np.full(n, np.nan), viol, viol_rev, tilt, passed, 0)
    for c in range(1 if answer_first else 0, n):
        passed[c] = test(c)
    exact, passed, best = _score(T, passed, scorer)
    if sensors:
        return VerificationResult(T, exact, viol, viol_rev, tilt, passed, best)
    shares = np.full((n, 2), np.nan)
    if config.interior and passed.sum() > 1:  # weigh each score by the interior test (umereg.interior)
        cloud_s = prepare_interior(source.points, config.interior_voxel)
        cloud_t = prepare_interior(target.points, config.interior_voxel)
        for c in np.flatnonzero(passed):
            shares[c] = interior_shares(cloud_s, cloud_t, T[c], config.interior_distance)
        u = shares[passed].max(axis=1)
        weighed = exact[passed] - np.abs(exact[passed]) * u  # exact x (1 - u) for positive scores
        best = int(np.flatnonzero(passed)[np.argmax(weighed)])
    return VerificationResult(T, exact, viol, viol_rev, tilt, passed, best, shares)


def _score(T: np.ndarray, passed: np.ndarray, scorer) -> tuple[np.ndarray, np.ndarray, int]:
    """Exact scores of the candidates that passed (the costly part: only those), the ones
    still standing (a finite score) and the best of them (-1: none)."""
    exact = np.full(len(T), np.nan)
    if passed.any():
        exact[passed] = scorer.score(T[passed, :3, :3], T[passed, :3, 3], scorer.config.fine_points)
    passed = passed & np.isfinite(exact)
    best = int(np.flatnonzero(passed)[np.argmax(exact[passed])]) if passed.any() else -1
    return exact, passed, best
