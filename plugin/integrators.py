"""Integrators that trace every ray through a selectable accel ('trbvh' or 'mitsuba').

Mitsuba's built-in integrators always call Embree, so using our BVH in a render means
re-implementing the integrator; these follow Mitsuba 3's ``path`` (``src/integrators/
path.cpp``) step by step, with the sampler consumed in the same order.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import drjit as dr
import mitsuba as mi

from .accel import MitsubaAccel, TrbvhAccel, check_split, make_accel

_CACHE: OrderedDict[tuple[int, str], tuple[Any, Any]] = OrderedDict()
_CACHE_SIZE = 4


def get_accel(scene: mi.Scene, name: str, split: str = "off") -> TrbvhAccel | MitsubaAccel:
    """The accel ``name`` for ``scene``, built once and reused by every render pass;
    ``split``: the TRBVH builder's pre-splitting (``BuildConfig.split``).

    Keyed by ``id(scene)``; ``mi.Scene`` takes no weak references, so the cache holds the
    scene itself (which also keeps the id from being reused) and only the last few.
    """
    key = (id(scene), name, split)
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key][1]
    accel = make_accel(scene, name, split)
    _CACHE[key] = (scene, accel)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return accel


def set_accel(scene: mi.Scene, accel: TrbvhAccel | MitsubaAccel, split: str = "off") -> None:
    """Use a prebuilt ``accel`` for ``scene`` (e.g. to time the build separately)."""
    _CACHE[(id(scene), accel.name, split)] = (scene, accel)


def _mis_weight(pdf_a, pdf_b):
    """Power heuristic, 0 where undefined (as in path.cpp)."""
    a2, b2 = dr.square(pdf_a), dr.square(pdf_b)
    w = a2 / (a2 + b2)
    return dr.select(dr.isfinite(w), w, 0.0)


def _accel_name(props: mi.Properties) -> str:
    name = props.get("accel", "trbvh")
    if name not in ("trbvh", "mitsuba"):
        raise ValueError(f"accel must be 'trbvh' or 'mitsuba', not {name!r}")
    return name


def _split(props: mi.Properties, accel: str) -> str:
    return check_split(props.get("split", "off"), accel)  # checked when the scene loads


class TrbvhPathIntegrator(mi.SamplingIntegrator):
    r"""Path tracer (``trbvh_path``): Mitsuba's ``path`` with a selectable accel.

    .. pluginparameters::

     * - accel
       - |string|
       - Which ray queries to use: ``'trbvh'`` (our BVH, default) or ``'mitsuba'``
         (the scene's own Embree queries), so renders can be compared with all else equal.
     * - split
       - |string|
       - Triangle pre-splitting of the TRBVH build: ``'off'`` (default), ``'on'`` or
         ``'auto'`` (``BuildConfig.split``). Splitting lowers the work of incoherent rays on
         most scenes of the corpus while it raises that of camera rays on half of them
         (README, ``trbvh bench-split``).
     * - max_depth
       - |int|
       - Longest path depth (-1: unbounded; 1: only directly visible emission). Default -1,
         as in ``path``.
     * - rr_depth
       - |int|
       - Depth from which Russian roulette starts. Default 5.
     * - hide_emitters
       - |bool|
       - Hide a directly visible *environment* emitter (rays that miss get alpha 0), as
         in Mitsuba's Python integrators. Default false.

    Estimator: unidirectional path tracing; at each vertex with a smooth BSDF one
    emitter sample (next event estimation) and one BSDF sample, combined by multiple
    importance sampling with the power heuristic; emission found by BSDF sampling is
    weighted against the emitter-sampling density of the previous vertex. The shadow
    ray of the emitter sample is traced with the accel's ``ray_test`` (we ask
    ``scene.sample_emitter_direction`` not to test visibility, since that would call
    Embree). Sampler dimensions are drawn in ``path``'s order (emitter 2D, BSDF 1D+2D,
    roulette 1D), so with ``accel='mitsuba'`` the estimate equals ``path``'s in
    distribution, and with ``accel='trbvh'`` it equals ``accel='mitsuba'`` pixel by pixel
    up to float noise in the hit points, at the same seed.
    """

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.accel_name = _accel_name(props)
        self.split = _split(props, self.accel_name)
        max_depth = int(props.get("max_depth", -1))
        if max_depth < -1:
            raise ValueError("max_depth must be -1 (unbounded) or >= 0")
        self.max_depth = 0xFFFFFFFF if max_depth == -1 else max_depth
        self.rr_depth = int(props.get("rr_depth", 5))
        if self.rr_depth <= 0:
            raise ValueError("rr_depth must be > 0")
        self.hide_emitters = bool(props.get("hide_emitters", False))

    def sample(self, scene, sampler, ray, medium=None, active=True):
        accel = get_accel(scene, self.accel_name, self.split)
        if self.max_depth == 0:
            return mi.Spectrum(0.0), mi.Bool(False), []
        state = (
            sampler,
            mi.Ray3f(ray),
            mi.Spectrum(1.0),  # throughput
            mi.Spectrum(0.0),  # result
            mi.Float(1.0),  # eta
            mi.UInt32(0),  # depth
            mi.Bool(not self.hide_emitters and scene.environment() is not None),  # valid_ray
            dr.zeros(mi.Interaction3f),  # prev_si
            mi.Float(1.0),  # prev_bsdf_pdf
            mi.Bool(True),  # prev_bsdf_delta
            mi.Bool(active),
        )
        out = dr.while_loop(
            state,
            lambda *s: s[-1],
            lambda *s: self._bounce(scene, accel, *s),
            labels=(
                "sampler ray throughput result eta depth valid_ray prev_si "
                "prev_bsdf_pdf prev_bsdf_delta active"
            ).split(),
            label="trbvh_path",
        )
        result, valid_ray = out[3], out[6]
        return dr.select(valid_ray, result, 0.0), valid_ray, []

    def _bounce(self, scene, accel, sampler, ray, beta, result, eta, depth, valid_ray,
                prev_si, prev_pdf, prev_delta, active):  # fmt: skip
        si = accel.ray_intersect(ray, mi.RayFlags.All, active)

        # Direct emission, MIS-weighted against emitter sampling at the previous vertex.
        ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
        em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_delta)
        emit = prev_pdf > 0.0
        if self.hide_emitters:
            emit &= ~((depth == 0) & ~si.is_valid())
        le = ds.emitter.eval(si, emit) * _mis_weight(prev_pdf, em_pdf)
        result = dr.fma(beta, le, result)

        active_next = (depth + 1 < self.max_depth) & si.is_valid()
        bsdf = si.bsdf(ray)

        # Emitter sampling; the visibility test goes through our accel.
        ctx = mi.BSDFContext()
        active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, active_em)
        active_em &= ds.pdf != 0.0
        shadow = si.spawn_ray_to(ds.p)
        blocked = accel.ray_test(shadow, active_em & dr.any(em_weight != 0.0))
        em_weight = dr.select(blocked, 0.0, em_weight)
        wo = si.to_local(ds.d)

        # BSDF evaluation (for the emitter sample) and sampling (for the next ray).
        s1, s2 = sampler.next_1d(), sampler.next_2d()
        bsdf_val, bsdf_pdf, bs, bsdf_weight = bsdf.eval_pdf_sample(ctx, si, wo, s1, s2)
        bsdf_val = si.to_world_mueller(bsdf_val, -wo, si.wi)
        mis_em = dr.select(ds.delta, 1.0, _mis_weight(ds.pdf, bsdf_pdf))
        result = dr.select(active_em, dr.fma(beta, bsdf_val * em_weight * mis_em, result), result)

        bsdf_weight = si.to_world_mueller(bsdf_weight, -bs.wo, si.wi)
        ray = si.spawn_ray(si.to_world(bs.wo))
        beta *= bsdf_weight
        eta *= bs.eta
        valid_ray |= active & si.is_valid() & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
        prev_si = mi.Interaction3f(si)
        prev_pdf = bs.pdf
        prev_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)

        # Russian roulette (path.cpp: after depth += 1, from rr_depth on).
        depth = dr.select(si.is_valid(), depth + 1, depth)
        beta_max = dr.max(mi.unpolarized_spectrum(beta))
        rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
        rr_active = depth >= self.rr_depth
        rr_continue = sampler.next_1d() < rr_prob
        beta = dr.select(rr_active, beta * dr.rcp(rr_prob), beta)
        active = active_next & (~rr_active | rr_continue) & (beta_max != 0.0)
        return (sampler, ray, beta, result, eta, depth, valid_ray, prev_si, prev_pdf,
                prev_delta, active)  # fmt: skip

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return (
            f"TrbvhPathIntegrator[accel={self.accel_name!r}, split={self.split!r}, "
            f"max_depth={self.max_depth}, "
            f"rr_depth={self.rr_depth}, hide_emitters={self.hide_emitters}]"
        )


class TrbvhStatsIntegrator(mi.SamplingIntegrator):
    r"""Traversal statistics of primary rays (``trbvh_stats``).

    .. pluginparameters::

     * - accel
       - |string|
       - ``'trbvh'`` (default). With ``'mitsuba'`` the image is black: Embree exposes
         no statistics.
     * - split
       - |string|
       - Pre-splitting of the TRBVH build, as in ``trbvh_path``. Default ``'off'``.

    Output channels, per pixel, averaged over its samples (use a ``box`` reconstruction
    filter to keep pixels separate): R = internal BVH nodes visited (box-pair tests),
    G = ray/triangle tests, B = 0. Analytic shapes are not counted.
    """

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.accel_name = _accel_name(props)
        self.split = _split(props, self.accel_name)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        accel = get_accel(scene, self.accel_name, self.split)
        nodes, tris = accel.primary_counters(mi.Ray3f(ray), active)
        value = mi.Color3f(mi.Float(nodes), mi.Float(tris), 0.0)
        return mi.Spectrum(value), mi.Bool(active), []

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return f"TrbvhStatsIntegrator[accel={self.accel_name!r}, split={self.split!r}]"


def register() -> None:
    """Register ``trbvh_path`` and ``trbvh_stats`` with Mitsuba (needs a variant)."""
    mi.register_integrator("trbvh_path", lambda props: TrbvhPathIntegrator(props))
    mi.register_integrator("trbvh_stats", lambda props: TrbvhStatsIntegrator(props))
