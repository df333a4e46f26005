"""Ray sets for traversal benchmarks, as float32 (R,8) arrays: origin, direction, tmin, tmax.

* ``primary_rays``: one ray per pixel centre (jittered) of the scene's own camera, at a
  film resolution with about ``n`` pixels and the camera's aspect ratio, in scanline order
  (so 16 consecutive rays are 16 neighbouring pixels of one row, as Mitsuba renders them).
* ``diffuse_rays``: one bounce: the primary rays' hits (through Mitsuba, so both accels
  get the same rays), a cosine-sampled direction about the geometric normal turned
  towards the incoming ray (the scenes' BSDFs are two-sided), origin offset by Mitsuba's
  ``spawn_ray``. Primary misses give no bounce ray, so the set can be smaller than ``n``.
* ``random_rays``: ``n`` rays from random points on a sphere around the scene bounds
  aimed at random points of random triangles (uniform in index, then in area): the
  incoherent worst case of the issue.

All sets have ``tmin = 0`` and ``tmax = inf`` (Mitsuba rays have no tmin).
"""

from __future__ import annotations

import math

import numpy as np


def _pack(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    n = len(o)
    return np.concatenate([o, d, np.zeros((n, 1)), np.full((n, 1), np.inf)], 1).astype(np.float32)


def _mi_ray(rays: np.ndarray):
    """``rays`` as an evaluated ``mi.Ray3f`` whose arrays a kernel wrote, as a renderer's
    rays are: one upload, then one gather kernel. Arrays made from numpy buffers directly
    carry their buffers' alignment into every ``dr.freeze`` key, so each new draw could
    record the queries again, which a renderer's rays never do
    (docs/platform-findings.md)."""
    import drjit as dr
    import mitsuba as mi

    flat = mi.Float(np.ascontiguousarray(rays[:, :6]).ravel())
    i = dr.arange(mi.UInt32, len(rays)) * 6
    col = [dr.gather(mi.Float, flat, i + k) for k in range(6)]
    ray = mi.Ray3f(mi.Point3f(*col[:3]), mi.Vector3f(*col[3:]))
    dr.eval(ray)
    return ray


def primary_rays(scene, n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` camera rays in scanline order (see the module docstring)."""
    import drjit as dr
    import mitsuba as mi

    sensor = scene.sensors()[0]
    fw, fh = sensor.film().size()
    aspect = fw / fh
    h = max(1, round(math.sqrt(n / aspect)))
    w = max(1, round(n / h))
    rng = np.random.default_rng(seed)
    j = np.arange(w * h)
    px = ((j % w) + rng.uniform(size=w * h)) / w
    py = ((j // w) + rng.uniform(size=w * h)) / h
    ray, _ = sensor.sample_ray(
        mi.Float(0.0),
        mi.Float(0.5),
        mi.Point2f(mi.Float(px), mi.Float(py)),
        mi.Point2f(0.5, 0.5),
    )
    dr.eval(ray)
    o = np.stack([np.asarray(ray.o[k]) for k in range(3)], 1)
    d = np.stack([np.asarray(ray.d[k]) for k in range(3)], 1)
    return _pack(o, d)


def diffuse_rays(scene, primary: np.ndarray, seed: int = 1) -> np.ndarray:
    """One cosine-sampled bounce from every primary hit (see the module docstring)."""
    import drjit as dr
    import mitsuba as mi

    ray = _mi_ray(primary)
    si = scene.ray_intersect(ray)
    n = np.stack([np.asarray(si.n[k]) for k in range(3)], 1)
    valid = np.asarray(si.is_valid())
    rng = np.random.default_rng(seed)
    u1, u2 = rng.uniform(size=(2, len(primary)))
    r, phi = np.sqrt(u1), 2 * np.pi * u2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0, 1 - u1))], 1)
    # Face the normal towards the incoming ray (two-sided BSDFs), then build a frame.
    n = np.where((np.sum(n * primary[:, 3:6], 1) > 0)[:, None], -n, n)
    frame = mi.Frame3f(mi.Vector3f(*(mi.Float(n[:, k]) for k in range(3))))
    d = frame.to_world(mi.Vector3f(*(mi.Float(local[:, k]) for k in range(3))))
    bounce = si.spawn_ray(d)
    dr.eval(bounce)
    o = np.stack([np.asarray(bounce.o[k]) for k in range(3)], 1)
    dd = np.stack([np.asarray(bounce.d[k]) for k in range(3)], 1)
    keep = valid & np.isfinite(o).all(1) & np.isfinite(dd).all(1) & (np.abs(dd).max(1) > 0)
    return _pack(o[keep], dd[keep])


def random_rays(positions: np.ndarray, indices: np.ndarray, n: int, seed: int = 2) -> np.ndarray:
    """``n`` rays from outside the bounds aimed at random triangles."""
    rng = np.random.default_rng(seed)
    lo, hi = positions.min(0).astype(np.float64), positions.max(0).astype(np.float64)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    tri = positions[indices[rng.integers(0, len(indices), n)]].astype(np.float64)
    a, b = rng.uniform(size=(2, n, 1))
    fold = a + b > 1  # uniform point on the triangle (fold the square in half)
    a, b = np.where(fold, 1 - a, a), np.where(fold, 1 - b, b)
    target = tri[:, 0] + a * (tri[:, 1] - tri[:, 0]) + b * (tri[:, 2] - tri[:, 0])
    s = rng.normal(size=(n, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    o = centre + 1.5 * radius * s
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return _pack(o, d)


def ray_sets(scene, positions, indices, n: int, draw: int = 0) -> dict[str, np.ndarray]:
    """The three benchmark sets of one scene: ``primary``, ``diffuse``, ``random``;
    ``draw``: another draw of the same sets (new jitter, bounces and random rays)."""
    prim = primary_rays(scene, n, 3 * draw)
    return {
        "primary": prim,
        "diffuse": diffuse_rays(scene, prim, 3 * draw + 1),
        "random": random_rays(positions, indices, n, 3 * draw + 2),
    }


def ray_set_draws(scene, positions, indices, n: int, count: int) -> list[dict[str, np.ndarray]]:
    """``count`` draws of ``ray_sets`` (draw 0 first): the benchmarks' ``--fresh`` runs."""
    return [ray_sets(scene, positions, indices, n, j) for j in range(count)]
