"""Typed configuration of a training run of the learned coloring (``umereg train``).

A run is described by one JSON file (``configs/train_outdoor.json``); every field has a
default, unknown keys are errors. Loss weights and temperatures live in ``loss`` (the
fields of :class:`umereg.training.losses.LossConfig`). ``data.kind`` picks the training
data: ``"lidar"`` (the default: simulated LiDAR pairs, ``umereg.training.data``) or
``"indoor"`` (simulated 3DMatch-style fragment pairs, ``umereg.training.indoor_data``,
configured by ``data.indoor``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from umereg.errors import InputError

__all__ = ["DataConfig", "IndoorDataConfig", "ValidationConfig", "TrainConfig", "load_train_config"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class IndoorDataConfig(_Section):
    """Simulated indoor fragment pairs (``data.kind = "indoor"``, ``umereg.training.indoor_data``).

    Each training scene (``data.world_seeds``, all < 1000; 1000-1003 are the fixed
    benchmark's held-out rooms) is scanned once by a hand-held walk of ``n_fragments`` x
    ``frames_per_fragment`` depth frames (``umereg.sim.indoor.make_scene_fragments``), and
    its pairs are drawn from the fragment pairs in the 3DMatch band (overlap above
    ``min_overlap``) or, for a share ``lo_share``, in the 3DLoMatch band ``lo_overlap``.
    """

    n_fragments: int = Field(12, ge=2, le=200, description="fragments per scene walk")
    frames_per_fragment: int = Field(50, ge=1, le=1000, description="depth frames fused into one fragment")
    walk_seed: int = Field(0, ge=0, description="seed of the scanning walk (and the sensor noise) of every scene")
    n_rooms: int | None = Field(None, ge=1, le=4, description="rooms per scene (None: drawn from the scene seed)")
    camera: str = Field("kinect", description="umereg.sim.indoor camera preset")
    camera_stride: int | None = Field(None, ge=1, le=16, description="override of the camera's pixel stride")
    fusion: Literal["tsdf", "mean"] = "tsdf"
    fragment_voxel: float = Field(0.025, gt=0, description="the simulator's fragment downsampling voxel (m)")
    min_views: int = Field(3, ge=1, description="frames that must see a fragment voxel")
    min_overlap: float = Field(0.3, ge=0, lt=1, description="3DMatch band: overlap in (min_overlap, 1]")
    lo_overlap: tuple[float, float] = Field((0.1, 0.3), description="3DLoMatch band: overlap in (lo, hi]")
    lo_share: float = Field(0.25, ge=0, le=1, description="share of pairs drawn from the 3DLoMatch band")
    rotation: Literal["so3", "none"] = Field(
        "so3", description="independent uniform random rotation of each fragment about its origin (redrawn every "
                           "epoch when data.reaugment); 'none': fragments stay in their camera frames")
    reaugment_sem: bool = Field(
        True, description="re-augmentation re-runs SEM on the freshly rotated raw fragments (kept in the scene cache); "
                          "False: rotate the cached SEM points and re-snap them to the rho grid, as for LiDAR pairs")

    @model_validator(mode="after")
    def _check(self) -> "IndoorDataConfig":
        lo, hi = self.lo_overlap
        if not (0 <= lo < hi <= 1):
            raise ValueError(f"lo_overlap must satisfy 0 <= lo < hi <= 1, got {self.lo_overlap}")
        from umereg.sim.indoor import CAMERAS

        if self.camera.strip().lower() not in CAMERAS:
            raise ValueError(f"unknown camera {self.camera!r}; choose one of {sorted(CAMERAS)}")
        return self


class DataConfig(_Section):
    """Where the training pairs come from (``umereg.training.data``)."""

    kind: Literal["lidar", "indoor"] = Field(
        "lidar", description="'lidar': simulated LiDAR pairs; 'indoor': simulated fragment pairs (data.indoor)")
    cache_dir: str = Field("runs/train_cache", description="npz cache of generated pairs (relative: to the cwd)")
    world_seeds: list[int] = Field(default_factory=lambda: list(range(0, 40)),
                                   description="simulator worlds used for training (all < 1000)")
    val_world_seeds: list[int] = Field(default_factory=lambda: [900, 901, 902, 903],
                                       description="held-out worlds for validation (< 1000, disjoint from world_seeds)")
    sensors: list[Literal["hdl64", "hdl32", "vlp16"]] = Field(default_factory=lambda: ["hdl64", "hdl32"])
    n_pairs: int = Field(200, ge=1, description="training pairs generated (then reused every epoch)")
    n_val_pairs: int = Field(8, ge=0, description="validation pairs (held-out worlds)")
    distance_m: tuple[float, float] = Field((5.0, 30.0), description="main range of pair distances")
    far_share: float = Field(0.15, ge=0, le=1, description="share of pairs drawn in (0, 5) or (30, max_distance) m")
    max_distance_m: float = Field(50.0, gt=0, le=100)
    heading_deg: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 90.0, 180.0],
                                     description="relative sensor headings asked from the simulator (drawn uniformly)")
    yaw_deg: float = Field(180.0, ge=0, le=180, description="independent random yaw in [-yaw, yaw] on each cloud")
    tilt_share: float = Field(0.0, ge=0, le=1, description="share of clouds scanned from a tilted mount")
    tilt_max_deg: float = Field(20.0, ge=0, le=45, description="a tilted mount's roll and pitch, each uniform in [-max, max]")
    fov_share: float = Field(0.0, ge=0, le=1, description="share of clouds cut to a limited horizontal field of view")
    fov_deg: tuple[float, float] = Field((90.0, 360.0), description="range of that field of view (deg), centre at random")
    sem_method: Literal["range_image", "voxel", "auto", "mls"] = Field(
        "range_image", description="SEM as at inference (range_image on sensor-frame LiDAR scans)")
    voxel_size: float = Field(0.3, gt=0)
    crop_radius: float = Field(0.0, ge=0, description="keep SEM points within this horizontal range of the sensor "
                                                       "(indoor: within this distance of the fragment origin; 0: all)")
    reaugment: bool = Field(True, description="after the first epoch, rotate cached pairs by a fresh yaw (indoor: a "
                                              "fresh SO(3) rotation per cloud, data.indoor.rotation) and re-snap")
    generate_in_background: bool = Field(True, description="a worker process generates pairs while training starts")
    kitti_root: str | None = Field(None, description="mix real KITTI scans (seq 00 frames 0-5) from this root")
    kitti_share: float = Field(0.0, ge=0, le=1, description="share of steps drawn from the real KITTI pairs")
    indoor: IndoorDataConfig | None = Field(None, description="indoor data settings (kind 'indoor'; None: defaults)")

    @model_validator(mode="after")
    def _check(self) -> "DataConfig":
        if self.kind == "indoor":
            if self.indoor is None:
                self.indoor = IndoorDataConfig()
            if self.sem_method == "range_image":
                raise ValueError("data.sem_method 'range_image' needs LiDAR scans; indoor fragments use 'mls' "
                                 "(what the indoor preset's 'auto' SEM picks for them) or 'voxel'")
            if self.kitti_share > 0:
                raise ValueError("kitti_share > 0 mixes real LiDAR scans into indoor data")
            from umereg.sim.indoor.lists import HELD_OUT_SCENES

            held = sorted(set(self.world_seeds + self.val_world_seeds) & set(HELD_OUT_SCENES))
            if held:
                raise ValueError(f"scenes {held} are the indoor benchmark's held-out rooms")
        if not self.world_seeds:
            raise ValueError("world_seeds must not be empty")
        bad = [s for s in self.world_seeds + self.val_world_seeds if s < 0 or s >= 1000]
        if bad:
            raise ValueError(f"training/validation world seeds must be in [0, 1000) (>= 1000 is the benchmark): {bad[:5]}")
        both = set(self.world_seeds) & set(self.val_world_seeds)
        if both:
            raise ValueError(f"validation worlds overlap the training worlds: {sorted(both)[:5]}")
        if self.n_val_pairs and not self.val_world_seeds:
            raise ValueError("n_val_pairs > 0 needs val_world_seeds")
        lo, hi = self.distance_m
        if not (0 <= lo <= hi <= self.max_distance_m):
            raise ValueError(f"distance_m must satisfy 0 <= lo <= hi <= max_distance_m, got {self.distance_m}")
        if not (0 < self.fov_deg[0] <= self.fov_deg[1] <= 360):
            raise ValueError(f"fov_deg must satisfy 0 < lo <= hi <= 360, got {self.fov_deg}")
        if not self.sensors:
            raise ValueError("sensors must not be empty")
        if self.kitti_share > 0 and not self.kitti_root:
            raise ValueError("kitti_share > 0 needs kitti_root")
        return self


class ValidationConfig(_Section):
    every: int = Field(200, ge=0, description="validate every N steps (0: never)")
    at_start: bool = Field(True, description="also validate the initial weights (step 0)")
    n_pairs: int = Field(8, ge=0, description="validation pairs used for the feature metrics")
    n_register: int = Field(4, ge=0, description="of those, pairs registered with umereg.register for RR")
    n_points: int = Field(3000, ge=10, description="random SEM points per cloud for the mutual-NN inlier ratio")
    inlier_radius: float = Field(0.6, gt=0)
    hyp_rre_deg: float = Field(5.0, gt=0)
    hyp_rte_m: float = Field(0.6, gt=0)
    register_overrides: dict[str, Any] = Field(default_factory=dict,
                                               description="config overrides for the validation registrations")
    preset: str | None = Field(None, description="registration preset of the RR check (None: 'outdoor' for LiDAR "
                                                 "data, 'indoor' for indoor data)")
    rr_criterion: Literal["auto", "normal", "rmse"] = Field(
        "auto", description="success of a validation registration: 'normal' = (1.5 deg, 0.6 m); 'rmse' = RMSE of the "
                            "source points under the estimate vs GT below rmse_max (3DMatch's RR); 'auto': 'rmse' for "
                            "indoor data, else 'normal'")
    rmse_max: float = Field(0.2, gt=0, description="RMSE bound (m) of the 'rmse' criterion (3DMatch: 0.2 m)")


class LossSection(_Section):
    w_pw: float = 0.5
    w_ume: float = 0.5
    w_reg: float = 0.25
    tau_pw: float = Field(0.1, gt=0)
    tau_ume: float = Field(0.1, gt=0)
    positive_radius: float = Field(0.15, gt=0)
    n_positives: int = Field(512, ge=2)
    negative_min_distance: float = Field(5.0, ge=0)
    n_keypoints: int = Field(256, ge=2)
    overlap_radius: float = Field(0.6, gt=0)
    radius: float = Field(5.0, gt=0)
    max_nn: int = Field(750, ge=4)
    min_nn: int = Field(300, ge=1)
    cube_half_side: float = Field(30.0, gt=0)
    min_overlap_ratio: float = Field(0.75, ge=0, le=1)
    use_ume_losses: bool = True


class TrainConfig(_Section):
    name: str = "outdoor"
    network: str = Field("resunet_small2_half", description="umereg.nn architecture name")
    out_dim: int = Field(32, ge=1)
    seed: int = Field(0, ge=0)
    steps: int = Field(1000, ge=1)
    lr: float = Field(1e-4, gt=0, description="peak learning rate (Adam)")
    lr_schedule: Literal["constant", "cosine"] = Field(
        "constant", description="'cosine': linear warm-up, then cosine decay from lr to lr_min at `steps`")
    warmup_steps: int = Field(0, ge=0, description="linear warm-up steps of the cosine schedule")
    lr_min: float = Field(0.0, ge=0, description="learning rate at the end of the cosine schedule")
    state_dir: str | None = Field(
        None, description="folder kept in the repository: compact resume state (state.pt, <= 15 MB, overwritten), "
                          "fp16 weights, thinned log and curves, written at every checkpoint")
    grad_accum: int = Field(1, ge=1, description="pairs per optimiser step")
    grad_clip: float = Field(10.0, ge=0, description="max gradient norm (0: off)")
    max_wall_s: float = Field(0.0, ge=0, description="stop (with a checkpoint) after this wall time (0: no limit)")
    checkpoint_every: int = Field(25, ge=1)
    log_every: int = Field(1, ge=1)
    threads: int = Field(2, ge=1, description="torch.set_num_threads on CPU")
    prefetch: bool = Field(
        True, description="make the next step's pair (cache read, re-augmentation, SEM) in a background thread while "
                          "the current step runs; the same pairs as without it")
    bf16: Literal["auto", "on", "off"] = Field("off", description="bf16 autocast of the network ('auto': if umereg.nn.bf16_supported)")
    device: str = Field("auto", description="'auto' (cuda when available), 'cpu', 'cuda', 'cuda:1', ...")
    init_weights: str | None = Field(None, description="start from these weights (umereg.nn weights file)")
    data: DataConfig = Field(default_factory=DataConfig)
    validation: ValidationConfig = Field(default_factory=ValidationConfig)
    loss: LossSection = Field(default_factory=LossSection)

    @model_validator(mode="after")
    def _check(self) -> "TrainConfig":
        from umereg.nn import NETWORKS

        if self.network not in NETWORKS:
            raise ValueError(f"unknown network {self.network!r}; available: {sorted(NETWORKS)}")
        if self.validation.n_register > self.validation.n_pairs:
            raise ValueError("validation.n_register must not exceed validation.n_pairs")
        if self.validation.n_pairs > self.data.n_val_pairs:
            raise ValueError("validation.n_pairs must not exceed data.n_val_pairs")
        if self.data.kind == "indoor":
            rho = self.data.voxel_size
            if self.loss.radius > 40 * rho or self.loss.positive_radius > 2 * rho:
                raise ValueError(
                    f"loss lengths (radius {self.loss.radius} m, positive_radius {self.loss.positive_radius} m) do not "
                    f"fit indoor data at rho {rho} m (the outdoor defaults?); see configs/train_indoor.json")
        if self.validation.preset is not None:
            from umereg.config import PRESETS

            if self.validation.preset not in PRESETS:
                raise ValueError(f"unknown validation.preset {self.validation.preset!r}; choose one of {sorted(PRESETS)}")
        return self

    def loss_config(self):
        from umereg.training.losses import LossConfig

        d = self.loss.model_dump()
        d.pop("use_ume_losses")
        return LossConfig(**d)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.model_dump(mode="json"), indent=2) + "\n")


def _format_error(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = ".".join(str(x) for x in e.get("loc", ())) or "config"
        parts.append(f"{loc}: {e.get('msg')}")
    return "; ".join(parts)


def parse_train_config(data: Any, source: str = "config") -> TrainConfig:
    if not isinstance(data, dict):
        raise InputError(f"{source}: a training config must be a JSON object, got {type(data).__name__}")
    try:
        return TrainConfig(**data)
    except ValidationError as exc:
        raise InputError(f"{source}: invalid training config: {_format_error(exc)}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source}: invalid training config: {exc}") from None


def apply_overrides(data: dict, overrides: dict[str, Any] | None) -> dict:
    """Set dotted keys of a raw config dict in place (``{"data.n_pairs": 10}``) and return it."""
    for key, value in (overrides or {}).items():
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node, dict):
                raise InputError(f"override {key!r}: {p!r} is not a section")
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return data


def load_train_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read and validate a training config; ``overrides`` = {"data.n_pairs": 10, ...}."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"training config {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    return parse_train_config(apply_overrides(data, overrides), str(path))
