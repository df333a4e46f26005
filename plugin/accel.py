"""Accelerators with ``mi.Scene``'s three ray queries, so integrators can switch by name.

* ``TrbvhAccel``: our BVH over the scene's merged mesh triangles, traversed by
  ``trbvh.drjit_kernels.traverse``; spheres, disks and cylinders (not meshes) are
  intersected by *their own* Mitsuba analytic routines (``Shape.ray_intersect_preliminary``
  / ``Shape.ray_test``, which never involve Embree), and the nearer hit wins. Using the
  shapes' own routines means ``prim_uv``/``prim_index`` follow exactly the conventions
  their ``compute_surface_interaction`` expects (e.g. the disk passes its local (x, y)
  in ``prim_uv``).
  ``PreliminaryIntersection3f`` in Mitsuba 3.9 also has a ``valid`` field that
  ``compute_surface_interaction`` relies on: it must be set, or every hit is dropped.
* ``MitsubaAccel``: forwards to the scene (Embree), for A/B comparisons.

Mitsuba 3 rays have no ``mint``; like Embree we use ``tmin = 0`` (``spawn_ray`` already
offsets origins) and ``maxt`` as the exclusive upper bound.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import drjit as dr  # safe: importing trbvh.plugin has already set up libLLVM
import mitsuba as mi
from trbvh.drjit_kernels import traverse
from trbvh.drjit_kernels.layout import Bvh
from trbvh.drjit_kernels.wide import WideBvh, collapse, quantisable, top_words_as

from .triangles import SceneTriangles, scene_triangles

# The traversal the benchmark (``trbvh bench-trace``, issue 4) found fastest: binary BVHs
# are collapsed to this width (0: trace the binary BVH), with 8-bit quantised nodes beside
# the float boxes, which the loops read (``traverse.OPTS["quantised"]``,
# docs/levers.md); the float boxes stay for the switch's other settings and for statistics.
DEFAULT_WIDTH = 4
DEFAULT_QUANTISED = True

Builder = Callable[[Any, Any], Bvh]


def default_builder(config: Any = None) -> Builder:
    """The project's TRBVH builder (``trbvh.drjit_kernels.build.build``)."""
    try:
        from trbvh.drjit_kernels.build import build
    except ImportError as e:  # the builder lives in another module of this project
        raise RuntimeError(f"the TRBVH builder is not available: {e}") from e
    if config is None:
        return build
    return lambda positions, indices: build(positions, indices, config)


def _as_mi(bvh: Bvh | WideBvh) -> Bvh | WideBvh:
    """The BVH with its arrays as the current variant's (AD) types: converted once here,
    not on every query inside the render loop."""
    if isinstance(bvh, WideBvh):
        u64 = dr.uint64_array_t(mi.Float)
        return dataclasses.replace(
            bvh,
            node_q=u64(bvh.node_q) if bvh.node_q is not None else None,
            child64=u64(bvh.child64),
            node_box=u64(bvh.node_box),
            node_child=mi.UInt32(bvh.node_child),
            tri=u64(bvh.tri),
            ref_tri=mi.UInt32(bvh.ref_tri),
            root=top_words_as(bvh.root, u64),
            level1=tuple((mi.UInt32(i), top_words_as(r, u64)) for i, r in bvh.level1),
        )
    return dataclasses.replace(
        bvh,
        node_bounds=mi.Float(bvh.node_bounds),
        node_child=mi.UInt32(bvh.node_child),
        leaf_first=mi.UInt32(bvh.leaf_first),
        leaf_count=mi.UInt32(bvh.leaf_count),
        ref_tri=mi.UInt32(bvh.ref_tri),
        ref_verts=mi.Float(bvh.ref_verts),
    )


class TrbvhAccel:
    """Ray queries on a Mitsuba scene through our BVH (see the module docstring).

    ``bvh`` (a prebuilt ``Bvh`` or ``WideBvh`` over ``scene_triangles(scene)``) or
    ``builder`` (a callable ``(positions, indices) -> Bvh``) override the default TRBVH
    builder, for tests. A binary BVH is collapsed to ``width`` children per node
    (``drjit_kernels.wide``; 0 keeps the binary tree) before tracing.
    """

    name = "trbvh"

    def __init__(
        self,
        scene: mi.Scene,
        config: Any = None,
        bvh: Bvh | WideBvh | None = None,
        builder: Builder | None = None,
        triangles: SceneTriangles | None = None,
        width: int = DEFAULT_WIDTH,
    ) -> None:
        self.scene = scene
        self.triangles = triangles if triangles is not None else scene_triangles(scene)
        t0 = time.perf_counter()
        if bvh is None and self.triangles.num_triangles:
            build = builder or default_builder(config)
            bvh = build(self.triangles.positions, self.triangles.indices)
            dr.eval(bvh.node_bounds, bvh.node_child, bvh.ref_verts)
            dr.sync_thread()
        if isinstance(bvh, Bvh) and width:
            bvh = collapse(bvh, width, quantised=DEFAULT_QUANTISED and quantisable(width))
        self.build_time_s = time.perf_counter() - t0
        self.bvh = _as_mi(bvh) if bvh is not None else None
        if isinstance(self.bvh, Bvh):
            traverse.max_depth(self.bvh)  # checked (and cached) now, not mid-render
        self._shape_of = mi.UInt32(self.triangles.shape_index)
        self._prim_of = mi.UInt32(self.triangles.prim_index)
        shapes = scene.shapes()
        self._analytic = [(a.index, shapes[a.index]) for a in self.triangles.analytic]
        self._shapes_dr = scene.shapes_dr()

    # -- queries -----------------------------------------------------------------------

    def _triangles_hit(self, ray: mi.Ray3f, active, counters: bool):
        if self.bvh is None:
            return None
        return traverse.intersect(
            self.bvh, ray.o, ray.d, mi.Float(0.0), ray.maxt, counters=counters, active=active
        )

    def ray_intersect_preliminary(
        self, ray: mi.Ray3f, active: mi.Bool | bool = True, coherent: Any = False
    ) -> mi.PreliminaryIntersection3f:
        """Closest hit as a ``PreliminaryIntersection3f`` (``coherent`` is ignored)."""
        pi, _ = self._preliminary(ray, mi.Bool(active), counters=False)
        return pi

    def _preliminary(self, ray: mi.Ray3f, active, counters: bool):
        pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(ray))
        t = dr.full(mi.Float, dr.inf, dr.width(ray))
        valid = dr.zeros(mi.Bool, dr.width(ray))
        shape_idx = dr.zeros(mi.UInt32, dr.width(ray))
        hit = self._triangles_hit(ray, active, counters)
        if hit is not None:
            valid = mi.Bool(hit.valid)
            t = dr.select(valid, mi.Float(hit.t), t)
            pi.prim_uv = mi.Point2f(hit.u, hit.v)
            shape_idx = dr.gather(mi.UInt32, self._shape_of, hit.prim, valid)
            pi.prim_index = dr.gather(mi.UInt32, self._prim_of, hit.prim, valid)
        for index, shape in self._analytic:
            # Only look for analytic hits nearer than the current closest one.
            sub = mi.Ray3f(ray, dr.minimum(ray.maxt, t))
            api = shape.ray_intersect_preliminary(sub, 0, active)
            closer = active & (api.t < t)
            t = dr.select(closer, api.t, t)
            pi.prim_uv = dr.select(closer, api.prim_uv, pi.prim_uv)
            pi.prim_index = dr.select(closer, api.prim_index, pi.prim_index)
            shape_idx = dr.select(closer, index, shape_idx)
            valid |= closer
        pi.t = dr.select(valid, t, dr.inf)
        pi.valid = valid  # Mitsuba 3.9 reads this flag, not just t < inf
        pi.shape_index = shape_idx
        pi.shape = dr.gather(mi.ShapePtr, self._shapes_dr, shape_idx, valid)
        return pi, hit

    def ray_intersect(
        self,
        ray: mi.Ray3f,
        ray_flags: mi.RayFlags | int = mi.RayFlags.All,
        active: mi.Bool | bool = True,
        coherent: Any = False,
    ) -> mi.SurfaceInteraction3f:
        """Closest hit as a full ``SurfaceInteraction3f`` (BSDF, emitter, uv, frames)."""
        active = mi.Bool(active)
        pi = self.ray_intersect_preliminary(ray, active)
        return pi.compute_surface_interaction(ray, ray_flags, active)

    def ray_test(self, ray: mi.Ray3f, active: mi.Bool | bool = True) -> mi.Bool:
        """Any hit in ``[0, ray.maxt)``."""
        active = mi.Bool(active)
        hit = dr.zeros(mi.Bool, dr.width(ray))
        if self.bvh is not None:
            hit = mi.Bool(
                traverse.occluded(self.bvh, ray.o, ray.d, mi.Float(0.0), ray.maxt, active=active)
            )
        for _, shape in self._analytic:
            hit |= shape.ray_test(ray, active & ~hit)
        return hit & active

    def primary_counters(self, ray: mi.Ray3f, active: mi.Bool | bool = True):
        """(nodes, tris) visited by closest-hit traversal of ``ray`` (UInt32 each)."""
        hit = self._triangles_hit(ray, mi.Bool(active), counters=True)
        if hit is None:
            zero = dr.zeros(mi.UInt32, dr.width(ray))
            return zero, zero
        return mi.UInt32(hit.nodes), mi.UInt32(hit.tris)


class MitsubaAccel:
    """Mitsuba's own (Embree) queries behind the same interface as ``TrbvhAccel``."""

    name = "mitsuba"
    build_time_s = 0.0  # Embree builds inside scene loading; not separable from Python

    def __init__(self, scene: mi.Scene, **_: Any) -> None:
        self.scene = scene

    def ray_intersect_preliminary(self, ray, active=True, coherent=False):
        return self.scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)

    def ray_intersect(self, ray, ray_flags=mi.RayFlags.All, active=True, coherent=False):
        return self.scene.ray_intersect(ray, ray_flags=ray_flags, coherent=coherent, active=active)

    def ray_test(self, ray, active=True):
        return self.scene.ray_test(ray, active=active)

    def primary_counters(self, ray, active=True):
        zero = dr.zeros(mi.UInt32, dr.width(ray))  # Embree exposes no statistics
        return zero, zero


ACCELS = {"trbvh": TrbvhAccel, "mitsuba": MitsubaAccel}


SPLITS = ("off", "on", "auto")


def check_split(split: str, name: str) -> str:
    """``split`` (the TRBVH build's pre-splitting, ``BuildConfig.split``) for accel
    ``name``; ValueError for an unknown value or a split asked of Mitsuba's accel."""
    if split not in SPLITS:
        raise ValueError(f"split must be 'off', 'on' or 'auto', not {split!r}")
    if split != "off" and name != "trbvh":
        raise ValueError(f"split={split!r} needs accel 'trbvh' (Embree builds its own BVH)")
    return split


def make_accel(
    scene: mi.Scene, name: str = "trbvh", split: str = "off", **kw: Any
) -> TrbvhAccel | MitsubaAccel:
    """Build the accel called ``name`` ('trbvh' or 'mitsuba') over ``scene``; ``split``:
    pre-splitting of the TRBVH build (see ``check_split``)."""
    if name not in ACCELS:
        raise ValueError(f"unknown accel {name!r}: choose one of {sorted(ACCELS)}")
    if check_split(split, name) != "off":
        from trbvh.drjit_kernels.build import BuildConfig

        kw["config"] = BuildConfig(split=split)
    return ACCELS[name](scene, **kw)
