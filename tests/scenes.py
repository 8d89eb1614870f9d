"""Small synthetic scenes for tests: surfaces sampled at random, two different samplings."""

from __future__ import annotations

import numpy as np


def sample_scene(rng: np.random.Generator, n_points: int = 60_000, extent: float = 40.0, scene_seed: int = 0) -> np.ndarray:
    """Random points on a fixed scene (ground, boxes, cylinders) in world coordinates.

    The scene depends on ``scene_seed`` only; the sampling on ``rng``.
    """
    srng = np.random.default_rng(scene_seed)
    boxes = []
    for _ in range(14):
        c = srng.uniform(-extent * 0.8, extent * 0.8, size=2)
        size = srng.uniform([2, 2, 2], [10, 8, 9])
        yaw = srng.uniform(0, np.pi)
        boxes.append((c, size, yaw))
    cylinders = [(srng.uniform(-extent * 0.8, extent * 0.8, size=2), srng.uniform(0.2, 0.6), srng.uniform(3, 8)) for _ in range(20)]
    # area-weighted allocation
    areas = [(2 * extent) ** 2]
    for _, s, _ in boxes:
        areas.append(2 * (s[0] + s[1]) * s[2] + s[0] * s[1])
    for _, r, h in cylinders:
        areas.append(2 * np.pi * r * h)
    areas = np.array(areas)
    counts = rng.multinomial(n_points, areas / areas.sum())
    parts = [np.column_stack([rng.uniform(-extent, extent, (counts[0], 2)), 0.05 * np.sin(rng.uniform(0, 1, counts[0]))])]
    for (c, s, yaw), n in zip(boxes, counts[1 : 1 + len(boxes)]):
        face = rng.uniform(0, 1, n)
        u, v = rng.uniform(-0.5, 0.5, (2, n))
        a = 2 * (s[0] + s[1]) * s[2] + s[0] * s[1]
        p = np.zeros((n, 3))
        w_top = s[0] * s[1] / a
        top = face < w_top
        p[top] = np.column_stack([u[top] * s[0], v[top] * s[1], np.full(top.sum(), s[2])])
        side = ~top
        k = rng.integers(0, 4, side.sum())
        x = np.where(k < 2, u[side] * s[0], np.where(k == 2, 0.5, -0.5) * s[0])
        y = np.where(k < 2, np.where(k == 0, 0.5, -0.5) * s[1], u[side] * s[1])
        p[side] = np.column_stack([x, y, (v[side] + 0.5) * s[2]])
        cy, sy = np.cos(yaw), np.sin(yaw)
        p[:, :2] = p[:, :2] @ np.array([[cy, sy], [-sy, cy]]) + c
        parts.append(p)
    for (c, r, h), n in zip(cylinders, counts[1 + len(boxes) :]):
        th = rng.uniform(0, 2 * np.pi, n)
        parts.append(np.column_stack([c[0] + r * np.cos(th), c[1] + r * np.sin(th), rng.uniform(0, h, n)]))
    return np.concatenate(parts)
