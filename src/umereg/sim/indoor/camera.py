"""Pinhole RGB-D depth camera: ray casting plus a Kinect-like depth sensor model.

Camera frame (OpenCV): x right, y down, z forward (the optical axis); poses are
``T_world_camera`` (4x4, camera -> world). A depth image holds, per pixel, the depth
along the optical axis ``z`` in metres, 0 where the sensor returns nothing (like the
16-bit depth PNGs of 3DMatch / 7-Scenes, divided by 1000).

Sensor model (defaults = Kinect v1 / PrimeSense at VGA):

* intrinsics 640 x 480, fx = fy = 525 px, principal point (319.5, 239.5);
* valid depth 0.3 - 4.5 m (everything else missing);
* axial noise ``sigma(z) = a + b (z - z0)^2`` with a = 1.2 mm, b = 1.9 mm/m^2,
  z0 = 0.4 m (Nguyen et al. 2012): 1.2 mm at 0.4 m, 6 mm at 2 m, 24 mm at 4 m;
* missing depth at grazing incidence: probability ramps from 0 at 70 deg to 1 at 80 deg
  (``max_incidence_deg``);
* missing depth on dark surfaces (albedo below 0.1, e.g. black screens, dark fabric):
  probability ``dark_dropout`` (0.9) at albedo <= 0.05, falling linearly to 0 at 0.1;
  plus a small uniform ``base_dropout`` (0.2 %);
* flying pixels: at depth discontinuities (neighbour jump > 5 cm + 3 % of z) a share
  ``flying_prob`` (30 %) of the edge pixels gets a depth mixed between the two surfaces;
* quantisation: optional disparity quantisation (``disparity_subpixel`` steps of
  1 / k px with baseline ``baseline``; off by default because the noise model above was
  fitted on real, already quantised depth) and rounding to ``depth_unit`` (1 mm, the
  16-bit PNG step).

Speed: ``stride`` renders every ``stride``-th pixel in both directions (pixels
``(k * stride, l * stride)`` of the full image; the sampled image has intrinsics
``K / stride``). The default stride 2 (320 x 240 samples) keeps the pixel footprint below
2 cm up to 4.5 m, finer than the 2.5 cm voxels of a fragment; use ``stride=1`` for the
full image.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numba as nb
import numpy as np

from umereg.errors import InputError
from umereg.sim.indoor import _raycast as rc


@dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera and its noise model (lengths in metres, angles in degrees,
    intrinsics in pixels of the full-resolution image)."""

    name: str = "kinect"
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    min_depth: float = 0.3
    max_depth: float = 4.5
    noise_a: float = 0.0012
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    max_incidence_deg: float = 80.0
    grazing_ramp_deg: float = 10.0
    dark_albedo: float = 0.1
    dark_dropout: float = 0.9
    base_dropout: float = 0.002
    flying_prob: float = 0.3
    edge_jump: float = 0.05
    edge_jump_rel: float = 0.03
    depth_unit: float = 0.001
    disparity_subpixel: float = 0.0
    baseline: float = 0.075
    stride: int = 2
    description: str = "Kinect v1 / PrimeSense-like VGA depth camera"

    def __post_init__(self) -> None:
        for f in ("width", "height", "stride"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"camera {f} must be a positive integer, got {v!r}")
        if self.width > 8192 or self.height > 8192:
            raise InputError(f"camera image {self.width} x {self.height} is too large (at most 8192 px a side)")
        for f in ("fx", "fy", "cx", "cy", "min_depth", "max_depth", "noise_a", "noise_b", "noise_z0",
                  "max_incidence_deg", "grazing_ramp_deg", "dark_albedo", "dark_dropout", "base_dropout",
                  "flying_prob", "edge_jump", "edge_jump_rel", "depth_unit", "disparity_subpixel", "baseline"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise InputError(f"camera {f} must be a finite number, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not 0 < self.min_depth < self.max_depth <= 50.0:
            raise InputError(f"need 0 < min_depth < max_depth <= 50 m, got {self.min_depth}, {self.max_depth}")
        for f in ("noise_a", "noise_b", "depth_unit", "disparity_subpixel", "edge_jump", "edge_jump_rel"):
            if getattr(self, f) < 0:
                raise InputError(f"camera {f} must be >= 0, got {getattr(self, f)}")
        for f in ("dark_dropout", "base_dropout", "flying_prob"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise InputError(f"camera {f} is a probability in [0, 1], got {getattr(self, f)}")
        if not 0 < self.max_incidence_deg <= 90 or not 0 <= self.grazing_ramp_deg < self.max_incidence_deg:
            raise InputError("need 0 < max_incidence_deg <= 90 and 0 <= grazing_ramp_deg < max_incidence_deg")
        if self.disparity_subpixel > 0 and self.baseline <= 0:
            raise InputError("disparity quantisation needs a positive baseline")

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the rendered (sampled) depth image."""
        s = self.stride
        return (self.height + s - 1) // s, (self.width + s - 1) // s

    def pixel_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Full-resolution pixel coordinates ``(us, vs)`` of the sampled columns and rows."""
        s = self.stride
        return np.arange(0, self.width, s, dtype=np.float64), np.arange(0, self.height, s, dtype=np.float64)

    def intrinsics(self) -> np.ndarray:
        """3 x 3 intrinsic matrix of the sampled image (``K / stride`` on the first two rows)."""
        s = float(self.stride)
        return np.array([[self.fx / s, 0.0, self.cx / s], [0.0, self.fy / s, self.cy / s], [0.0, 0.0, 1.0]])

    def sigma(self, z) -> np.ndarray:
        """Axial noise standard deviation (m) at depth ``z`` (m)."""
        z = np.asarray(z, dtype=np.float64)
        return self.noise_a + self.noise_b * (z - self.noise_z0) ** 2

    def max_ray_length(self) -> float:
        """Longest ray (m) that can still give a depth <= ``max_depth`` (image corner)."""
        ux = max(self.cx, self.width - 1 - self.cx) / self.fx
        vy = max(self.cy, self.height - 1 - self.cy) / self.fy
        return self.max_depth * math.sqrt(1.0 + ux * ux + vy * vy) + 0.05

    def to_dict(self) -> dict:
        return asdict(self)


CAMERAS: dict[str, DepthCamera] = {
    "kinect": DepthCamera(),
    "kinect-full": DepthCamera(name="kinect-full", stride=1,
                               description="Kinect v1 / PrimeSense-like VGA depth camera, every pixel rendered"),
}


def get_camera(camera: "str | DepthCamera" = "kinect", **overrides) -> DepthCamera:
    """A camera preset by name (``"kinect"``, ``"kinect-full"``) or a ``DepthCamera``
    passed through; keyword ``overrides`` replace fields (``get_camera("kinect", stride=1)``)."""
    if isinstance(camera, DepthCamera):
        cam = camera
    else:
        key = str(camera).strip().lower()
        if key not in CAMERAS:
            raise InputError(f"unknown depth camera {camera!r}; choose one of {', '.join(CAMERAS)}")
        cam = CAMERAS[key]
    if overrides:
        try:
            cam = replace(cam, **overrides)
        except TypeError as exc:
            raise InputError(f"bad camera override: {exc}") from None
    return cam


def check_pose(T, name: str = "T_world_camera") -> np.ndarray:
    """A finite rigid 4x4 transform as float64, else ``InputError``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError(f"{name} must be a rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)")
    return T


@nb.njit(cache=True)
def _sensor_model(z, cosi, alb, u, g, zmin, zmax, a, b, z0, cos_lo, ramp_deg, max_inc_deg, dark_alb, dark_drop,
                  base_drop, fly_prob, jump_abs, jump_rel, disp_k, fb, unit):
    """Per-pixel depth sensor model (see the module docstring). ``u`` (3, h, w) uniform and
    ``g`` (h, w) standard normal draws. Returns the depth image (0 = missing)."""
    h, w = z.shape
    zn = np.zeros((h, w))
    keep = np.zeros((h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            zz = z[i, j]
            if not (zz >= zmin and zz <= zmax):
                continue
            p = 1.0 - base_drop
            c = cosi[i, j]
            if c < cos_lo:  # grazing incidence
                inc = math.degrees(math.acos(min(max(c, 0.0), 1.0)))
                if inc >= max_inc_deg:
                    continue
                p *= 1.0 - min(max((inc - (max_inc_deg - ramp_deg)) / max(ramp_deg, 1e-9), 0.0), 1.0)
            al = alb[i, j]
            if al < dark_alb:  # dark surface
                p *= 1.0 - dark_drop * min((dark_alb - al) / (0.5 * dark_alb), 1.0)
            if u[0, i, j] >= p:
                continue
            keep[i, j] = True
            d = zz - z0
            zn[i, j] = zz + (a + b * d * d) * g[i, j]
    out = np.zeros((h, w), dtype=np.float32)
    for i in range(h):
        for j in range(w):
            if not keep[i, j]:
                continue
            v = zn[i, j]
            if fly_prob > 0.0:  # flying pixel: mix with the neighbour across the largest jump
                best = 0.0
                for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    ii = i + di
                    jj = j + dj
                    if 0 <= ii < h and 0 <= jj < w and keep[ii, jj]:
                        jmp = zn[ii, jj] - zn[i, j]
                        if abs(jmp) > abs(best):
                            best = jmp
                if abs(best) > jump_abs + jump_rel * zn[i, j] and u[1, i, j] < fly_prob:
                    v = v + (0.15 + 0.7 * u[2, i, j]) * best
            if disp_k > 0.0:
                dq = max(math.floor(fb / max(v, 1e-6) * disp_k + 0.5), 1.0) / disp_k
                v = fb / dq
            if unit > 0.0:
                v = math.floor(v / unit + 0.5) * unit
            if zmin <= v <= zmax:
                out[i, j] = v
    return out


def cast_frame(scene, T_world_camera, camera: "str | DepthCamera" = "kinect"):
    """Noise-free ray casting of one frame. Returns per sampled pixel ``(z, cos_incidence,
    albedo, surface_id)``: true depth along the optical axis (m, inf = no surface within
    reach), |cos| of the incidence angle, surface albedo and id (see ``IndoorScene.cast``)."""
    cam = get_camera(camera)
    T = check_pose(T_world_camera)
    us, vs = cam.pixel_coords()
    return rc.render_rays(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), cam.fx, cam.fy, cam.cx,
                          cam.cy, us, vs, cam.max_ray_length(), *scene.kernel_args())


def render_depth(scene, T_world_camera, camera: "str | DepthCamera" = "kinect", rng: np.random.Generator | None = None,
                 *, ideal: bool = False, return_ids: bool = False):
    """Render one depth frame of ``scene`` from ``T_world_camera``.

    Returns the depth image (rows, cols) float32 in metres along the optical axis, 0 where
    the sensor gives no depth (``camera.shape``; every ``stride``-th pixel). With
    ``ideal=True`` the exact depth of every surface within ``[min_depth, max_depth]`` is
    returned (no noise, dropout, flying pixels or quantisation; ``rng`` unused). With
    ``return_ids=True`` also the surface id per pixel (int32, -3 where depth is missing).

    All randomness comes from ``rng`` (fixed-size draws, so a frame depends only on the
    generator state).
    """
    cam = get_camera(camera)
    z, cosi, alb, ids = cast_frame(scene, T_world_camera, cam)
    if ideal:
        valid = np.isfinite(z) & (z >= cam.min_depth) & (z <= cam.max_depth)
        depth = np.where(valid, z, 0.0).astype(np.float32)
        return (depth, np.where(valid, ids, rc.HIT_NONE).astype(np.int32)) if return_ids else depth
    if not isinstance(rng, np.random.Generator):
        raise InputError("rng must be a numpy.random.Generator (np.random.default_rng(seed))")
    h, w = z.shape
    u = rng.random((3, h, w))
    g = rng.standard_normal((h, w))
    depth = _sensor_model(z, cosi, alb, u, g, cam.min_depth, cam.max_depth, cam.noise_a, cam.noise_b, cam.noise_z0,
                          math.cos(math.radians(cam.max_incidence_deg - cam.grazing_ramp_deg)),
                          cam.grazing_ramp_deg, cam.max_incidence_deg, cam.dark_albedo, cam.dark_dropout,
                          cam.base_dropout, cam.flying_prob, cam.edge_jump, cam.edge_jump_rel,
                          cam.disparity_subpixel, cam.fx * cam.baseline, cam.depth_unit)
    keep = depth > 0
    if return_ids:
        return depth, np.where(keep, ids, rc.HIT_NONE).astype(np.int32)
    return depth


def depth_to_points(depth: np.ndarray, camera: "str | DepthCamera" = "kinect") -> np.ndarray:
    """Back-project a depth image (``camera.shape``, metres, 0 = missing) to camera-frame
    points (N, 3) float64, row-major pixel order."""
    cam = get_camera(camera)
    depth = np.asarray(depth)
    if depth.shape != cam.shape:
        raise InputError(f"depth image has shape {depth.shape}, camera {cam.name} with stride {cam.stride} "
                         f"renders {cam.shape}")
    us, vs = cam.pixel_coords()
    r, c = np.nonzero(depth > 0)
    z = depth[r, c].astype(np.float64)
    out = np.empty((len(z), 3))
    out[:, 0] = (us[c] - cam.cx) / cam.fx * z
    out[:, 1] = (vs[r] - cam.cy) / cam.fy * z
    out[:, 2] = z
    return out
