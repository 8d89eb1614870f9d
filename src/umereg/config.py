"""Typed configuration of the registration pipeline and its presets.

One small pydantic model per stage; ``RegistrationConfig`` composes them. Every length
is in metres. Presets:

* ``outdoor`` — the reference implementation's KITTI hyper-parameters (method.md §1):
  rho 0.3 m, R 5 m (<= 750 neighbours), 10 000 keypoints, 2500 hypotheses, sigma 1.5 m,
  selection voxels 0.6 / 0.3 m, ICP 0.2 m at 0.3 m.
* ``indoor`` — depth fragments (3DMatch-like rooms). rho = 2.5 cm is the reference's
  3DMatch voxel; every other length is the outdoor one scaled by rho / 0.3 m (= 1/12), so
  the neighbourhood holds the same number of voxels across (sigma 0.125 m), except the
  descriptor radius R = 0.3 m, the paper's indoor R that the shipped indoor network is
  trained with. The learned coloring's hypotheses are scored by the geometric features
  (``selection.features``).
  Fragments hold fewer voxels, so 5000 keypoints, and 5000 hypotheses as the reference
  uses for low-overlap sets. Refinement by GICP, and unsure answers re-ranked after a wide
  ICP without the free-space test (``verification.without_sensors``): fused fragments have
  no single sensor.
* ``object`` — scanned objects 0.1-0.5 m across (the Stanford bunny is 0.15 m). rho 3 mm
  gives ~50 voxels across a 15 cm object; lengths scaled by rho / 0.3 m as above
  (R 5 cm); 3000 keypoints and hypotheses; refinement by GICP.

Overrides: ``RegistrationConfig.with_overrides(n_keypoints=5000, **{"selection.sigma": 1.0})``
takes a field name that is unique across stages, or ``stage.field`` / ``stage__field``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from umereg.errors import InputError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class SEMConfig(_Section):
    """Sampling Equalizer Module: surface reconstruction + uniform resampling per scan.

    ``method``: ``auto`` = ``range_image`` when the cloud is a spinning-LiDAR scan (a ring
    field is given, or the beams show in the scan order or the elevations), else ``mls``;
    ``voxel`` = plain voxel grid (the "no SEM" ablation); ``none`` = points unchanged.
    Lengths named ``*_rho`` are multiples of ``voxel_size`` so that the presets scale them.
    See docs/sem.md for how each default was chosen.
    """

    method: Literal["auto", "range_image", "poisson", "mls", "voxel", "none"] = "auto"
    voxel_size: float = Field(0.3, gt=0, description="rho: one output point per voxel, snapped to its centre")
    sample_spacing: float = Field(0.5, gt=0, le=1.0, description="surface sample lattice spacing, in rho")
    # range image
    min_range: float = Field(1.0, ge=0, description="range_image: points nearer the sensor (m) are kept raw, not meshed")
    max_edge_rho: float = Field(20.0, gt=0, description="range_image: longest triangle edge, in rho (6 m outdoor)")
    max_azimuth_gap: float = Field(4.0, gt=0, description="range_image: longest azimuth gap bridged, in nominal steps")
    max_row_gap: float = Field(2.5, gt=0, description="range_image: largest elevation step of a cross-beam edge, in beam spacings")
    steep_incidence_deg: float = Field(
        12.0, gt=0, lt=90, description="range_image: edges seen at a larger angle to the line of sight are plain surface")
    min_incidence_deg: float = Field(
        1.0, ge=0, lt=90, description="range_image: edges at a smaller angle to the line of sight are always cut")
    consistency: float = Field(
        0.35, gt=0, description="range_image: tolerated misprediction of a steep range step, share of the step")
    range_noise: float = Field(0.01, ge=0, description="range_image: relative range noise allowed in that prediction")
    # unorganised
    mls_radius_rho: float = Field(2.0, gt=0, description="mls: neighbourhood radius of the local plane fit, in rho")
    mls_max_offset: float = Field(
        0.5, gt=0, le=1.0, description="mls: largest tangential offset of a projection from the weighted centroid, in radii")
    mls_planarity: float = Field(
        0.1, gt=0, le=1 / 3, description="mls: largest smallest-eigenvalue share of the neighbourhood covariance")
    poisson_depth: int = Field(0, ge=0, le=12, description="poisson: octree depth, 0 = from extent / rho (at most 10)")
    trim_rho: float = Field(10.0, gt=0, description="poisson: mesh parts farther than this from a raw point are cut, in rho")


class ColoringConfig(_Section):
    """Per-point transformation-invariant features ("coloring")."""

    kind: Literal["auto", "learned", "geometric"] = "auto"
    weights: str | None = Field(None, description="path of learned weights; None = the packaged ones")
    device: str = Field("cpu", description="device of the learned coloring (cpu, or a torch device such as cuda)")
    engine: Literal["auto", "numba", "torch"] = Field(
        "auto", description="what runs the network: numba (CPU; needs no torch, as fast as torch here and ~1 s less "
                            "start-up), torch (any device, bf16) or auto (numba on the CPU, torch elsewhere)")
    threads: int = Field(
        1, ge=0, description="torch threads of the learned coloring's network, torch engine (0: the registration's). One is as "
                             "fast as two on 2 cores (its sparse convolutions are many small ops) and, unlike two, "
                             "does not slow down 10-30x when other processes load the cores")
    geometric_scales: tuple[float, ...] = Field(
        (0.9, 1.5, 2.4, 3.6), description="neighbourhood radii (m) of the geometric coloring"
    )


class KeypointConfig(_Section):
    n_keypoints: int = Field(10_000, gt=0, description="random SEM points per cloud (same count both sides)")
    first_pass: int = Field(
        1500, ge=0, description="keypoints of the first pass (0: one pass with n_keypoints); see umereg.pipeline.Registrar")


class DescriptorConfig(_Section):
    """Local UME descriptors H_k = [sum f, sum f p^T] / normaliser over the R-ball."""

    radius: float = Field(5.0, gt=0, description="neighbourhood radius R (m)")
    max_nn: int = Field(750, gt=0, description="neighbour cap; a seeded random subset above it")
    min_nn: int = Field(30, ge=4, description="keypoints with fewer neighbours are dropped")
    rank_tol: float = Field(1e-6, gt=0, description="drop H whose 4th singular value / 1st is below this")


class MatchingConfig(_Section):
    method: Literal["nn_softmax", "hungarian", "mutual_nn"] = "nn_softmax"
    n_hypotheses: int = Field(5000, gt=0, description="matches turned into RTUME hypotheses (second pass)")
    first_pass_hypotheses: int = Field(600, gt=0, description="hypotheses of the first pass (keypoints.first_pass)")
    third_pass_hypotheses: int = Field(
        10_000, ge=0, description="hypotheses of a third pass over the second pass's keypoints, run when the second "
                                  "pass's confidence is below selection.accept_confidence and this gives more "
                                  "hypotheses than it had (nn_softmax: at most one per source keypoint); the answer "
                                  "is the better-scored of the two passes' winners; 0 = no third pass")
    temperature: float = Field(0.05, gt=0, description="softmax temperature on 1 - d_pF")
    chunk_size: int = Field(2048, gt=0, description="source rows per GEMM chunk of the d_pF matrix")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="GEMM precision of the nearest-neighbour search: fp32 (exact, NumPy), bf16 (torch: "
                            "shortlist, then exact fp32 re-rank; ~2x faster with AMX, ~50x slower where the CPU "
                            "lacks native bf16) or auto (bf16 from bf16_min_pairs descriptor pairs on, where it "
                            "pays for torch's import, on CPUs with AVX512-BF16 / AMX; else fp32, also when torch "
                            "is not installed)")
    bf16_min_pairs: int = Field(
        25_000_000, ge=0, description="precision=auto: source x target descriptor pairs from which bf16 is used "
                                      "(the second pass's 10 000 x 10 000; the first pass's 3000 x 3000 stays fp32)")


class SelectionConfig(_Section):
    """PC-FCHT: feature-correlation score of every hypothesis, argmax."""

    source_voxel: float = Field(0.6, gt=0)
    target_voxel: float = Field(0.3, gt=0)
    field_cell: float = Field(
        0.6, gt=0, description="cell of the kernel field used for the coarse scoring of all hypotheses (m); "
                               "small next to sigma, and small enough for the field to stay in cache")
    n_points: int = Field(10_000, gt=0, description="points per cloud used for scoring")
    k: int = Field(20, gt=0, description="target neighbours per transformed source point")
    sigma: float = Field(1.5, gt=0, description="Cauchy kernel scale (m)")
    variation_k: int = Field(49, gt=0, description="neighbours for the local feature-variation weight")
    coarse_points: int = Field(
        2000, gt=0, description="source points for the fast field-based scoring of all hypotheses"
    )
    fine_points: int = Field(
        10_000, gt=0, description="source points (of n_points) for the exact re-scoring of the refine_top best")
    first_pass_coarse_points: int = Field(1000, gt=0, description="coarse_points of the first pass")
    first_pass_fine_points: int = Field(2500, gt=0, description="fine_points of the first pass")
    first_pass_n_points: int = Field(
        3000, gt=0, description="n_points of the first pass (its own, smaller, per-cloud preparation)")
    features: Literal["coloring", "geometric"] = Field(
        "coloring", description="what the scorer correlates: the coloring's features (the reference), or the "
                                "geometric coloring's (coloring.geometric_scales) of the same SEM points whatever the "
                                "coloring - the learned indoor network's hypotheses scored by the geometric features "
                                "registered more pairs than by its own (docs/simulator_indoor.md)")
    refine_top: int = Field(10, gt=0, description="hypotheses rescored exactly with all n_points")
    agree_rre_deg: float = Field(5.0, gt=0, description="hypotheses within this and agree_rte_m of the winner agree")
    agree_rte_m: float = Field(2.0, gt=0)
    accept_confidence: float = Field(
        0.7, ge=0, le=1, description="a first pass whose confidence (agreement) reaches this is accepted")


class RefinementConfig(_Section):
    method: Literal["icp", "gicp", "none"] = Field(
        "icp", description="icp: point-to-point (the reference); gicp: generalized ICP (plane-to-plane, "
                           "covariances from covariance_neighbors neighbours); none: the coarse answer")
    covariance_neighbors: int = Field(20, ge=5, description="gicp: neighbours of each point's covariance")
    max_correspondence: float = Field(0.2, gt=0, description="ICP max correspondence distance (m), final stage")
    coarse_correspondences: tuple[float, ...] = Field(
        (1.5, 0.6),
        description="wider ICP stages run first (m); () = the reference's single 0.2 m stage",
    )
    max_iterations: int = Field(200, gt=0)
    voxel_size: float = Field(0.3, gt=0, description="raw scans are voxelised at this size for ICP")
    coarse_voxel_factor: float = Field(
        1.0, ge=1.0, description="the wider stages move the source voxelised at this multiple of voxel_size "
                                 "(1 = all stages at voxel_size; the final stage always is). 2 saves ~5 % of a "
                                 "KITTI pair but stopped ICP at 1.6 instead of 0.6 deg on a tilted held-out "
                                 "pair, so it is off by default (docs/timings.md)")


class VerificationConfig(_Section):
    """Free-space verification of unsure answers (``umereg.verification``).

    When a pair's first pass is unsure (a second pass ran, or a single pass's confidence is
    below ``selection.accept_confidence``) and ``sensor_frame`` holds, the pipeline's answer
    is refined with a cheap wide ICP and tested for free-space violations; when it fails
    (or always, without ``answer_first``), the ``top_k`` best hypotheses of each pass by
    coarse score get the same, those that pass are scored exactly, and the best-scored one
    becomes the answer (docs/failures.md).

    With ``without_sensors`` the same runs for clouds that are not sensor-frame scans (fused
    fragments, maps, objects): there is no free space or up axis to test, so every candidate
    (the answer among them) gets the wide ICP and its exact score, and the best-scored one
    becomes the answer (the ``indoor`` preset; docs/simulator_indoor.md)."""

    enabled: bool = Field(True, description="verify unsure answers (acts only when sensor_frame is true, or "
                                            "without_sensors)")
    without_sensors: bool = Field(
        False, description="also when sensor_frame is false: refine every candidate with the wide ICP and keep "
                           "the best exact score (no free-space or tilt test)")
    interior: bool = Field(
        True, description="without sensors: weigh each candidate's exact score by 1 - u, u the larger share of "
                          "points it puts inside the other cloud's convex hull but farther than interior_distance "
                          "from it (umereg.interior)")
    interior_voxel: float = Field(0.6, gt=0, description="the interior test's clouds are voxelised at this (m)")
    interior_distance: float = Field(0.9, gt=0, description="a point farther than this from the other cloud is "
                                                            "unexplained (m)")
    top_k: int = Field(10, ge=1, description="hypotheses per pass, best by coarse score, that become candidates")
    voxel_size: float = Field(1.2, gt=0, description="the candidates' ICP moves the source voxelised at this (m)")
    correspondences: tuple[float, ...] = Field(
        (3.0, 1.5), min_length=1, description="the candidates' ICP stages, max correspondence distance (m) each")
    max_iterations: int = Field(10, gt=0, description="ICP iterations per stage")
    max_violation: float = Field(
        0.02, ge=0, le=1, description="a candidate may put at most this share of a scan's tested points in the other "
                                      "scan's free space, both ways")
    max_tilt_deg: float = Field(
        90.0, gt=0, le=180, description="and may tilt the source's up axis at most this far from the target's (a "
                                        "flip onto the other's ground shows no violation: > 90 deg)")
    answer_first: bool = Field(
        True, description="test the answer first and keep it when it passes (the other candidates are then not "
                          "refined): on every synthetic list, each answer the verification fixed was one that "
                          "failed the test (docs/failures.md)")


class RegistrationConfig(_Section):
    preset: str = "outdoor"
    seed: int = 0
    n_threads: int = Field(0, ge=0, description="0 = all cores")
    min_points: int = Field(100, gt=0, description="fewer SEM points than this is an error")
    sensor_frame: bool = Field(
        True, description="the clouds are single-viewpoint scans in their sensor's frame (sensor at the origin, z "
                          "up): enables the free-space signals of p_correct (umereg.freespace). Off for fused "
                          "fragments, object scans and clouds given in a map frame")
    sem: SEMConfig = SEMConfig()
    coloring: ColoringConfig = ColoringConfig()
    keypoints: KeypointConfig = KeypointConfig()
    descriptor: DescriptorConfig = DescriptorConfig()
    matching: MatchingConfig = MatchingConfig()
    selection: SelectionConfig = SelectionConfig()
    refinement: RefinementConfig = RefinementConfig()
    verification: VerificationConfig = VerificationConfig()

    # ------------------------------------------------------------------ overrides
    def with_overrides(self, **overrides: Any) -> "RegistrationConfig":
        """A copy with fields replaced; unknown or invalid values raise InputError."""
        data = self.model_dump()
        sections = {name for name, f in type(self).model_fields.items() if isinstance(data[name], dict)}
        for key, value in overrides.items():
            if value is None:
                continue
            path = key.replace("__", ".").split(".")
            if len(path) == 1 and path[0] not in data:
                owners = [s for s in sections if path[0] in data[s]]
                if len(owners) != 1:
                    hint = "unknown option" if not owners else f"ambiguous, say one of {[f'{o}.{path[0]}' for o in owners]}"
                    raise InputError(f"override {key!r}: {hint}")
                path = [owners[0], path[0]]
            node = data
            for part in path[:-1]:
                if part not in node or not isinstance(node[part], dict):
                    raise InputError(f"override {key!r}: unknown option")
                node = node[part]
            if path[-1] not in node:
                raise InputError(f"override {key!r}: unknown option")
            node[path[-1]] = value
        try:
            return type(self).model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            raise InputError(f"invalid option {loc}: {first['msg']}") from None

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), indent=2)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")


def _scaled(rho: float, **counts: Any) -> RegistrationConfig:
    """Outdoor reference with every length scaled by rho / 0.3 m."""
    s = rho / 0.3
    base = RegistrationConfig()
    return base.with_overrides(
        **{
            "sem.voxel_size": rho,
            "descriptor.radius": 5.0 * s,
            "selection.source_voxel": 0.6 * s,
            "selection.target_voxel": 0.3 * s,
            "selection.field_cell": 0.6 * s,
            "selection.sigma": 1.5 * s,
            "selection.agree_rte_m": 2.0 * s,
            "refinement.max_correspondence": 0.2 * s,
            "refinement.coarse_correspondences": tuple(d * s for d in base.refinement.coarse_correspondences),
            "refinement.voxel_size": rho,
            "verification.voxel_size": base.verification.voxel_size * s,
            "verification.correspondences": tuple(d * s for d in base.verification.correspondences),
            "verification.interior_voxel": base.verification.interior_voxel * s,
            "verification.interior_distance": base.verification.interior_distance * s,
            "coloring.geometric_scales": tuple(r * s for r in base.coloring.geometric_scales),
            **counts,
        }
    )


PRESETS: dict[str, str] = {
    "outdoor": "LiDAR scans (KITTI / nuScenes-like): the reference's KITTI settings",
    "indoor": "depth fragments of rooms (3DMatch-like): rho 2.5 cm, lengths scaled by 1/12",
    "object": "scanned objects 0.1-0.5 m across: rho 3 mm, lengths scaled by 1/100",
}


def preset(name: str) -> RegistrationConfig:
    """The named preset (see the module docstring for how each was chosen)."""
    if name == "outdoor":
        return RegistrationConfig(preset="outdoor")
    if name == "indoor":
        return _scaled(
            0.025, preset="indoor", n_keypoints=5000, n_hypotheses=5000, min_points=50, sensor_frame=False,
            **{"keypoints.first_pass": 0,  # one pass: the two-pass defaults were measured outdoors only
               # fused fragments: GICP holds walls and floors that point-to-point ICP slides along, and
               # unsure answers are re-ranked after a wide ICP without the free-space test
               # (docs/simulator_indoor.md, "Refinement and re-ranking")
               "refinement.method": "gicp", "verification.without_sensors": True,
               # the shipped indoor network (weights/indoor.pt) is trained with the paper's indoor R = 0.3 m,
               # and its hypotheses are selected best by the geometric features of the same points: 97 / 107
               # and 10 / 37 held-out pairs (step 10 700 by its own features: 91 and 3; docs/model_card_indoor.md)
               "descriptor.radius": 0.3, "selection.features": "geometric"},
        )
    if name == "object":
        return _scaled(
            0.003, preset="object", n_keypoints=3000, n_hypotheses=3000, min_points=50, sensor_frame=False,
            # GICP: on the real bunny pair (as given + 10 turns) 0.08 deg median error against the list's
            # ground truth instead of point-to-point ICP's 0.72 (docs/simulator_indoor.md)
            **{"keypoints.first_pass": 0, "refinement.method": "gicp"},
        )
    raise InputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
