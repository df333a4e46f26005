"""Triangle pre-splitting (Karras & Aila 2013, section 5) as Dr.Jit kernels.

Before the Morton codes are computed, triangles whose boxes are poor proxies for them
are split into several *references*: boxes that each bound one part of the triangle and
all carry the original triangle id. The stage has three steps, all on the backend of the
inputs (``drjit.llvm`` or ``drjit.cuda``):

1. **Priority** of every triangle (paper, eq. in section 5)::

       p_t = (X^i * (A_aabb - A_ideal))^Y,  X = 2, Y = 1/3

   ``A_aabb`` is the surface area ``2 (dx dy + dy dz + dz dx)`` of the triangle's box;
   ``A_ideal`` the total box area reached in the limit of infinitely many splits, which
   is the L1 norm of the cross product of two edge vectors (``|cx| + |cy| + |cz|``: the
   infinitely thin slabs have top/bottom faces of twice the triangle's projected areas,
   and ``|c_z| = 2 A_xy``). ``i`` is the importance of the most important spatial-median
   plane of the Morton grid that the box crosses: the paper's planes are
   ``x = j * 2^i`` (``i, j`` integers, ``j`` odd) in the grid normalised to [0, 1], so
   the root median (x = 1/2) has ``i = -1`` and a plane of level ``l`` has ``i = -l``.
   A box that crosses no plane, and a zero-area triangle (never hit by a ray), get
   ``p_t = 0``.
2. **Budget.** ``s_max = floor(beta * F)`` splits in all; triangle ``t`` gets
   ``s_t = floor(D * p_t)`` with ``D`` the largest value with ``sum s_t <= s_max``, found
   by bracketing between ``D_min = s_max / sum p`` (where ``sum floor(D p) <= s_max``
   always holds) and ``D_max = (s_max + m) / sum p`` (where ``sum floor(D p) >= s_max``
   since each floor loses less than 1; ``m`` = triangles with ``p_t > 0``), as in the
   paper; each round shrinks the bracket around an interpolated probe (see
   ``_splits``: midpoint bisection ends ~9% short of ``s_max`` on a random soup).
3. **Recursive splitting.** A piece with ``n > 0`` splits left is cut at the most
   important plane its current box crosses; the two pieces are the exact boxes of the
   triangle clipped to the two halves of the box (``box(T ∩ B ∩ H)``, not halves of the
   box), and the ``n - 1`` remaining splits are shared between them in proportion to the
   longest extents of their boxes (paper). The recursion runs as a work list: each
   iteration splits every pending piece once; pieces with splits left form the next
   list; finished pieces are compacted out with ``dr.compress``. A piece whose box
   crosses no plane stays whole and its remaining splits are dropped, so the output has
   at most ``F + s_max`` references.

**Morton grid.** ``grid_lo``/``grid_hi`` is the box whose spatial-median planes are used;
we assume it bounds every triangle box (pass the bounds of the triangle boxes of the
scene). The builder itself quantises the centroids in the centroid bounds, which lie
inside that box: the planes here are those of the scene box, the paper's choice. Each
axis has ``BITS_PER_AXIS`` (20) levels, fewer where the grid spacing would fall below
8 float32 ulps of the coordinates (a tiny scene far from the origin), so that every plane
is a distinct float32 and the quantisation below is exact. A zero-extent axis has no
planes.

**Precision.** Quantisation, areas, priorities and clipping run in float64 (coordinates
of 1e-30 or 1e30 would under/overflow areas in float32); the clipped boxes are rounded
outward to float32 and clamped to the parent box, so a piece box never leaves the
triangle's box and never loses a point of the triangle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import numpy as np

from .backend import fmax, fmin, frozen, module_of, scatter_group
from .morton import BITS_PER_AXIS

# Upper bound on splits of one triangle. Not in the paper: with the paper's priority a few
# huge triangles take most of the budget (extreme-plane: up to 13,995 pieces each) and the
# pre-split tree traverses worse. Measured with `trbvh bench-split ../shared/scenes` (nodes +
# triangles per primary ray, on vs off), the cap changes extreme-plane +105% -> +3%,
# spaceship +54% -> +10%, museum +27% -> -4%, kitchen +13% -> -1%, and keeps the gains on
# conference (-23%), staircase (-25%), sponza (-21%), sportscar (-19%). Where few triangles
# qualify the capped sum stays below s_max even at D_max (measured: extreme-plane 3,223 of
# 124,622 splits, teapot-in-stadium 3,616 of 23,002; s_sum in the stats); the D search is
# unchanged and the rest of the budget is not spent.
MAX_SPLITS_PER_TRIANGLE = 4

# split='auto' leaves splitting off below this without a second build (above it,
# build.py compares the SAH of the trees without and with splitting). Measured (scene
# triangle-box bounds as the grid): conference 0.21, extreme-plane 0.32,
# teapot-in-stadium 0.16 (on) against bunny 0.039, armadillo 0.018, lost-empire 0.034
# (off). Over the rest of ../shared/scenes the lowest value is sibenik's 0.11 (all the
# architectural scenes lie in 0.11 .. 0.30); 0.07 sits near the geometric middle of the
# gap between the scanned meshes (<= 0.039) and the rest (>= 0.11).
AUTO_THRESHOLD = 0.07


@dataclass
class SplitResult:
    """The references after splitting (unsplit triangles first, in triangle order)."""

    lo: list  # 3 x Float, per reference box min
    hi: list  # 3 x Float, per reference box max
    tri: Any  # UInt32, original triangle id of each reference
    added: int  # references added (= len(tri) - F)
    stats: dict = field(default_factory=dict)


@dataclass
class _Grid:
    """Per-axis Morton grid constants (passed to kernels as opaque values)."""

    lo: tuple
    ext: tuple
    levels: tuple  # planes levels 1..levels[k] on axis k; 0 = no planes

    def consts(self, m: Any) -> tuple:
        """Per axis, the kernel constants of ``_axis_plane`` as opaque JIT values (None
        for an axis without planes): kernel inputs rather than literals, so one set of
        kernels (and one ``dr.freeze`` recording) serves every scene."""
        out = []
        for g0, ext, levels in zip(self.lo, self.ext, self.levels, strict=True):
            if levels == 0:
                out.append(None)
                continue
            out.append(
                (
                    dr.opaque(m.Int32, 1 << levels),
                    dr.opaque(m.Float64, ext / (1 << levels)),
                    dr.opaque(m.Float64, (1 << levels) / ext),
                    dr.opaque(m.Float64, g0),
                    dr.opaque(m.Float64, float((1 << levels) - 1)),
                    dr.opaque(m.UInt32, levels),
                )
            )
        return tuple(out)


def _grid(grid_lo: Any, grid_hi: Any) -> _Grid:
    lo, ext, levels = [], [], []
    for k in range(3):
        a, b = float(grid_lo[k]), float(grid_hi[k])
        e = b - a
        lv = 0
        if e > 0 and math.isfinite(e):
            # Spacing >= 8 float32 ulps of the largest coordinate: planes stay distinct
            # float32 values, so the +-1 corrections in _axis_plane are enough.
            ulp = float(np.spacing(np.float32(max(abs(a), abs(b)))))
            lv = max(0, min(BITS_PER_AXIS, math.floor(math.log2(e / (8.0 * ulp)))))
        lo.append(a)
        ext.append(e)
        levels.append(lv)
    return _Grid(tuple(lo), tuple(ext), tuple(levels))


def _axis_plane(m: Any, lo: Any, hi: Any, consts: tuple) -> tuple:
    """Most important grid plane of one axis strictly inside (lo, hi).

    Plane ``g`` (integer, 1 <= g < 2^levels) sits at float32(g0 + g * ext / 2^levels).
    With ``a`` = last plane <= lo and ``c`` = last plane < hi, the crossed planes are
    ``a < g <= c``; the most important one (fewest levels, i.e. most trailing zeros) is
    ``c`` with the bits below the highest differing bit of ``a`` and ``c`` cleared, and
    its level is ``levels - that bit`` (the highest differing bit of the quantised min
    and max, as the radix tree splits them).
    ``consts``: the axis's entry of ``_Grid.consts``. Returns (valid Bool, level UInt32,
    position Float).
    """
    n, step, inv, g0, top, levels = consts

    def plane(g: Any) -> Any:
        return m.Float(g0 + m.Float64(g) * step)

    def quant(x: Any) -> Any:
        q = dr.floor((m.Float64(x) - g0) * inv)
        return m.Int32(dr.clip(q, 0.0, top))

    # Float64 floor is within one cell of the float32 planes; fix the rounding cases
    # (x exactly on a plane, a plane that rounds to the other side of x).
    a = quant(lo)
    a = dr.select((a + 1 <= n - 1) & (plane(a + 1) <= lo), a + 1, a)
    a = dr.select((a > 0) & (plane(a) > lo), a - 1, a)
    c = quant(hi)
    c = dr.select((c > 0) & (plane(c) >= hi), c - 1, c)
    c = dr.select((c + 1 <= n - 1) & (plane(c + 1) < hi), c + 1, c)
    ok = c > a
    diff = m.UInt32(a ^ c)
    bit = dr.select(ok, 31 - dr.lzcnt(diff), 0)
    g = (m.UInt32(c) >> bit) << bit
    pos = plane(g)
    ok &= (lo < pos) & (pos < hi)
    return ok, levels - bit, pos


def _best_plane(m: Any, lo: list, hi: list, grid: _Grid | tuple) -> tuple:
    """Most important crossed plane over the three axes: (valid, axis, level, pos);
    ``grid``: a ``_Grid`` or its ``consts``.

    Ties between axes go to x, then y, then z: the Morton code interleaves x above y
    above z, so at equal level the radix tree meets the x plane first.
    """
    consts = grid.consts(m) if isinstance(grid, _Grid) else grid
    n = dr.width(lo[0])
    valid = dr.full(m.Bool, False, n)
    axis = dr.zeros(m.UInt32, n)
    level = dr.full(m.UInt32, 0xFFFFFFFF, n)
    pos = dr.zeros(m.Float, n)
    for k in range(3):
        if consts[k] is None:
            continue
        ok, lv, p = _axis_plane(m, lo[k], hi[k], consts[k])
        better = ok & (lv < level)
        valid |= better
        axis = dr.select(better, k, axis)
        level = dr.select(better, lv, level)
        pos = dr.select(better, p, pos)
    return valid, axis, level, pos


def _vertices(m: Any, pos: Any, idx: Any, tri: Any) -> list:
    """The 3 vertices (each 3 Float) of triangles ``tri``."""
    out = []
    for v in range(3):
        vi = dr.gather(m.UInt32, idx, 3 * tri + v)
        out.append([dr.gather(m.Float, pos, 3 * vi + k) for k in range(3)])
    return out


@dataclass
class Excess:
    """Per triangle, float64: ``excess`` = X^i (A_aabb - A_ideal) (0 where not
    splittable), ``a_aabb``, ``ok`` = splittable (the box crosses a grid plane, the
    triangle has area); ``x`` = the X it was computed with. Computed once per build and
    shared by ``split_statistic`` and ``presplit`` (``weighted_excess``)."""

    excess: Any
    a_aabb: Any
    ok: Any
    x: float


def weighted_excess(
    pos: Any, idx: Any, lo: list, hi: list, grid_lo: Any, grid_hi: Any, x: float = 2.0
) -> Excess:
    """``Excess`` of triangles ``pos``/``idx`` with boxes ``lo``/``hi`` in the Morton grid
    of ``grid_lo``/``grid_hi``, evaluated."""
    m = module_of(lo[0])
    out = Excess(*_weighted_excess(m, pos, idx, lo, hi, _grid(grid_lo, grid_hi), x), x)
    dr.eval(out.excess, out.a_aabb, out.ok)
    return out


def _weighted_excess(m: Any, pos: Any, idx: Any, lo: list, hi: list, grid: _Grid, x: float):
    """Per triangle: (X^i (A_aabb - A_ideal), A_aabb, splittable) in float64.

    ``splittable``: the box crosses a grid plane and the triangle has non-zero area.
    """
    nf = dr.width(lo[0])
    v = _vertices(m, pos, idx, dr.arange(m.UInt32, nf))
    p0 = [m.Float64(c) for c in v[0]]
    e1 = [m.Float64(v[1][k]) - p0[k] for k in range(3)]
    e2 = [m.Float64(v[2][k]) - p0[k] for k in range(3)]
    cr = [
        e1[1] * e2[2] - e1[2] * e2[1],
        e1[2] * e2[0] - e1[0] * e2[2],
        e1[0] * e2[1] - e1[1] * e2[0],
    ]
    a_ideal = dr.abs(cr[0]) + dr.abs(cr[1]) + dr.abs(cr[2])
    d = [m.Float64(hi[k]) - m.Float64(lo[k]) for k in range(3)]
    a_aabb = 2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])
    valid, _, level, _ = _best_plane(m, lo, hi, grid)
    ok = valid & (a_ideal > 0)
    # X^i with i = -level: weight 1/2 for the root median plane, halving per level.
    w = dr.exp2(-m.Float64(level) * math.log2(x))
    excess = dr.select(ok, w * fmax(a_aabb - a_ideal, 0.0), 0.0)
    return excess, a_aabb, ok


def split_statistic(
    pos: Any,
    idx: Any,
    lo: list,
    hi: list,
    grid_lo: Any,
    grid_hi: Any,
    excess: Excess | None = None,
) -> float:
    """Cheap per-scene statistic for ``split='auto'``.

    ``S = sum_t 2^i_t (A_aabb,t - A_ideal,t) / sum_t A_aabb,t``: the share of the total
    triangle-box area that is empty space *and* sits on important planes (``i_t`` as in
    the priority, so a box on the root median plane counts 1/2, one level down 1/4,
    ...). ``A_aabb - A_ideal`` is at least ``A_aabb / 2`` for every triangle (a triangle
    covers at most half of each projected box face), so the statistic is driven by the
    importance weights: a mesh of many small, similar triangles crosses only deep
    planes and gives ``S ~ (size / scene) * log``, tiny; a scene with a few large
    triangles spanning it (floors, walls, a stadium around a teapot) gives ``S`` of order
    0.1. One pass over the triangles, no tree needed.
    """
    if excess is None or excess.x != 2.0:
        excess = weighted_excess(pos, idx, lo, hi, grid_lo, grid_hi, 2.0)
    total = float(dr.sum(excess.a_aabb)[0])
    return float(dr.sum(excess.excess)[0]) / total if total > 0 else 0.0


def _splits(
    m: Any, p: Any, s_max: int, rounds: int, cap: int = MAX_SPLITS_PER_TRIANGLE
) -> tuple[Any, float, int, int]:
    """s_t = min(floor(D p_t), cap) with the largest D found under sum s_t <= s_max.

    Returns (s, D, sum s, rounds run). The bracket [D_min, D_max] is the paper's; each
    round probes one D and keeps the half-bracket that still contains the answer, as
    bisection does, but the probe is the linear interpolation of the counts at the
    bracket ends (sum floor(D p) is nearly linear in D once many triangles qualify),
    kept inside the middle 90% of the bracket so a bad guess still shrinks it. Plain
    midpoint bisection stops ~1/64 of the bracket, up to m/64 splits, short of s_max
    after 6 rounds (~9% on a random soup); the interpolated probe lands within ~1%.
    """
    nf = dr.width(p)
    zero = dr.zeros(m.UInt32, nf)
    total_p = float(dr.sum(p)[0])
    n_pos = int(dr.count(p > 0)[0])
    if s_max <= 0 or total_p <= 0 or n_pos == 0:
        return zero, 0.0, 0, 0

    def count(d: float) -> tuple[Any, int]:
        d_ = dr.opaque(type(p), d)  # opaque: a literal D would compile a kernel per probe
        s = m.UInt32(dr.minimum(dr.floor(d_ * p), float(cap)))
        return s, int(dr.sum(m.Float64(s))[0])

    d_lo, d_hi = s_max / total_p, (s_max + n_pos) / total_p
    (_, c_lo), (_, c_hi) = count(d_lo), count(d_hi)
    # D_min is within the budget in exact arithmetic; shrink it on float round-off.
    while c_lo > s_max:
        d_lo *= 0.999
        _, c_lo = count(d_lo)
    run = 0
    for _ in range(rounds):
        if c_lo == s_max or c_hi <= c_lo:
            break
        t = (s_max - c_lo + 0.5) / (c_hi - c_lo)
        t = min(max(t, 0.05), 0.95)
        mid = d_lo + t * (d_hi - d_lo)
        _, c = count(mid)
        run += 1
        if c <= s_max:
            d_lo, c_lo = mid, c
        else:
            d_hi, c_hi = mid, c
    s, c = count(d_lo)
    return s, d_lo, c, run


def clip_box(m: Any, v: list, blo: list, bhi: list) -> tuple[list, list]:
    """Exact box of triangle ``v`` (3 vertices of 3 Float) intersected with [blo, bhi].

    T ∩ B is a convex polygon whose vertices are (a) vertices of T inside B, (b) edges
    of T crossing faces of B, (c) edges of B crossing T; we test all 3 + 18 + 12
    candidates in float64 with inclusive tolerances (a spurious candidate only enlarges
    the box, and the clamp to B bounds that), round the result outward to float32 and
    clamp it to B. An empty intersection gives lo = +inf > hi = -inf.
    """
    f64 = m.Float64
    V = [[f64(v[a][k]) for k in range(3)] for a in range(3)]
    L = [f64(blo[k]) for k in range(3)]
    H = [f64(bhi[k]) for k in range(3)]
    tol = [1e-12 * (dr.abs(L[k]) + dr.abs(H[k]) + (H[k] - L[k])) + 1e-300 for k in range(3)]
    acc_lo = [f64(dr.inf) for _ in range(3)]
    acc_hi = [f64(-dr.inf) for _ in range(3)]

    def inside(p: list, skip: int) -> Any:
        ok = None
        for k in range(3):
            if k == skip:
                continue
            t = (p[k] >= L[k] - tol[k]) & (p[k] <= H[k] + tol[k])
            ok = t if ok is None else ok & t
        return ok

    def add(p: list, ok: Any) -> None:
        for k in range(3):
            acc_lo[k] = dr.select(ok, fmin(acc_lo[k], p[k]), acc_lo[k])
            acc_hi[k] = dr.select(ok, fmax(acc_hi[k], p[k]), acc_hi[k])

    # (a) vertices of T inside B.
    for a in range(3):
        add(V[a], inside(V[a], -1))
    # (b) edges of T against the 6 face planes of B.
    for a, b in ((0, 1), (1, 2), (2, 0)):
        d = [V[b][k] - V[a][k] for k in range(3)]
        for k in range(3):
            for face in (L[k], H[k]):
                t = (face - V[a][k]) / d[k]
                ok = (d[k] != 0) & (t >= -1e-12) & (t <= 1.0 + 1e-12)
                p = [face if j == k else V[a][j] + t * d[j] for j in range(3)]
                add(p, ok & inside(p, k))
    # (c) the 12 edges of B against the plane of T, kept where inside T (barycentric
    # coordinates, dot(n, (b - a) x (p - a)) / |n|^2, all >= -tolerance).
    e1 = [V[1][k] - V[0][k] for k in range(3)]
    e2 = [V[2][k] - V[0][k] for k in range(3)]
    n = [
        e1[1] * e2[2] - e1[2] * e2[1],
        e1[2] * e2[0] - e1[0] * e2[2],
        e1[0] * e2[1] - e1[1] * e2[0],
    ]
    nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    for k in range(3):
        k1, k2 = (k + 1) % 3, (k + 2) % 3
        for u in (L[k1], H[k1]):
            for w in (L[k2], H[k2]):
                pk = V[0][k] - (n[k1] * (u - V[0][k1]) + n[k2] * (w - V[0][k2])) / n[k]
                p = [None, None, None]
                p[k], p[k1], p[k2] = pk, u, w
                ok = (n[k] != 0) & (pk >= L[k] - tol[k]) & (pk <= H[k] + tol[k])
                for a, b in ((0, 1), (1, 2), (2, 0)):
                    eb = [V[b][j] - V[a][j] for j in range(3)]
                    ep = [p[j] - V[a][j] for j in range(3)]
                    c = [
                        eb[1] * ep[2] - eb[2] * ep[1],
                        eb[2] * ep[0] - eb[0] * ep[2],
                        eb[0] * ep[1] - eb[1] * ep[0],
                    ]
                    ok &= n[0] * c[0] + n[1] * c[1] + n[2] * c[2] >= -1e-9 * nn
                add(p, ok)

    # Outward rounding: float32 nearest, then one step out where it rounded inward. The
    # step is at least the smallest normal float: a denormal one (1e-38 was) is flushed to
    # zero by Dr.Jit's worker threads, so a box edge at ~0 stayed inward.
    out_lo, out_hi = [], []
    for k in range(3):
        lo32 = m.Float(acc_lo[k])
        hi32 = m.Float(acc_hi[k])
        lo32 = dr.select(
            f64(lo32) > acc_lo[k], lo32 - fmax(dr.abs(lo32) * 2.0**-23, 2.0**-126), lo32
        )
        hi32 = dr.select(
            f64(hi32) < acc_hi[k], hi32 + fmax(dr.abs(hi32) * 2.0**-23, 2.0**-126), hi32
        )
        out_lo.append(fmax(lo32, blo[k]))
        out_hi.append(fmin(hi32, bhi[k]))
    return out_lo, out_hi


def _longest(lo: list, hi: list) -> Any:
    return fmax(fmax(hi[0] - lo[0], hi[1] - lo[1]), hi[2] - lo[2])


def _split_step(
    wlo: list, whi: list, wn: Any, wtri: Any, pos: Any, idx: Any, consts: tuple
) -> tuple:
    """One split of every pending piece (boxes ``wlo``/``whi``, ``wn`` splits left, of
    triangle ``wtri`` of ``pos``/``idx``) at its most important crossed plane: per piece
    ``ok`` (both halves non-empty), the clipped boxes of the low and high half and the
    splits left to each (the ``wn - 1`` remaining shared by the halves' longest extents, paper). A
    piece whose box crosses no plane, or touches it only by round-off, is not ``ok``."""
    m = module_of(wn)
    valid, axis, _, cpos = _best_plane(m, wlo, whi, consts)
    v = _vertices(m, pos, idx, wtri)
    halves = []
    for high in (False, True):
        on = [axis == k for k in range(3)]
        blo = [dr.select(on[k], cpos, wlo[k]) if high else wlo[k] for k in range(3)]
        bhi = [whi[k] if high else dr.select(on[k], cpos, whi[k]) for k in range(3)]
        clo, chi = clip_box(m, v, blo, bhi)
        nonempty = (clo[0] <= chi[0]) & (clo[1] <= chi[1]) & (clo[2] <= chi[2])
        halves.append((clo, chi, nonempty, _longest(clo, chi)))
    (lo_l, hi_l, ne_l, e_l), (lo_h, hi_h, ne_h, e_h) = halves
    ok = valid & ne_l & ne_h
    rest = wn - 1
    share = dr.select(e_l + e_h > 0, e_l / (e_l + e_h), 0.5)
    n_l = m.UInt32(dr.clip(dr.floor(m.Float(rest) * share + 0.5), 0.0, m.Float(rest)))
    n_l = dr.minimum(n_l, rest)
    out = (ok, lo_l, hi_l, lo_h, hi_h, n_l, rest - n_l)
    dr.eval(out)
    return out


def _interleave(low: Any, high: Any) -> Any:
    """``[low[0], high[0], low[1], high[1], ...]``."""
    c = dr.arange(module_of(low).UInt32, 2 * dr.width(low))
    t = type(low)
    return dr.select((c & 1) == 1, dr.gather(t, high, c >> 1), dr.gather(t, low, c >> 1))


# Frozen: the clipping kernel is ~3,000 operations, and tracing it again in Python at
# every work-list iteration took about a third of the split stage (conference).
_split_step_frozen = frozen(_split_step)


def presplit(
    pos: Any,
    idx: Any,
    lo: list,
    hi: list,
    grid_lo: Any,
    grid_hi: Any,
    beta: float = 0.3,
    x: float = 2.0,
    y: float = 1.0 / 3.0,
    bisection_rounds: int = 6,
    max_splits: int = MAX_SPLITS_PER_TRIANGLE,
    excess: Excess | None = None,
    freeze: bool = True,
) -> SplitResult:
    """Split triangles within a budget of ``beta * F`` extra references (module doc),
    at most ``max_splits`` per triangle; ``excess``: the triangles' ``weighted_excess``
    if already computed (with this ``x``); ``freeze``: replay the split step with
    ``dr.freeze``.

    ``pos``: flat Float (3V); ``idx``: flat UInt32 (3F); ``lo``/``hi``: 3 Float arrays,
    the triangle boxes; ``grid_lo``/``grid_hi``: the Morton grid box (scene bounds).
    """
    m = module_of(lo[0])
    nf = dr.width(lo[0])
    grid = _grid(grid_lo, grid_hi)
    s_max = int(math.floor(beta * nf)) if beta > 0 else 0
    if nf == 0:
        return SplitResult(list(lo), list(hi), m.UInt32(), 0, {"s_max": 0, "references": 0})

    if excess is None or excess.x != x:
        excess = weighted_excess(pos, idx, lo, hi, grid_lo, grid_hi, x)
    p = dr.select(excess.ok, dr.power(excess.excess, y), 0.0)
    s, d, s_sum, rounds_run = _splits(m, p, s_max, bisection_rounds, max_splits)
    dr.eval(s)

    # Unsplit triangles first, then the pieces in the order they finish. Every piece
    # lands at a running offset of buffers sized for the most references splitting can
    # make (F - split + s_sum + split = F + s_sum; smaller only where a piece crosses no
    # plane), each emit one grouped scatter: as lists concatenated at the end, the 7
    # arrays of ~9 parts were ~63 scatter kernels (teapot-in-stadium: 193 launches for the
    # stage's ~3 ms of kernels).
    cap = nf + s_sum
    out_lo = [dr.empty(m.Float, cap) for _ in range(3)]
    out_hi = [dr.empty(m.Float, cap) for _ in range(3)]
    out_tri = dr.empty(m.UInt32, cap)
    filled = 0

    def emit(ids: Any, blo: list, bhi: list, tri: Any) -> None:
        nonlocal filled
        n = dr.width(ids)
        if n == 0:
            return
        at = dr.arange(m.UInt32, n) + dr.opaque(m.UInt32, filled)
        writes = [(out_lo[k], dr.gather(m.Float, blo[k], ids), at) for k in range(3)]
        writes += [(out_hi[k], dr.gather(m.Float, bhi[k], ids), at) for k in range(3)]
        writes.append((out_tri, dr.gather(m.UInt32, tri, ids), at))
        scatter_group(writes, at != 0xFFFFFFFF, label="trbvh_split_emit")
        dr.eval(out_lo, out_hi, out_tri)
        filled += n

    tri_all = dr.arange(m.UInt32, nf)
    emit(dr.compress(s == 0), lo, hi, tri_all)

    # Work list: the pieces that still have splits to do.
    ids = dr.compress(s > 0)
    triangles_split = dr.width(ids)
    wlo = [dr.gather(m.Float, lo[k], ids) for k in range(3)]
    whi = [dr.gather(m.Float, hi[k], ids) for k in range(3)]
    wtri = dr.gather(m.UInt32, tri_all, ids)
    wn = dr.gather(m.UInt32, s, ids)
    max_s = int(dr.max(wn)[0]) if triangles_split else 0
    iterations = dropped = 0
    consts = grid.consts(m)
    while dr.width(wtri) > 0:
        iterations += 1
        npar = dr.width(wtri)
        step = _split_step_frozen if freeze else _split_step
        ok, lo_l, hi_l, lo_h, hi_h, n_l, n_r = step(wlo, whi, wn, wtri, pos, idx, consts)

        stuck = dr.compress(~ok)
        dropped += (
            int(dr.sum(m.Float64(dr.gather(m.UInt32, wn, stuck)))[0]) if dr.width(stuck) else 0
        )
        emit(stuck, wlo, whi, wtri)

        # Children interleaved: lane 2i the low half of piece i, lane 2i+1 the high half.
        par = dr.arange(m.UInt32, 2 * npar) >> 1
        clo = [_interleave(lo_l[k], lo_h[k]) for k in range(3)]
        chi = [_interleave(hi_l[k], hi_h[k]) for k in range(3)]
        ctri = dr.gather(m.UInt32, wtri, par)
        cn = _interleave(n_l, n_r)
        cok = dr.gather(m.Bool, ok, par)
        dr.eval(*clo, *chi, ctri, cn, cok)
        emit(dr.compress(cok & (cn == 0)), clo, chi, ctri)
        nxt = dr.compress(cok & (cn > 0))
        wlo = [dr.gather(m.Float, clo[k], nxt) for k in range(3)]
        whi = [dr.gather(m.Float, chi[k], nxt) for k in range(3)]
        wtri = dr.gather(m.UInt32, ctri, nxt)
        wn = dr.gather(m.UInt32, cn, nxt)
        dr.eval(*wlo, *whi, wtri, wn)

    if filled < cap:  # pieces that crossed no plane dropped their remaining splits
        keep = dr.arange(m.UInt32, filled)
        out_lo = [dr.gather(m.Float, x, keep) for x in out_lo]
        out_hi = [dr.gather(m.Float, x, keep) for x in out_hi]
        out_tri = dr.gather(m.UInt32, out_tri, keep)
    dr.eval(*out_lo, *out_hi, out_tri)
    added = dr.width(out_tri) - nf
    stats = {
        "D": d,
        "bisection_rounds": rounds_run,
        "s_max": s_max,
        "s_sum": s_sum,
        "triangles_split": triangles_split,
        "max_s": max_s,
        "splits_dropped": dropped,
        "iterations": iterations,
        "references": dr.width(out_tri),
    }
    return SplitResult(out_lo, out_hi, out_tri, added, stats)
