"""Spinning-LiDAR sensor specifications (beam tables, ranges, noise).

Elevation tables are stored top beam first; the *ring* index of a return is its
position in that table (ring 0 = highest beam).

Sources of the numbers (manufacturer data sheets and the dataset papers):

* **HDL-64E (KITTI)** - 64 lasers in two blocks. Upper block: 32 lasers from +2.0 deg
  down to -8.33 deg at 1/3 deg spacing; lower block: 32 lasers from -8.83 deg down to
  -24.8 deg (about 0.52 deg spacing), i.e. the 26.8 deg vertical field of view usually
  quoted for KITTI. 10 Hz, about 2083 firings per revolution (0.173 deg), 120 m range,
  mounted 1.73 m above the road on the KITTI car.
* **HDL-32E (nuScenes)** - 32 lasers from +10.67 deg to -30.67 deg at 1.333 deg
  spacing, about 1084 firings per revolution at 20 Hz, 70-100 m range (we use 100 m),
  mounted about 1.84 m above the road on the nuScenes car.
* **VLP-16** - 16 lasers from +15 deg to -15 deg at 2 deg spacing, about 1800 firings per
  revolution at 10 Hz (0.2 deg), 100 m range; mounted 1.73 m by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umereg.errors import InputError


@dataclass(frozen=True, eq=False)
class SensorSpec:
    """A spinning multi-beam LiDAR.

    Attributes:
        name: short key (``"hdl64"``, ...).
        elevations_deg: beam elevation angles in degrees, highest beam first (ring order).
        azimuth_steps: firings per revolution (horizontal samples per beam).
        max_range: maximum range in metres; returns beyond are dropped.
        min_range: returns closer than this are dropped (metres).
        mount_height: height of the optical centre above the road in metres.
        range_sigma: standard deviation of the Gaussian range noise in metres.
        rate_hz: rotation rate (only used for ``times.txt``).
        base_dropout: probability that any return is lost, regardless of geometry.
        detect_range: range (m) at which a return off a 35 %-reflective target at normal
            incidence is lost with probability 1/2 (darker targets are lost earlier).
    """

    name: str
    elevations_deg: np.ndarray
    azimuth_steps: int
    max_range: float
    min_range: float = 1.0
    mount_height: float = 1.73
    range_sigma: float = 0.015
    rate_hz: float = 10.0
    base_dropout: float = 0.01
    detect_range: float = 110.0
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        el = np.array(self.elevations_deg, dtype=np.float64)
        el.setflags(write=False)
        object.__setattr__(self, "elevations_deg", el)

    @property
    def n_beams(self) -> int:
        return int(len(self.elevations_deg))

    @property
    def n_rays(self) -> int:
        return self.n_beams * int(self.azimuth_steps)

    def beam_directions(self, azimuth_phase: float = 0.0) -> np.ndarray:
        """Unit ray directions in the sensor frame, firing order (azimuth-major).

        Returns an ``(azimuth_steps * n_beams, 3)`` float64 array; ray ``k`` belongs to
        ring ``k % n_beams``. The head spins clockwise seen from above (like Velodynes),
        starting at ``azimuth_phase`` radians behind the sensor.
        """
        el = np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))
        az = azimuth_phase + np.pi - np.arange(self.azimuth_steps) * (2.0 * np.pi / self.azimuth_steps)
        ce, se = np.cos(el), np.sin(el)
        ca, sa = np.cos(az), np.sin(az)
        d = np.empty((self.azimuth_steps, self.n_beams, 3))
        d[..., 0] = ca[:, None] * ce[None, :]
        d[..., 1] = sa[:, None] * ce[None, :]
        d[..., 2] = se[None, :]
        return d.reshape(-1, 3)


def _hdl64_elevations() -> np.ndarray:
    upper = 2.0 - np.arange(32) / 3.0  # +2.0 .. -8.33 deg at 1/3 deg
    lower = np.linspace(-8.83, -24.8, 32)  # -8.83 .. -24.8 deg
    return np.concatenate([upper, lower])


SENSORS: dict[str, SensorSpec] = {
    "hdl64": SensorSpec(
        name="hdl64",
        elevations_deg=_hdl64_elevations(),
        azimuth_steps=2083,
        max_range=120.0,
        min_range=2.5,
        mount_height=1.73,
        range_sigma=0.015,
        rate_hz=10.0,
        detect_range=115.0,
        description="Velodyne HDL-64E as mounted on the KITTI car",
    ),
    "hdl32": SensorSpec(
        name="hdl32",
        elevations_deg=np.linspace(10.67, -30.67, 32),
        azimuth_steps=1084,
        max_range=100.0,
        min_range=1.0,
        mount_height=1.84,
        range_sigma=0.02,
        rate_hz=20.0,
        detect_range=85.0,
        description="Velodyne HDL-32E as mounted on the nuScenes car",
    ),
    "vlp16": SensorSpec(
        name="vlp16",
        elevations_deg=np.linspace(15.0, -15.0, 16),
        azimuth_steps=1800,
        max_range=100.0,
        min_range=1.0,
        mount_height=1.73,
        range_sigma=0.015,
        rate_hz=10.0,
        detect_range=95.0,
        description="Velodyne VLP-16 (Puck)",
    ),
}


def get_sensor(sensor: "str | SensorSpec") -> SensorSpec:
    """Look a sensor up by name (case-insensitive) or pass a ``SensorSpec`` through."""
    if isinstance(sensor, SensorSpec):
        return sensor
    key = str(sensor).strip().lower().replace("-", "").replace("_", "")
    aliases = {"hdl64e": "hdl64", "hdl32e": "hdl32", "vlp16puck": "vlp16", "kitti": "hdl64", "nuscenes": "hdl32"}
    key = aliases.get(key, key)
    if key not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    return SENSORS[key]
