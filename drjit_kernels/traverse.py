"""Ray traversal of a ``layout.Bvh``: closest hit and any hit, as one Dr.Jit loop per ray.

Pure Dr.Jit (no Mitsuba). The backend and AD-ness follow the ray arrays: pass
``drjit.llvm`` (or ``drjit.llvm.ad``, ``drjit.cuda``...) arrays and the BVH arrays are
reinterpreted as that type.

Loop structure (one ``dr.while_loop``, a ``dr.Local`` stack per ray). Every iteration
has two phases, both executed with lane masks:

1. *node phase* (lanes with no pending triangles): if ``cur`` is an internal node,
   test both child boxes (stored in the parent), go to the nearer hit child and push
   the farther one; if none is hit, pop. If the resulting ``cur`` is a leaf, load its
   triangle range and pop the next reference, so a lane that reaches a leaf starts on
   its triangles in the *same* iteration.
2. *triangle phase* (lanes with pending triangles): one watertight ray/triangle test.

``t`` (the current closest hit) doubles as the ray's ``tmax`` for culling boxes.

Stack: ``STACK_SIZE`` = 128 entries. A binary BVH pushes at most one entry per level
of the path from the root, so 128 suffices for any tree of depth <= 128; the depth is
checked once per BVH (``max_depth``) and deeper trees are rejected with ``ValueError``
rather than traversed wrongly.

Precision:
* boxes: slab test with the sign-selected near/far planes and the far distance scaled
  by ``1 + 2*gamma(3)`` (Ize 2013, as in PBRT v3/v4), so rounding never culls a box the
  ray passes through. ``0 * inf`` = NaN (origin on a slab plane, direction component
  0) is resolved by select-based min/max that drop the NaN operand, which is exactly
  the correct "inside the slab" answer for both planes.
* triangles: Woop, Benthin & Wald 2013 watertight test; edge functions that are exactly
  0 are recomputed in float64, so rays through shared edges/vertices never slip through.

Barycentrics follow Embree/Mitsuba: ``u``, ``v`` are the weights of v1, v2.

Wide BVHs (``wide.WideBvh``, what the Mitsuba adapter traces): the same tests on ``W``
child boxes per node fetch, children sorted by entry distance (a sorting network) and
pushed far to near; data read as 64-bit gathers (a gather costs about one load per lane
whatever its width, measured); by default the while-while loop of Aila & Laine 2009 (an
inner node loop until every lane of the packet holds a leaf, then an inner triangle loop),
which beat the single combined loop above. Any-hit queries visit leaf children first
(``_descend``). A node visit reads the stack's top two entries before its box tests, so
its pops are selects and no stack load waits on the tests (``_tops``). Evaluated
queries on incoherent rays take persistent lanes (``persistent``; only where
its sampled trip model says they pay, ``persistent.pays_off``): a shared ray queue
keeps every lane of a packet busy, each trip one triangle and one node step (the
combined loop: with the queue refilling lanes, a while-while round's waits cost more
than they save); on coherent rays in large trees they take two rays per lane
(``packets``). Evaluated any-hit queries on large batches first
share occluders between rays (``occluders``: a sample of leaders traced, the rest tested
against their occluders, and only the undecided traced), where a cost model expects it
to pay. Evaluated calls replay a ``dr.freeze`` recording of their loop instead of
tracing it in Python again (``_wide_query``). Calls inside symbolic loops (Mitsuba
integrators) use the plain loop.
``OPTS`` holds the lever switches the benchmark compares (docs/levers.md).
Counters: ``nodes`` = node fetches, ``boxes`` = child boxes tested (2 per binary node,
non-empty slots of a wide one), ``tris`` = triangle tests, ``iters`` = loop trips of the
ray (all loops together).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import drjit as dr
import numpy as np

from .layout import LEAF_BIT, Bvh, scene_extent

STACK_SIZE = 128
# Lever switches, for benchmarks (trbvh bench-trace); the defaults are the fastest
# found. structure: "while_while" (Aila & Laine) or "combined" (one loop, node +
# triangle phase per trip); child64: read child refs as UInt64 pairs; quantised: 8-bit
# node boxes, "0", "1" (every loop) or "auto" (persistent lanes only); trees without
# them (a WideBvh not built with quantised=True, widths not a multiple of 4) read float
# boxes; sort_rays: Morton-sort rays before tracing; persistent: "0" / "1" / "auto" (see
# ``persistent.use_persistent``); any_order: child order of any-hit queries, "leaves"
# (leaf children first, then nearest) or "near" (nearest first); planes: "octant"
# (gather each axis's near/far plane by the ray's direction sign) or "select" (gather
# all six planes, then select); leaves: leaves per while-while round, "1" or "2"
# (postponed leaf tests, Aila & Laine 2009; docs/levers.md: not kept); root:
# "broadcast" (the root's words read once per tree, ``_root_visit``) or "gather" (the
# root visited like any node); level1: "select" (the root's inner children's words read
# once per tree, picked per lane by selects, ``_level1_visit``) or "gather"; packets:
# "0" / "K" / "auto", K rays per lane (``packets.use_packets``); pop: "early" (the
# stack's top two entries read before a node visit, so pops are selects) or "late" (read
# after the box tests); push: "branch" (a visit's stack writes in a symbolic ``if`` that
# packets skip when no lane pushes, ``_push``) or "masked" (written by every visit);
# persistent_step: the persistent loop's trip, "combined" (``_combined_step``) or
# "rounds" (one while-while round, ``_leaf_rounds``); swap_every: persistent lanes whose
# ray is done take the next one every this many trips (a power of two); occluders: any
# hit through occluders shared between the rays of a batch, "0" / "K" (every K-th ray a
# leader, no cost model) / "auto" (``occluders.use_occluders``); freeze: "1" evaluated
# queries on wide trees replay a recorded loop, "0" they trace it at every call
# (``_wide_query``); chunk: rays a persistent lane claims from the shared queue at once,
# at most (``persistent.queue_chunk``); step_order: a combined step's order, "tri" (the
# pending triangle, then a node) or "node" (``_combined_step``); qdecode: the 8-bit
# nodes' box test, "ray" (slabs in the ray's frame, one FMA a plane, ``_wide_boxes_qr``)
# or "plane" (each plane decoded, then the float test, ``_wide_boxes_q``; plain and
# persistent loops: the packet loop always works in the rays' frames); occ_popular:
# where shared occluders test the popular ones, "upper" (every level but the top one of
# coherent batches, ``occluders._level``) or "all"; occ_phases: the ends of the popular
# tests' phases, ":"-separated, each phase after the first on the rays still undecided,
# compacted (``occluders._later_phases``; "16": one phase); occ_bottom: the loop of
# the shared occluders' bottom level (leaders ``stride**L`` rays apart), "spread" (the
# one for incoherent rays) or "batch" (the one the batch's coherence picks); occ_rest:
# the stride of the leaders that a coherent batch's undecided rays take before they
# are traced ("0": none, ``occluders._rest_refs``); occ_eager: "1" each level above the
# lowest traces its undecided rays before the level below tests them, "0" they wait for
# the final trace (``occluders.occluded_refs``); entry: rays start from their group's
# entry list (``entry``: the top of the tree walked once per group of consecutive rays)
# in the per-ray and packet loops, "0" / "1" / "auto" (``entry.use_entry``), with
# entry_group rays per group, entry_depth levels walked, entry_slots entries at most.
OPTS = {
    "structure": "while_while",
    "sort_rays": "0",
    "child64": "1",
    "quantised": "1",
    "persistent": "auto",
    "any_order": "leaves",
    "planes": "octant",
    "leaves": "1",
    "root": "broadcast",
    "level1": "select",
    "packets": "auto",
    "pop": "early",
    "push": "branch",
    "persistent_step": "combined",
    "swap_every": "2",
    "occluders": "auto",
    "freeze": "1",
    "chunk": "16",
    "step_order": "tri",
    "qdecode": "ray",
    "occ_popular": "upper",
    "occ_phases": "4:16",
    "occ_bottom": "spread",
    "occ_rest": "4",
    "occ_eager": "1",
    "root_tops": "none",
    "top_box": "float",
    "cull": "plain",
    "entry": "0",
    "entry_group": "16",
    "entry_depth": "4",
    "entry_slots": "8",
}

LLVM_BLOCK = 16384  # Dr.Jit's LLVM work-unit size (drjit-core LLVMThreadState::launch)
MAX_WIDE_STACK = 256  # wide BVHs size their stack from the tree (WideBvh.stack_bound)
NONE = 0xFFFFFFFF  # "no reference": empty stack / finished ray; also prim on a miss
_EPS = 2.0**-24
_GAMMA3 = 3 * _EPS / (1 - 3 * _EPS)
BOX_FAR_SCALE = 1.0 + 2.0 * _GAMMA3
# A stack entry is out of reach once its entry distance exceeds ``t`` by more than the
# box test's and the triangle test's roundings together (``_culled``): a margin of ~6
# float ulps, twice the box test's own (``BOX_FAR_SCALE``). With no margin, coincident
# surfaces (the Cornell box's blocks on its floor) swapped hits 1-2 ulps apart (46 of
# 100K random rays).
CULL_SCALE = 1.0 + 4.0 * _GAMMA3


@dataclass
class Hit:
    """Closest-hit result; ``nodes``/``tris`` are ``None`` unless counters were asked for."""

    t: Any  # Float, inf on a miss
    prim: Any  # UInt32 original triangle index (ref_tri), NONE on a miss
    u: Any  # Float, barycentric weight of v1
    v: Any  # Float, barycentric weight of v2
    valid: Any  # Bool
    nodes: Any = None  # UInt32 internal nodes visited (box-pair tests)
    tris: Any = None  # UInt32 ray/triangle tests
    iters: Any = None  # UInt32 loop iterations the ray was active in
    boxes: Any = None  # UInt32 child boxes tested (2 per binary node; non-empty slots, wide)


def max_depth(bvh: Bvh) -> int:
    """Depth of the deepest leaf (root internal node = depth 1), cached in ``bvh.report``."""
    if "max_depth" in bvh.report:
        return int(bvh.report["max_depth"])
    depth = 0
    if not bvh.root & LEAF_BIT:
        child = np.asarray(bvh.node_child, dtype=np.uint32).reshape(-1, 2)
        frontier = np.array([bvh.root], dtype=np.uint32)
        while len(frontier):  # one numpy step per level: O(nodes) in total
            depth += 1
            nxt = child[frontier].reshape(-1)
            frontier = nxt[(nxt & LEAF_BIT) == 0]
            if depth > 4 * STACK_SIZE:
                raise ValueError("BVH has a cycle or is absurdly deep")
    bvh.report["max_depth"] = depth
    return depth


class _Types:
    """Array types of one backend/AD flavour, derived from a Float type."""

    def __init__(self, float_t: type) -> None:
        self.Float = float_t
        self.UInt32 = dr.uint32_array_t(float_t)
        self.Bool = dr.mask_t(float_t)
        self.Float64 = dr.float64_array_t(float_t)


def _smin(a, b):
    # a < b ? a : b drops a NaN in ``a`` (keeps b); used with the possibly-NaN value first.
    return dr.select(a < b, a, b)


def _smax(a, b):
    return dr.select(a > b, a, b)


class _Ray:
    """Per-ray constants: box-test reciprocals and the watertight shear/permutation;
    ``adaptive``: the triangle test scales each triangle's ray-relative coordinates by a
    power of two (``adaptive_scaling``)."""

    def __init__(self, T: _Types, o, d, tmin, state: tuple | None = None, adaptive=False):
        self.adaptive = adaptive
        if state is not None:
            self._from_state(state)
            return
        self.o = [T.Float(o[k]) for k in range(3)]
        dd = [T.Float(d[k]) for k in range(3)]
        self.inv = [1.0 / dd[k] for k in range(3)]  # +-inf for +-0: sign kept
        self.neg = [self.inv[k] < 0 for k in range(3)]
        self.tmin = T.Float(tmin)
        # Woop et al.: z = axis of largest |d|; swap x/y if d_z < 0 to keep the winding.
        ax, ay, az = dr.abs(dd[0]), dr.abs(dd[1]), dr.abs(dd[2])
        kz = dr.select((ax >= ay) & (ax >= az), 0, dr.select(ay >= az, 1, 2))
        kz = T.UInt32(kz)
        kx = dr.select(kz == 2, 0, kz + 1)
        ky = dr.select(kx == 2, 0, kx + 1)
        dz = _pick(dd, kz)
        swap = dz < 0
        kx, ky = dr.select(swap, ky, kx), dr.select(swap, kx, ky)
        self.k = (kx, ky, kz)
        self.shear_x = _pick(dd, kx) / dz
        self.shear_y = _pick(dd, ky) / dz
        self.shear_z = 1.0 / dz
        self.ok = (_pick(self.o, kx), _pick(self.o, ky), _pick(self.o, kz))

    def state(self) -> tuple:
        """The constants as a flat tuple (loop state of the persistent traversal); the
        derived ones (``neg``, ``ok``) are recomputed by ``_from_state``."""
        kx, ky, kz = self.k
        return (*self.o, *self.inv, self.tmin, self.shear_x, self.shear_y, self.shear_z,
                kx | (ky << 2) | (kz << 4))  # fmt: skip

    def _from_state(self, s: tuple) -> None:
        self.o, self.inv, self.tmin = list(s[0:3]), list(s[3:6]), s[6]
        self.shear_x, self.shear_y, self.shear_z = s[7:10]
        self.k = (s[10] & 3, (s[10] >> 2) & 3, s[10] >> 4)
        self.neg = [self.inv[k] < 0 for k in range(3)]
        self.ok = tuple(_pick(self.o, k) for k in self.k)


def _pick(v: list, k):
    return dr.select(k == 0, v[0], dr.select(k == 1, v[1], v[2]))


def _box_pair(T: _Types, bounds, ray: _Ray, node, tmax, active):
    """Test both child boxes of ``node``: returns (hit0, hit1, tnear0, tnear1)."""
    out = []
    for c in range(2):
        tn, tf = ray.tmin, tmax
        for k in range(3):
            lo = 12 * node + (6 * c + k)
            near = dr.gather(T.Float, bounds, dr.select(ray.neg[k], lo + 3, lo), active)
            far = dr.gather(T.Float, bounds, dr.select(ray.neg[k], lo, lo + 3), active)
            # NaN (0*inf) comes first so the select-based min/max drop it.
            tn = _smax((near - ray.o[k]) * ray.inv[k], tn)
            tf = _smin((far - ray.o[k]) * ray.inv[k], tf)
        out += [tn <= tf * BOX_FAR_SCALE, tn]
    return out[0], out[2], out[1], out[3]


def _triangle(T: _Types, verts, ray: _Ray, ref, tmax, active):
    """Watertight ray/triangle test of reference ``ref``: returns (hit, t, u, v)."""
    base = 9 * ref
    q = []
    for j in range(3):  # vertices A, B, C, already permuted to (kx, ky, kz)
        q.append([dr.gather(T.Float, verts, base + 3 * j + ray.k[i], active) for i in range(3)])
    return _woop(T, ray, q, tmax, active)


def _woop(T: _Types, ray: _Ray, q, tmax, active):
    """The watertight test proper, on vertices ``q[j]`` already permuted to (kx, ky, kz)."""
    rel = [[q[j][i] - ray.ok[i] for i in range(3)] for j in range(3)]
    s = inv_s = None
    if ray.adaptive:
        s, inv_s = _pow2_scale(T, rel)
        rel = [[x * s for x in r] for r in rel]
    p = [(x - ray.shear_x * z, y - ray.shear_y * z, z) for x, y, z in rel]
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = p
    e_u = cx * by - cy * bx  # weight of A (v0)
    e_v = ax * cy - ay * cx  # weight of B (v1)
    e_w = bx * ay - by * ax  # weight of C (v2)
    # Exactly-zero edge functions are re-evaluated in float64 (products of floats are
    # exact there), so a ray through a shared edge is decided consistently.
    redo = active & ((e_u == 0) | (e_v == 0) | (e_w == 0))
    e_u, e_v, e_w = dr.if_stmt(
        (p, e_u, e_v, e_w),
        redo,
        lambda p, *e: _edges64(T, p),
        lambda p, *e: e,
    )
    miss = ((e_u < 0) | (e_v < 0) | (e_w < 0)) & ((e_u > 0) | (e_v > 0) | (e_w > 0))
    det = e_u + e_v + e_w
    tt = (e_u * az + e_v * bz + e_w * cz) * ray.shear_z
    rcp = 1.0 / det
    t = tt * rcp if s is None else tt * rcp * inv_s
    hit = active & ~miss & (det != 0) & (t >= ray.tmin) & (t < tmax)
    return hit, t, e_v * rcp, e_w * rcp


def _pow2_scale(T: _Types, rel: list) -> tuple:
    """(s, 1/s): the power of two that brings the largest of the 9 ray-relative coordinates
    into [1, 2), from its float exponent (s = 1 where it is zero or denormal). Multiplying
    by it is exact, so each edge function keeps its sign and t its value."""
    m = None
    for r in rel:
        for x in r:
            a = dr.abs(x)
            m = a if m is None else _smax(a, m)
    e = dr.minimum((dr.reinterpret_array(T.UInt32, m) >> 23) & 0xFF, 253)
    normal = e > 0
    s = dr.select(normal, dr.reinterpret_array(T.Float, (254 - e) << 23), 1.0)
    inv_s = dr.select(normal, dr.reinterpret_array(T.Float, e << 23), 1.0)
    return s, inv_s


def _edges64(T: _Types, p):
    (ax, ay, _), (bx, by, _), (cx, cy, _) = [[T.Float64(x) for x in q] for q in p]
    return (
        T.Float(cx * by - cy * bx),
        T.Float(ax * cy - ay * cx),
        T.Float(bx * ay - by * ax),
    )


def _pop(T: _Types, stack, sp, mask, size: int):
    """Pop into a new ``cur`` where ``mask``: NONE if the stack is empty. ``size``: the
    stack's (power-of-two) size, for the wrapped index of ``_slot``."""
    has = mask & (sp > 0)
    sp = dr.select(has, sp - 1, sp)
    val = stack.read(_slot(sp, size), has)
    return dr.select(has, val, T.UInt32(NONE)), sp


def _slot(i, size: int):
    """Stack index ``i`` wrapped to the power-of-two ``size``. Never changes a valid
    index (the tree's stack bound fits); it keeps every access in bounds and, above all,
    puts ``size`` into the kernel as a literal: Dr.Jit 1.5's kernel hash ignores the size
    of a ``dr.alloc_local`` array, so without it a traversal kernel compiled for a 16-entry
    stack was replayed (from the in-memory or on-disk cache) for a tree that needs 64,
    and overflowed (segfaults in multi-scene runs; test_wide.py reproduces it)."""
    return i & (size - 1)


def adaptive_scaling(bvh) -> bool:
    """Whether the triangle test scales each triangle's ray-relative coordinates.

    The watertight test forms products of degree 3 in them (t = tt / det): in float32 they
    overflow past ~2^42 and flush to zero below ~2^-42, where both this test and Embree's
    miss (measured: every ray of a scene at ~1e17). Unscaled, a scene of extent 2^e is
    safe for -18 <= e <= 40: its extent cubes below 2^128 and details at float32's relative
    precision (2^-24 of it) above 2^-126. Outside that window, each test brings its
    triangle's largest coordinate to [1, 2) by a power of two (``_pow2_scale``): exact, so
    a result changes only where it would have under- or overflowed, and both a huge
    ground plane and the ordinary objects on it are hit (one scale per scene cannot keep
    both in range). It costs ~40 operations per triangle test, so the window stays
    unscaled."""
    ext = scene_extent(bvh.bounds_lo, bvh.bounds_hi)
    if not (ext > 0 and math.isfinite(ext)):
        return False
    return not -18 <= math.frexp(ext)[1] <= 40


def _ray_ok(T: _Types, ray: _Ray, d, t0, active):
    """``ray_valid`` of ``ray`` (direction ``d``, tmax ``t0``)."""
    return ray_valid(T, ray.o, d, ray.tmin, t0, active)


def ray_valid(T: _Types, o, d, tmin, tmax, active):
    """Rays that can be traced: finite origin/direction/tmin, tmin <= tmax, tmax not NaN."""
    ok = T.Bool(active) & (tmin <= tmax) & dr.isfinite(tmin) & ~dr.isnan(tmax)
    return ok & dr.isfinite(o[0] + o[1] + o[2] + d[0] + d[1] + d[2])


def ray_input(t: type, x, idx, mask, n: int):
    """Element ``idx`` of per-ray input ``x`` (of ``n`` rays) as a ``t``, or ``x`` itself
    where it is one value (a broadcast tmin, a Python ``True``)."""
    return dr.gather(t, x, idx, mask) if dr.width(x) == n and n > 1 else t(x)


def _unhit(mask, ref, any_hit: bool):
    """``mask``, less the lanes of any-hit queries that have found their hit."""
    return mask & (ref == NONE) if any_hit else mask


def _alive(cur, tc, te, ref, any_hit: bool):
    """Lanes with a node or triangles still to visit."""
    return _unhit((cur != NONE) | (tc < te), ref, any_hit)


def _traverse(bvh: Bvh, o, d, tmin, tmax, any_hit: bool, counters: bool, active=True):
    if max_depth(bvh) > STACK_SIZE:
        raise ValueError(f"BVH depth {max_depth(bvh)} exceeds the stack size {STACK_SIZE}")
    Float = type(o[0]) if dr.is_array_v(o[0]) else type(bvh.node_bounds)
    T = _Types(Float)
    n = dr.width((o, d, tmin, tmax))
    ray = _Ray(T, o, d, tmin, adaptive=adaptive_scaling(bvh))
    bounds, child = T.Float(bvh.node_bounds), T.UInt32(bvh.node_child)
    if dr.width(child) == 0:  # root is a leaf: gathers need a non-empty (never read) source
        bounds, child = dr.zeros(T.Float, 12), dr.zeros(T.UInt32, 2)
    lfirst, lcount = T.UInt32(bvh.leaf_first), T.UInt32(bvh.leaf_count)
    verts = T.Float(bvh.ref_verts)
    t0 = T.Float(tmax) + dr.zeros(T.Float, n)
    ok = _ray_ok(T, ray, d, t0, active)
    zero = dr.zeros(T.UInt32, n)  # a per-lane zero, never a width-1 literal (Local trap)
    state = (
        dr.select(ok, zero + bvh.root, NONE),  # cur
        zero,  # sp
        dr.alloc_local(T.UInt32, STACK_SIZE),
        zero,  # tri_cur
        zero,  # tri_end
        t0,  # t: closest so far = current tmax
        zero + NONE,  # ref of the closest hit
        dr.zeros(T.Float, n),  # u
        dr.zeros(T.Float, n),  # v
        zero,  # nodes
        zero,  # tris
        zero,  # iters
    )

    def cond(cur, sp, stack, tc, te, t, ref, u, v, nn, nt, ni):
        return _alive(cur, tc, te, ref, any_hit)

    def body(cur, sp, stack, tc, te, t, ref, u, v, nn, nt, ni):
        in_node = (tc >= te) & (cur != NONE)
        inner = in_node & ((cur & LEAF_BIT) == 0)
        h0, h1, tn0, tn1 = _box_pair(T, bounds, ray, cur, t, inner)
        c0 = dr.gather(T.UInt32, child, 2 * cur, inner)
        c1 = dr.gather(T.UInt32, child, 2 * cur + 1, inner)
        first = tn0 <= tn1
        near, far = dr.select(first, c0, c1), dr.select(first, c1, c0)
        both = h0 & h1
        stack.write(far, _slot(sp, STACK_SIZE), inner & both)
        sp = dr.select(inner & both, sp + 1, sp)
        popped, sp = _pop(T, stack, sp, inner & ~h0 & ~h1, STACK_SIZE)
        nxt = dr.select(both, near, dr.select(h0, c0, dr.select(h1, c1, popped)))
        cur = dr.select(inner, nxt, cur)
        leaf = in_node & (cur != NONE) & ((cur & LEAF_BIT) != 0)
        lid = cur & (LEAF_BIT - 1)
        first_ref = dr.gather(T.UInt32, lfirst, lid, leaf)
        tc = dr.select(leaf, first_ref, tc)
        te = dr.select(leaf, first_ref + dr.gather(T.UInt32, lcount, lid, leaf), te)
        popped, sp = _pop(T, stack, sp, leaf, STACK_SIZE)
        cur = dr.select(leaf, popped, cur)

        tri = tc < te
        hit, th, uh, vh = _triangle(T, verts, ray, tc, t, tri)
        t, ref = dr.select(hit, th, t), dr.select(hit, tc, ref)
        u, v = dr.select(hit, uh, u), dr.select(hit, vh, v)
        tc = dr.select(tri, tc + 1, tc)
        if counters:  # Python-level: the counter-free kernel has no trace of them
            nn = dr.select(inner, nn + 1, nn)
            nt = dr.select(tri, nt + 1, nt)
            ni = ni + 1
        return cur, sp, stack, tc, te, t, ref, u, v, nn, nt, ni

    labels = ("cur", "sp", "stack", "tri_cur", "tri_end", "t", "ref", "u", "v", "nodes", "tris",
              "iters")  # fmt: skip
    out = dr.while_loop(state, cond, body, labels=labels, label="trbvh_traverse")
    return T, out


def _spread5(x):
    """Spread the low 5 bits of UInt32 ``x`` to every 6th bit (a 6-D Morton interleave)."""
    out = x & 0
    for b in range(5):
        out |= ((x >> b) & 1) << (6 * b)
    return out


def sorts_rays(bvh) -> bool:
    """Whether ``intersect``/``occluded`` reorder the rays of ``bvh`` (see ``ray_order``)."""
    return OPTS["sort_rays"] != "0" and not isinstance(bvh, Bvh)


def ray_order(bvh, o, d):
    """A permutation of the rays by a 30-bit Morton code of (origin, direction), 5 bits
    each: neighbouring rays then start in the same place and point the same way, so a
    16-lane packet visits the same nodes (SIMD efficiency, cache hits)."""
    UInt32 = dr.uint32_array_t(type(o[0]))
    lo, hi = bvh.bounds_lo, bvh.bounds_hi
    key = _spread5(UInt32(0) + 0)
    for k in range(3):
        ext = max(hi[k] - lo[k], 1e-30)
        qo = dr.clip((o[k] - lo[k]) * (32.0 / ext), 0, 31)
        qd = dr.clip((d[k] / dr.norm(d) + 1.0) * 16.0, 0, 31)
        key = key | (_spread5(UInt32(qo)) << k) | (_spread5(UInt32(qd)) << (k + 3))
    return dr.argsort(key)


def _empty(*inputs) -> bool:
    """Whether a query has no rays: one of its per-ray inputs has no element (a renderer's
    pass can run dry), which the loops cannot trace (a frozen replay of them aborts)."""
    for v in inputs:
        parts = v if isinstance(v, (list, tuple)) or dr.depth_v(v) > 1 else (v,)
        if any(dr.is_array_v(x) and dr.width(x) == 0 for x in parts):
            return True
    return False


def _no_rays(bvh, o, counters: bool, any_hit: bool):
    """The answer of a query without rays: arrays of no element, of the query's types."""
    Float = type(o[0]) if dr.is_array_v(o[0]) else dr.float32_array_t(type(bvh.node_child))
    UInt32, Bool = dr.uint32_array_t(Float), dr.mask_t(Float)
    count = UInt32() if counters else None
    if any_hit:
        return (Bool(), count, count) if counters else Bool()
    return Hit(Float(), UInt32(), Float(), Float(), Bool(), count, count, count, count)


def intersect(bvh, o, d, tmin, tmax, counters: bool = False, active=True) -> Hit:
    """The closest hit in ``[tmin, tmax)`` of every ray (a ``Hit``)."""
    if _empty(o, d, tmin, tmax, active):
        return _no_rays(bvh, o, counters, False)
    if sorts_rays(bvh):
        return _sorted_intersect(bvh, o, d, tmin, tmax, counters, active)
    return _intersect(bvh, o, d, tmin, tmax, counters, active)


def size_class(m: int, steps: int = 1) -> int:
    """The least width of at least ``m`` among ``steps`` classes per octave (powers of two
    for ``steps`` = 1): the width a subset of ``m`` rays is padded to, so that the
    recordings of its queries, keyed on their widths, serve every count of a class."""
    if m <= steps:
        return m
    step = (1 << ((m - 1).bit_length() - 1)) // steps
    return -(-m // step) * step


def compress_padded(mask, steps: int = 1) -> tuple:
    """(indices, live) of the lanes of ``mask``, compacted (a sync) and padded to their
    ``size_class``: the padding lanes' index is 0 and their ``live`` False, a value,
    not a literal, so one kernel serves every count; (None, None) where no lane is set.
    Callers trace the subset with ``active & live`` and write back where ``live``."""
    idx = dr.compress(mask)
    m = dr.width(idx)
    if not m:
        return None, None
    UInt32 = type(idx)
    j = dr.arange(UInt32, size_class(m, steps))
    live = j < dr.opaque(UInt32, m)
    return dr.gather(UInt32, idx, j, live), live


def _gather_rays(idx, o, d, tmin, tmax, active):
    """The rays ``idx`` (a permutation or a subset) as (o, d, tmin, tmax, active)."""
    n = dr.width((o, d, tmin, tmax))  # broadcast inputs first: gather reads an array
    Float = type(o[0])
    # Widen broadcast inputs only: x + 0 would copy every full-width array first.
    full = lambda x: x if dr.width(x) == n else dr.select(True, x, dr.zeros(type(x), n))  # noqa: E731
    g = lambda x: dr.gather(type(x), full(x), idx)  # noqa: E731
    Bool = dr.mask_t(Float)
    act = dr.gather(Bool, full(Bool(active)), idx)
    return ([g(Float(o[k])) for k in range(3)], [g(Float(d[k])) for k in range(3)],
            g(Float(tmin)), g(Float(tmax)), act)  # fmt: skip


def _sorted_intersect(bvh, o, d, tmin, tmax, counters, active) -> Hit:
    perm = ray_order(bvh, o, d)
    oo, dd, t0, t1, act = _gather_rays(perm, o, d, tmin, tmax, active)
    h = _intersect(bvh, oo, dd, t0, t1, counters=counters, active=act)

    def back(x):  # noqa: E306
        if x is None:
            return None
        out = dr.empty(type(x), dr.width(x))
        dr.scatter(out, x, perm)
        return out

    return Hit(*(back(getattr(h, f)) for f in ("t", "prim", "u", "v", "valid", "nodes",
               "tris", "iters", "boxes")))  # fmt: skip


def _intersect(bvh, o, d, tmin, tmax, counters: bool = False, active=True) -> Hit:
    """Closest hit of rays ``o + t*d``, ``tmin <= t < tmax`` (Array3f o, d; Float tmin, tmax).

    ``bvh`` is a binary ``layout.Bvh`` or a ``wide.WideBvh``. Counters: ``nodes`` = internal
    nodes fetched, ``boxes`` = child boxes tested (2 per binary node, the non-empty slots
    of a wide one), ``tris`` = ray/triangle tests, ``iters`` = loop trips of the ray.
    """
    loop, k = sampled_loop(bvh, o, d, tmin, tmax, False, counters, active)
    if loop != "binary":
        return _wide_query(loop, bvh, o, d, tmin, tmax, False, counters, k, active)
    T, (_, _, _, _, _, t, ref, u, v, nn, nt, ni) = _traverse(
        bvh, o, d, tmin, tmax, False, counters, active
    )
    return _hit(T, bvh, t, ref, u, v, (nn, nn * 2, nt, ni) if counters else None)


def _hit(T: _Types, bvh, t, ref, u, v, counts: tuple | None) -> Hit:
    """The ``Hit`` of a closest-hit loop's outputs (``ref``: the leaf-order reference hit,
    NONE on a miss); ``counts`` = (nodes, boxes, tris, iters) or None."""
    valid = ref != NONE
    prim = dr.gather(T.UInt32, T.UInt32(bvh.ref_tri), ref, valid)
    nodes, boxes, tris, iters = counts or (None,) * 4
    return Hit(
        t=dr.select(valid, t, dr.inf),
        prim=dr.select(valid, prim, NONE),
        u=dr.select(valid, u, 0.0),
        v=dr.select(valid, v, 0.0),
        valid=valid,
        nodes=nodes,
        tris=tris,
        iters=iters,
        boxes=boxes,
    )


def occluded(bvh, o, d, tmin, tmax, counters: bool = False, active=True):
    """Any hit in ``[tmin, tmax)``: returns Bool, or (Bool, nodes, tris) with counters."""
    if _empty(o, d, tmin, tmax, active):
        return _no_rays(bvh, o, counters, True)
    if sorts_rays(bvh):
        perm = ray_order(bvh, o, d)
        oo, dd, t0, t1, act = _gather_rays(perm, o, d, tmin, tmax, active)
        r = _occluded(bvh, oo, dd, t0, t1, counters=counters, active=act)
        outs = []
        for x in r if counters else (r,):
            out = dr.empty(type(x), dr.width(x))
            dr.scatter(out, x, perm)
            outs.append(out)
        return tuple(outs) if counters else outs[0]
    return _occluded(bvh, o, d, tmin, tmax, counters, active)


def _late(name: str):
    """The module of loop ``name`` ("packets", "occluders" or "persistent"): each imports
    this one, so it is imported late, at its first use, which avoids the cycle."""
    return importlib.import_module(f".{name}", __package__)


def query_loop(
    bvh, d, any_hit: bool, counters: bool, occluders: bool = True, coherence=None, trips=None
) -> tuple[str, int]:
    """Which loop a query on ``bvh`` with directions ``d`` takes, and its rays per lane
    (leader stride for "occluders"): "binary" (a ``layout.Bvh``), "occluders" (any hit,
    ``occluders.use_occluders``, unless ``occluders`` is False), "packets"
    (``packets.use_packets``), "persistent" (``persistent.use_persistent``) or "plain".
    The one place the dispatch order lives; the rules share one read of ``packet_coherence``
    (``coherence``: a caller's cached read of it, for a second dispatch of one call);
    ``trips``: returns the batch's ``persistent.trip_sample`` (``_trips``), for the
    persistent-lane rule (``persistent.use_persistent``)."""
    if isinstance(bvh, Bvh):
        return "binary", 1
    coherence = coherence or functools.cache(lambda: packet_coherence(d))
    if any_hit and occluders:
        if stride := _late("occluders").use_occluders(bvh, d, counters, coherence):
            return "occluders", stride
    k = _late("packets").use_packets(bvh, d, any_hit, counters, coherence)
    if _late("entry").use_entry(bvh, d, any_hit, counters, coherence):
        if k and (group := _late("entry").Params.of_opts().group) % k:
            raise ValueError(f"entry groups of {group} rays split packets of {k}")
        return ("entry_packets", k) if k else ("entry", 1)
    if k:
        return "packets", k
    if _late("persistent").use_persistent(bvh, d, any_hit, counters, coherence, trips):
        return "persistent", 1
    return "plain", 1


def sampled_loop(bvh, o, d, tmin, tmax, any_hit: bool, counters: bool = False, active=True,
                 occluders: bool = True, coherence=None) -> tuple[str, int]:  # fmt: skip
    """``query_loop`` of a query on these rays: the one place that hands the
    persistent-lane rule the batch's sampled trips (``persistent.trip_sample``, traced
    only where the rule gets that far); the query itself and bench-trace's loop column
    both dispatch through it."""
    trips = _trips(bvh, o, d, tmin, tmax, active, any_hit)
    return query_loop(bvh, d, any_hit, counters, occluders, coherence, trips)


def _trips(bvh, o, d, tmin, tmax, active, any_hit: bool) -> Callable[[], tuple[float, float]]:
    """The batch's ``persistent.trip_sample``, traced at its first call only (where the
    persistent-lane rule gets that far), for ``query_loop``."""
    sample = _late("persistent").trip_sample
    return functools.cache(lambda: sample(bvh, o, d, tmin, tmax, active, any_hit))


def _occluded(bvh, o, d, tmin, tmax, counters: bool = False, active=True):
    hit, nn, nt = _occluded_refs(bvh, o, d, tmin, tmax, counters, active, hit_only=True)
    return (hit, nn, nt) if counters else hit


def subset_trace(bvh, coherence: Callable[[], float]) -> Callable:
    """``trace(o, d, tmin, tmax, active, spread=False)`` of ``occluders.occluded_refs``
    on ``bvh``: the references of a subset of the batch whose ``packet_coherence`` is
    ``coherence()``, traced in full on the loop the coherence picks. The rays no shared
    occluder decided have the whole batch's coherence (conference, kitchen: 0.999 / 1.0
    camera, 0.66 / 0.66 and 0.67 / 0.67 diffuse, 0.37 / 0.34 and 0.37 / 0.28 random;
    one-off count), so it is read once, for the batch. ``spread``: rays far apart in the
    batch (the bottom level of leaders), incoherent whatever the batch
    (``OPTS["occ_bottom"]``)."""

    def trace(o, d, tmin, tmax, active, spread=False):
        c = coherence
        if spread and OPTS["occ_bottom"] == "spread":
            c = lambda: 0.0  # noqa: E731
        return _occluded_refs(bvh, o, d, tmin, tmax, False, active, False, coherence=c)[0]

    return trace


def _occluded_refs(bvh, o, d, tmin, tmax, counters=False, active=True, occluders=True,
                   hit_only=False, coherence=None):  # fmt: skip
    """(ref, nodes, tris) of an any-hit query: the reference of a triangle hit (NONE where
    none is) and the counters (None without ``counters``); with ``hit_only``, whether
    there is one (a Bool) instead of its reference. ``occluders``: as in
    ``query_loop``; under "auto" the shared-occluder path runs its cost model first and
    may decline (``occluders.occluded_refs``), and the query takes its usual loop.
    ``coherence``: returns the rays' ``packet_coherence`` (read here where not given)."""
    coherence = coherence or functools.cache(lambda: packet_coherence(d))
    rays = (bvh, o, d, tmin, tmax, True, counters, active)
    loop, k = sampled_loop(*rays, occluders, coherence)
    if loop == "occluders":
        trace = subset_trace(bvh, coherence)
        check = coherence if OPTS["occluders"] == "auto" else None
        ref = _late("occluders").occluded_refs(bvh, o, d, tmin, tmax, k, active, trace, check)
        if ref is not None:
            return (ref != NONE if hit_only else ref), None, None
        loop, k = sampled_loop(*rays, False, coherence)
    if loop != "binary":
        ans = _wide_query(loop, bvh, o, d, tmin, tmax, True, counters, k, active, hit_only)
        return ans[:3]
    _, (_, _, _, _, _, _, ref, _, _, nn, nt, _) = _traverse(
        bvh, o, d, tmin, tmax, True, counters, active
    )
    return (ref != NONE if hit_only else ref), nn, nt


_PACKET_LOOPS = ("packets", "entry_packets")


def _wide_query(loop: str, wb, o, d, tmin, tmax, any_hit: bool, counters: bool, k: int, active,
                hit_only: bool = False):  # fmt: skip
    """The answer of ``loop`` ("packets", "persistent" or "plain", ``query_loop``) on wide
    ``wb``: a ``Hit`` (closest hit) or (ref, nodes, tris, iters) (any hit, the counters
    None without ``counters``; ``_occluded_refs`` keeps the first three; with
    ``hit_only``, a Bool in place of ``ref``, which a replayed loop then computes in
    its own kernel rather than a second one over every ray: 0.2 ms of the Cornell box's
    13-ms camera query, and it writes a byte per ray instead of four).

    Evaluated calls replay a recording of the loop and its answer (``dr.freeze``)
    instead of tracing it in Python again, which took 1.5-3 ms per call whatever the ray
    count (a 64-ray query on conference: 2.4-3.1 ms, Embree's 0.02 ms;
    docs/platform-findings.md). The recording is keyed on everything the traced code
    reads as a Python value: the loop, the options (``OPTS``), the tree's scalars, the
    batch's part (``_batch_key``: none for the plain loop, a size class for full batches
    of persistent lanes, else the ray count) and the thread count (their lane count)."""
    replays = _replays(o, d, tmin, tmax)
    # Not for the packet loop: its stray rays are scattered back by reference.
    fold = hit_only and replays and loop not in _PACKET_LOOPS
    if not replays:
        ans = _wide_answer(loop, wb, o, d, tmin, tmax, any_hit, counters, k, active)
    else:
        width, queue = _batch_key(loop, _wide_types(wb, o), dr.width((o, d, tmin, tmax)))
        key = (loop, any_hit, counters, k, opts_key(), width, dr.thread_count(),
               *_tree_key(wb), fold)  # fmt: skip
        out = _frozen(_wide_replayed)(key, _tree_arrays(wb), o, d, tmin, tmax, active, queue)
        first = out["hit"] if fold else out.get("ref")
        counts = tuple(out.get(f) for f in ("nodes", "tris", "iters"))
        ans = (first, *counts) if any_hit else Hit(**out)
    if loop in _PACKET_LOOPS:  # its stray rays, compacted by a count read back: outside
        ans = _late("packets").add_strays(wb, o, d, tmin, tmax, any_hit, k, active, ans)
    if hit_only and not fold:
        ans = (ans[0] != NONE, *ans[1:])
    return ans


def _batch_key(loop: str, T: _Types, n: int) -> tuple:
    """(the batch's part of a ``_wide_query`` recording key, the persistent lanes'
    ``queue``) for ``n`` rays. Full batches of persistent lanes (at least
    ``persistent.full_lanes()`` rays) are keyed on their power-of-two size class, with the
    count as an input, and the plain loop on nothing (its kernels read the rays, so a
    replay follows their width): a renderer's next bounce, whose ray count is new, then
    replays instead of recording (tens of ms). The packet loop's lane count is a literal.

    The class is the least power of two *above* ``n``: a recording made on a batch that
    filled its class exactly (65,536 rays, say), replayed inside an evaluated
    ``dr.while_loop`` with ``compress=True`` on the next, smaller batch, returned results
    at the recorded width; recorded below its class, a batch replays at its own width
    (``tests/test_adapter.py::test_persistent_replay_in_a_compressed_loop``)."""
    if loop == "plain":
        return None, None
    if loop == "persistent" and n >= _late("persistent").full_lanes():
        size = size_class(n + 1)
        chunk = _late("persistent").queue_chunk(n)
        return ("queue", size, chunk), (dr.opaque(T.UInt32, n), size)
    return n, None


def _replays(*inputs) -> bool:
    """Whether a call on ``inputs`` replays a recording (``_wide_query``): evaluated calls
    only (not inside symbolic loops, nor inside another frozen function), without
    gradients, unless ``OPTS["freeze"]`` is "0"."""
    if OPTS["freeze"] == "0" or dr.flag(dr.JitFlag.SymbolicScope):
        return False
    return not (dr.flag(dr.JitFlag.FreezingScope) or dr.grad_enabled(*inputs))


@functools.cache
def _frozen(fn):
    """``backend.frozen(fn)``, made once per function (its recordings live in it)."""
    from .backend import frozen

    return frozen(fn)


def _wide_replayed(key: tuple, arrays: tuple, o, d, tmin, tmax, active, queue) -> dict:
    """The body ``_wide_query`` records: its answer's arrays by name (a frozen function
    returns arrays, not None), so the answer is finished in the loop's kernel."""
    loop, any_hit, counters, k, _, _, _, *tree, fold = key
    wb = _tree_of(tree, arrays)
    ans = _wide_answer(loop, wb, o, d, tmin, tmax, any_hit, counters, k, active, queue)
    if fold:  # ``hit_only``: the Bool instead of the reference (``_wide_query``)
        ans = (ans[0] != NONE, *ans[1:])
    names = ("hit" if fold else "ref", "nodes", "tris", "iters")
    fields = dict(zip(names, ans, strict=True)) if any_hit else vars(ans)
    return {name: x for name, x in fields.items() if x is not None}


def opts_key() -> str:
    """``OPTS`` as one string, for a recording's key (its values are strings): element by
    element they were 80 of the ~150 values ``backend.key_text`` wrote per call."""
    return repr(tuple(OPTS.items()))


@contextlib.contextmanager
def opts_restored() -> Iterator[None]:
    """``OPTS`` as it was on entry, again on exit: for benchmarks that set one variant
    after another (``bench-levers``, ``bench-render``), whatever they raise."""
    base = dict(OPTS)
    try:
        yield
    finally:
        OPTS.clear()
        OPTS.update(base)


def _tree_key(wb) -> tuple:
    """A wide tree's scalars, the part of a recording's key that ``_tree_of`` reads."""
    return (wb.width, wb.stack_bound, wb.num_triangles, tuple(wb.bounds_lo),
            tuple(wb.bounds_hi))  # fmt: skip


def _tree_arrays(wb) -> tuple:
    """A wide tree's arrays, a recording's inputs that ``_tree_of`` reads."""
    return (wb.node_box, wb.node_child, wb.tri, wb.ref_tri, wb.node_q, wb.child64, wb.root,
            wb.level1)  # fmt: skip


def _tree_of(tree: tuple, arrays: tuple):
    """The tree of ``_tree_key`` and ``_tree_arrays`` inside a recording: a tree of the
    recording's own (its report dict is no part of any key)."""
    from .wide import WideBvh

    width, stack_bound, ntri, lo, hi = tree
    box, child, tri, ref_tri, node_q, child64, root, level1 = arrays
    return WideBvh(width, box, child, tri, ref_tri, ntri, stack_bound, node_q, child64, lo, hi,
                   root=root, level1=level1)  # fmt: skip


def counted_sample(wb, rays: tuple, any_hit: bool, count: int, stride: int,
                   run: int = 1) -> dict:  # fmt: skip
    """The plain loop's counters ("nodes", "tris", "iters": UInt32, evaluated) of a closest
    or ``any_hit`` query on a sample of the batch ``rays`` (o, d, tmin, tmax, active):
    ``count`` rays in runs of ``run`` consecutive ones, ``stride`` rays apart (sample ray
    ``j`` is batch ray ``(j // run) * stride + j % run``), padded with inactive lanes (all
    counters 0) to ``count``'s power of two. The samples that steer a query's loop read it:
    the shared occluders' cost model (single rays, ``occluders._traversal_ns``) and the
    persistent lanes' trip model (whole packets, ``persistent.trip_sample``).

    One recording of the gather and the loop (``dr.freeze``, as ``_wide_query``), with
    ``count`` and ``stride`` as inputs, so a batch of a new size replays: gathered apart,
    the occluders' sample was three kernels, a second dispatch and ~0.3 ms of Python per
    any-hit query (one-off timing). A traceable ray starts at the root and counts it, the
    others visit nothing, so ``nodes > 0`` marks the traceable rays
    (``tests/test_wide.py::test_counted_nodes_mark_the_traceable_rays``)."""
    T = _wide_types(wb, rays[0])
    size = 1 << max(0, count - 1).bit_length()
    sample = (dr.opaque(T.UInt32, count), dr.opaque(T.UInt32, stride))
    if not _replays(*rays[:4]):
        out = _counted(wb, rays, any_hit, size, run, *sample)
        dr.eval(out)  # one kernel: read one by one, each read would rerun the loop
        return out
    key = (opts_key(), dr.thread_count(), any_hit, size, run, *_tree_key(wb))
    return _frozen(_counted_replayed)(key, _tree_arrays(wb), *rays, sample)


def _counted_replayed(key: tuple, arrays: tuple, o, d, tmin, tmax, active, sample) -> dict:
    """The body ``counted_sample`` records."""
    _, _, any_hit, size, run, *tree = key
    return _counted(_tree_of(tree, arrays), (o, d, tmin, tmax, active), any_hit, size, run,
                    *sample)  # fmt: skip


def _counted(wb, rays: tuple, any_hit: bool, size: int, run: int, count, stride) -> dict:
    """``counted_sample``'s counters, traced. Width-1 inputs (a broadcast ``tmin``) stay as
    they are rather than widened to the batch (``_gather_rays``), whose width would be a
    literal of the recording (Dr.Jit keys a recording on which inputs have width 1)."""
    T = _wide_types(wb, rays[0])
    j = dr.arange(T.UInt32, size)
    live = j < count
    j = dr.minimum(j, count - 1)
    idx = j // run * stride + j % run

    def g(x):
        return x if dr.width(x) == 1 else dr.gather(type(x), x, idx)

    o, d = ([g(T.Float(x[k])) for k in range(3)] for x in rays[:2])
    tmin, tmax = (g(T.Float(x)) for x in rays[2:4])
    active = g(T.Bool(rays[4])) & live
    ans = _wide_answer("plain", wb, o, d, tmin, tmax, any_hit, True, 1, active)
    nn, nt, ni = ans[1:] if any_hit else (ans.nodes, ans.tris, ans.iters)
    return {"nodes": nn, "tris": nt, "iters": ni}


def _wide_answer(loop: str, wb, o, d, tmin, tmax, any_hit: bool, counters: bool, k: int,
                 active, queue=None):  # fmt: skip
    """``_wide_query``'s answer, traced here (``queue``: ``_batch_key``'s)."""
    if loop in _PACKET_LOOPS:
        T, (t, ref, u, v) = _late("packets").trace_packets(
            wb, o, d, tmin, tmax, any_hit, k, active, lists=loop == "entry_packets"
        )
        counts = None
    elif loop == "persistent":
        T, (t, ref, u, v) = _late("persistent").trace_persistent(
            wb, o, d, tmin, tmax, any_hit, active, queue
        )
        counts = None
    else:
        T, (_, _, _, _, _, t, ref, u, v, nn, nb, nt, ni) = _traverse_wide(
            wb, o, d, tmin, tmax, any_hit, counters, active, lists=loop == "entry"
        )
        counts = (nn, nb, nt, ni) if counters else None
    if any_hit:
        return (ref, counts[0], counts[2], counts[3]) if counts else (ref, None, None, None)
    return _hit(T, wb, t, ref, u, v, counts)


# -- wide BVH (``wide.WideBvh``) ------------------------------------------------------

# Sorting networks (Knuth): compare-exchange pairs that sort 4 / 8 keys ascending.
_NETWORKS = {
    2: [(0, 1)],
    4: [(0, 1), (2, 3), (0, 2), (1, 3), (1, 2)],
    8: [(0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7), (0, 1), (2, 3),
        (4, 5), (6, 7), (2, 4), (3, 5), (1, 4), (3, 6), (1, 2), (3, 4), (5, 6)],
}  # fmt: skip


def _split64(T: _Types, x):
    """The two float32 packed in UInt64 ``x``: (low word, high word)."""
    lo = dr.reinterpret_array(T.Float, T.UInt32(x & 0xFFFFFFFF))
    hi = dr.reinterpret_array(T.Float, T.UInt32(x >> 32))
    return lo, hi


def _wide_boxes(T: _Types, box, ray: _Ray, node, tmax, w: int, active):
    """Test the ``w`` child boxes of wide ``node``: (hit, tnear) per slot."""
    if OPTS["planes"] == "octant":
        return _wide_boxes_octant(T, box, ray, node, tmax, w, active)
    return _wide_boxes_all(T, box, ray, node, tmax, w, active)


def _wide_boxes_all(T: _Types, box, ray: _Ray, node, tmax, w: int, active):
    """``_wide_boxes`` gathering all six planes of each slot, then picking near and far
    per lane: the form whose addresses do not depend on the ray (see ``_root_visit``)."""
    planes = all_planes(T, box, node, w, active)
    return _slab_tests(ray, tmax, w, lambda p, j: planes[p][j])


def all_planes(T: _Types, box, node, w: int, active) -> list:
    """The float planes of wide ``node``'s ``w`` slots, ``planes[p][slot]`` (``p``: lo
    xyz, hi xyz), from its ``3 * w`` words in ``box`` (``_words``)."""
    word = _words(T, box, 3 * w, node, "box", active)
    planes = []
    for p in range(6):
        vals = []
        for q in range(w // 2):
            vals += _split64(T, word(p * w // 2 + q))
        planes.append(vals)
    return planes


def _slab_tests(ray: _Ray, tmax, w: int, plane):
    """(hit, tnear) of the ``w`` slots, ``plane(p, j)`` = plane ``p`` (lo xyz, hi xyz) of
    slot ``j``; near and far planes picked per axis by the ray's direction sign."""
    hits, tns = [], []
    for j in range(w):
        tn, tf = ray.tmin, tmax
        for k in range(3):
            lo, hi = plane(k, j), plane(k + 3, j)
            near, far = dr.select(ray.neg[k], hi, lo), dr.select(ray.neg[k], lo, hi)
            tn = _smax((near - ray.o[k]) * ray.inv[k], tn)  # NaN first: dropped (see _box_pair)
            tf = _smin((far - ray.o[k]) * ray.inv[k], tf)
        hits.append(tn <= tf * BOX_FAR_SCALE)
        tns.append(tn)
    return hits, tns


def _wide_boxes_octant(T: _Types, box, ray: _Ray, node, tmax, w: int, active):
    """``_wide_boxes`` gathering each axis's near and far planes directly: the plane's
    offset comes from the ray's direction sign, so the per-slot selects go away."""
    return _octant_tests(ray, tmax, _octant_planes(T, box, ray.neg, node, w, active), w)


def _octant_planes(T: _Types, box, neg: list, node, w: int, active) -> list:
    """[(near, far) per axis], each a list of the ``w`` slots' planes: the planes a ray
    with direction signs ``neg`` enters and leaves each child box by."""
    base, half = (3 * w) * node, w // 2
    out = []
    for k in range(3):
        near_off = dr.select(neg[k], (k + 3) * half, k * half)
        far_off = dr.select(neg[k], k * half, (k + 3) * half)
        near, far = [], []
        for q in range(half):
            near += _split64(T, dr.gather(T.UInt64, box, base + near_off + q, active))
            far += _split64(T, dr.gather(T.UInt64, box, base + far_off + q, active))
        out.append((near, far))
    return out


def _octant_tests(ray: _Ray, tmax, planes: list, w: int):
    """(hit, tnear) of the ``w`` slots from ``_octant_planes`` fetched for ``ray``'s signs."""
    hits, tns = None, None
    for k, (near, far) in enumerate(planes):
        tn_k = [(x - ray.o[k]) * ray.inv[k] for x in near]
        tf_k = [(x - ray.o[k]) * ray.inv[k] for x in far]
        if tns is None:  # NaN (0*inf) first, so the select-based min/max drop it
            tns = [_smax(a, ray.tmin) for a in tn_k]
            hits = [_smin(b, tmax) for b in tf_k]
        else:
            tns = [_smax(a, tn) for a, tn in zip(tn_k, tns, strict=True)]
            hits = [_smin(b, tf) for b, tf in zip(tf_k, hits, strict=True)]
    hits = [tn <= tf * BOX_FAR_SCALE for tn, tf in zip(tns, hits, strict=True)]
    return hits, tns


def _q_record(T: _Types, nq, node, w: int, active) -> tuple:
    """The words of 8-bit ``node`` (``wide.quantise_dr``): (origin xyz, per-axis scale
    ``2^e``, the plane words as UInt64); ``wide.q_words(w)`` gathers."""
    from .wide import q_words

    word = _words(T, nq, q_words(w), node, "q", active)
    h0, h1 = word(0), word(1)
    ox, oy = _split64(T, h0)
    org = (ox, oy, dr.reinterpret_array(T.Float, T.UInt32(h1 & 0xFFFFFFFF)))
    bexp = T.UInt32(h1 >> 32)
    scale = [dr.reinterpret_array(T.Float, ((bexp >> (8 * k)) & 0xFF) << 23) for k in range(3)]
    return org, scale, [word(2 + i) for i in range(6 * w // 8)]


def _wide_boxes_q(T: _Types, nq, ray: _Ray, node, tmax, w: int, active):
    """``_wide_boxes`` on a quantised node: each plane decoded, then the float test."""
    org, scale, words = _q_record(T, nq, node, w, active)

    def plane(p, j):
        b = p * w + j
        q = T.UInt32(words[b // 8] >> (8 * (b % 8))) & 0xFF
        return org[p % 3] + T.Float(q) * scale[p % 3]  # q*scale exact: as in wide.quantise_dr

    return _slab_tests(ray, tmax, w, plane)


def _wide_boxes_qr(T: _Types, nq, ray: _Ray, node, tmax, w: int, active):
    """``_wide_boxes_q`` with the slabs in the ray's frame (Ylitie et al. 2017): per
    axis, ``t = q * a + b`` with ``a = 2^e / d`` and ``b = (origin - o) / d``, one FMA
    per plane instead of decoding the plane and then subtracting and scaling. Near and
    far planes are picked per axis on the 32-bit words of four bytes (``neg``), not per
    plane (``_q_planes``; ``_q_tests`` has the bound that keeps it conservative)."""
    return _q_tests(ray, tmax, _q_planes(T, nq, ray.neg, node, w, active), w)


def _q_planes(T: _Types, nq, neg: list, node, w: int, active) -> list:
    """[(origin, scale, near q's, far q's) per axis] of 8-bit ``node`` for a ray with
    direction signs ``neg``: the q's as Floats, one per slot (what rays of one packet
    share, ``packets``)."""
    org, scale, pairs = _q_record(T, nq, node, w, active)
    words = []  # the planes' bytes as UInt32, four slots each
    for x in pairs:
        words += [T.UInt32(x & 0xFFFFFFFF), T.UInt32(x >> 32)]
    per, out = w // 4, []  # UInt32 words per plane
    for k in range(3):
        lo, hi = words[k * per : (k + 1) * per], words[(k + 3) * per : (k + 4) * per]
        near = [dr.select(neg[k], b, a) for a, b in zip(lo, hi, strict=True)]
        far = [dr.select(neg[k], a, b) for a, b in zip(lo, hi, strict=True)]
        qs = [[T.Float((x[j // 4] >> (8 * (j % 4))) & 0xFF) for j in range(w)] for x in (near, far)]
        out.append((org[k], scale[k], *qs))
    return out


def _q_tests(ray: _Ray, tmax, planes: list, w: int):
    """(hit, tnear) of the ``w`` slots from ``_q_planes``. ``b`` carries the
    subtraction's rounding, which can be large next to a small ``t`` (the ray's origin
    near a plane of a large node): each axis's near and far offsets are moved apart by a
    bound on it (``_GAMMA3 * (|b| + |plane| / |d|)``), so the test stays conservative;
    the FMA's own rounding is relative, as in the float test, and ``BOX_FAR_SCALE``
    covers it."""
    tns, tfs = [ray.tmin] * w, [tmax] * w
    for k, (org, s, qn, qf) in enumerate(planes):
        a = s * ray.inv[k]
        b = (org - ray.o[k]) * ray.inv[k]
        err = _GAMMA3 * (dr.abs(b) + dr.abs(ray.inv[k]) * dr.fma(s, 255.0, dr.abs(org)))
        bn, bf = b - err, b + err
        for j in range(w):
            tns[j] = _smax(dr.fma(qn[j], a, bn), tns[j])  # NaN (0*inf) first: dropped
            tfs[j] = _smin(dr.fma(qf[j], a, bf), tfs[j])
    hits = [tn <= tf * BOX_FAR_SCALE for tn, tf in zip(tns, tfs, strict=True)]
    return hits, tns


def _wide_triangle(T: _Types, tri, ray: _Ray, ref, tmax, active):
    """Watertight test of reference ``ref`` from its five packed UInt64 (see ``wide``)."""
    return _tri_test(T, ray, _tri_words(T, tri, ref, active), tmax, active)


def _tri_words(T: _Types, tri, ref, active) -> list:
    """The nine vertex coordinates of reference ``ref`` (and a pad), as ten Floats."""
    f = []
    for q in range(5):
        f += _split64(T, dr.gather(T.UInt64, tri, 5 * ref + q, active))
    return f


def _tri_test(T: _Types, ray: _Ray, f: list, tmax, active):
    """``_woop`` on the coordinates of ``_tri_words``, permuted to the ray's axes."""
    q = [[_pick(f[3 * j : 3 * j + 3], ray.k[i]) for i in range(3)] for j in range(3)]
    return _woop(T, ray, q, tmax, active)


def _words(T: _Types, arr, size: int, node, field: str, active) -> Callable:
    """``word(i)``: UInt64 ``i`` of ``node``'s ``size``-word record in ``arr``, a gather
    per lane, or, where ``node`` is a ``_Root`` (the root's, or a depth-1 node's picked
    per lane), its ``field``."""
    if isinstance(node, _Root):
        return getattr(node, field).__getitem__
    return lambda i: dr.gather(T.UInt64, arr, size * node + i, active)


@dataclass
class _Root:
    """The words of a top node (wide node 0, or an inner child of it) that a root or
    depth-1 visit reads (``wide.top_words``), each a width-1 array of the loop's types
    (or, picked per lane, ``pick``'s selects): ``q`` the 8-bit record, ``box`` the float
    planes, ``kids`` the ``W`` child references."""

    q: tuple
    box: tuple
    kids: tuple

    @staticmethod
    def of(T: _Types, words: tuple) -> _Root:
        """From ``wide.top_words``'s (record, planes, references)."""
        from .wide import top_words_as

        return _Root(*top_words_as(words, T.UInt64))

    @staticmethod
    def pick(level1: list, cur) -> _Root:
        """The words of node ``cur``, one of ``level1``'s (index, ``_Root``), per lane:
        a chain of selects, no load."""
        picks = [cur == i for i, _ in level1[:-1]]

        def field(name: str) -> tuple:
            cols = [getattr(r, name) for _, r in level1]
            out = []
            for j in range(len(cols[0])):
                v = cols[-1][j]
                for m, c in zip(reversed(picks), reversed(cols[:-1]), strict=True):
                    v = dr.select(m, c[j], v)
                out.append(v)
            return tuple(out)

        return _Root(field("q"), field("box"), field("kids"))


class _WideData:
    """The arrays of a ``WideBvh`` as one backend's types, and the traversal's static
    parameters (``leaves_first``: see ``_node_step``)."""

    def __init__(self, T: _Types, wb, any_hit: bool = False, persistent: bool = False,
                 packets: bool = False, extra_slots: int = 0) -> None:  # fmt: skip
        from .wide import COUNT_SHIFT

        # The root visit's words (``_root_visit``) under ``OPTS["root"] = "broadcast"``;
        # a tree made without them (``WideBvh.root`` left empty) visits it like any node.
        self.root = _Root.of(T, wb.root) if OPTS["root"] == "broadcast" and wb.root[2] else None
        # The depth-1 visit's (``_level1_visit``), under the root visit only.
        on1 = self.root is not None and OPTS["level1"] == "select"
        self.level1 = [(T.UInt32(i), _Root.of(T, r)) for i, r in wb.level1] if on1 else []
        self.w = wb.width
        # Rounded up to a power of two: the size is part of the kernel, so an exact size
        # per tree would compile a new traversal kernel for almost every scene.
        # ``extra_slots``: entries a ray starts with beyond the root's (``entry``).
        self.stack_size = max(16, 1 << (wb.stack_bound + extra_slots).bit_length())
        if self.stack_size > MAX_WIDE_STACK:
            raise ValueError(
                f"wide BVH needs a stack of {self.stack_size} > {MAX_WIDE_STACK} entries"
            )
        self.box, self.child = T.UInt64(wb.node_box), T.UInt32(wb.node_child)
        self.tri = T.UInt64(wb.tri)
        self.child64 = T.UInt64(wb.child64)
        # "1" (the default): every loop reads the 8-bit nodes where the tree has them;
        # "auto": persistent lanes only. With the box test in the ray's frame (and in
        # the packet loop, decoded once per lane) they won on every ray set measured,
        # kitchen's random rays level (docs/levers.md).
        use_q = wb.node_q is not None and reads_8bit(persistent)
        self.nq = T.UInt64(wb.node_q) if use_q else None
        self.count_shift = COUNT_SHIFT
        self.any_hit = any_hit
        self.leaves_first = any_hit and OPTS["any_order"] == "leaves"
        self.leaves = 2 if OPTS["leaves"] == "2" else 1  # per while-while round
        # Closest hit: stack entries carry their entry distance (``new_stack``), so a
        # lane skips a node that a later hit has put out of reach (``_culled``). Under
        # ``OPTS["cull"] = "plain"`` (the default) in the plain loop only: in persistent
        # lanes and packets the wider stack and the extra selects cost more than the
        # skipped visits save (docs/levers.md).
        mode = OPTS["cull"]
        loop = "persistent" if persistent else "packets" if packets else "plain"
        culls = mode == "1" or (mode == "plain" and loop == "plain")
        self.cull = not any_hit and culls and OPTS["pop"] == "early"


def reads_8bit(persistent: bool) -> bool:
    """Whether a loop (persistent lanes or not) reads a tree's 8-bit nodes, where it has
    them, under ``OPTS["quantised"]``: "1" every loop, "auto" persistent lanes only."""
    mode = OPTS["quantised"]
    return mode == "1" or (mode == "auto" and persistent)


def _wide_types(wb, o) -> _Types:
    Float = type(o[0]) if dr.is_array_v(o[0]) else dr.float32_array_t(type(wb.node_child))
    T = _Types(Float)
    T.UInt64 = dr.uint64_array_t(Float)
    return T


def _node_step(T: _Types, wd: _WideData, ray: _Ray, st: list, counters: bool, in_node, top=None,
               empty: bool = False):  # fmt: skip
    """One wide node visit of lanes ``in_node``; ``st`` = [cur, sp, stack, tc, te, t, nn,
    nb], updated in place. A lane that reaches a leaf loads its triangle range and pops
    its next node in the same step. ``top``: the words of every lane's node, a
    ``_Root`` (``_root_visit``, ``_level1_visit``), read instead of gathered; ``empty``:
    the lanes' stacks are empty (the root visit), so there is no top entry to read."""
    from .wide import EMPTY

    cur, sp, stack, tc, te, t, nn, nb, *pend = st
    w = wd.w
    if empty and OPTS["pop"] == "early" and OPTS["root_tops"] == "none":
        # Each stack read costs Dr.Jit's test for a packet-uniform index (two horizontal
        # reductions and a branch) even where its mask is all false.
        tops = [T.UInt32(NONE) + dr.zeros(T.UInt32, dr.width(cur))] * 2
        tops += [dr.full(T.Float, dr.inf, dr.width(cur))] * 2 if wd.cull else []
    else:
        tops = _early_tops(T, wd, stack, sp, in_node)
    culled = _culled(cur, stack[1], t, in_node) if wd.cull and top is None else None
    if culled is not None:
        in_node = in_node & ~culled
    inner = in_node & ((cur & LEAF_BIT) == 0)
    node, fetch = (top, True) if top is not None else (cur, inner)
    if top is not None and (wd.nq is None or OPTS["top_box"] == "float"):
        # The top nodes' float planes are width-1 words like their 8-bit ones, so the
        # exact boxes cost no gather. An 8-bit box is at least a quantum thick: a ray
        # leaving a wall or floor that sits near the root starts inside that wall's box
        # and tests its triangles, where the flat float box misses it (Cornell box,
        # diffuse rays: 3.85 -> 2.71 triangle tests a ray).
        hits, tns = _wide_boxes_all(T, wd.box, ray, node, t, w, fetch)
    elif wd.nq is not None and OPTS["qdecode"] == "ray":
        hits, tns = _wide_boxes_qr(T, wd.nq, ray, node, t, w, fetch)
    elif wd.nq is not None:
        hits, tns = _wide_boxes_q(T, wd.nq, ray, node, t, w, fetch)
    else:
        hits, tns = _wide_boxes(T, wd.box, ray, node, t, w, fetch)
    kids = _wide_kids(T, wd, node, fetch)
    hits = [h & (c != EMPTY) for h, c in zip(hits, kids, strict=True)]
    if counters:
        nn = dr.select(inner, nn + 1, nn)
        for c in kids:  # every non-empty slot of a visited node is one box test
            nb = dr.select(inner & (c != EMPTY), nb + 1, nb)
    keys = [dr.select(h, tn, dr.inf) for h, tn in zip(hits, tns, strict=True)]
    st[:] = [cur, sp, stack, tc, te, t, nn, nb, *pend]
    _descend(T, wd, st, in_node, inner, hits, keys, kids, tops)
    if culled is not None:
        _skip_culled(st, culled, tops)


def _wide_kids(T: _Types, wd: _WideData, node, fetch) -> list:
    """The ``w`` child references of wide ``node`` (``EMPTY`` for an unused slot)."""
    if isinstance(node, _Root):
        return list(node.kids)
    if OPTS["child64"] == "0":
        return [dr.gather(T.UInt32, wd.child, wd.w * node + j, fetch) for j in range(wd.w)]
    kids = []
    for j in range(wd.w // 2):
        pair = dr.gather(T.UInt64, wd.child64, (wd.w // 2) * node + j, fetch)
        kids += [T.UInt32(pair & 0xFFFFFFFF), T.UInt32(pair >> 32)]
    return kids


def _descend(
    T: _Types, wd: _WideData, st: list, in_node, inner, hits, keys, kids, tops=None
) -> None:
    """The rest of a node visit once its children are tested: go to the nearest hit child
    (smallest ``keys``), push the other hit ones, pop where none is hit; a lane that
    reaches a leaf loads its triangle range and pops its next node. ``st`` as in
    ``_node_step``, updated in place."""
    cur, sp, stack, tc, te, t, nn, nb, *pend = st
    w = wd.w
    # Nearest first: sort (key, child) with misses last, push all but the nearest
    # far-to-near, so the stack pops them in order of distance.
    if wd.leaves_first:
        # Any hit: leaf children before inner ones. A leaf is one cheap visit that may end
        # the ray, and a leaf high in the tree holds triangles too large to go deeper,
        # the likeliest occluders (museum-composite random rays: any hit 4x faster).
        is_leaf = [h & ((c & LEAF_BIT) != 0) for h, c in zip(hits, kids, strict=True)]
        keys = [dr.select(f, -dr.inf, k) for f, k in zip(is_leaf, keys, strict=True)]
    nhit = nearest_first(T, hits, keys, kids, w)
    if wd.cull:
        stack, curd = stack
        stack = _push(wd, stack, [_entry(T, c, k) for c, k in zip(kids, keys, strict=True)],
                      sp, nhit, inner)  # fmt: skip
    else:
        stack = _push(wd, stack, kids, sp, nhit, inner)
    sp_in = sp  # before this visit's pushes and pops (``_reach_pop``)
    sp = dr.select(inner & (nhit > 1), sp + nhit - 1, sp)
    if tops is None:
        popped, sp = _pop(T, stack, sp, inner & (nhit == 0), wd.stack_size)
        cur = dr.select(inner, dr.select(nhit > 0, kids[0], popped), cur)
    else:
        # The stack's two top entries were read before this visit: every pop below is
        # a select, so no stack load waits on the node's box tests.
        top1, top2, *dist = tops
        nxt = dr.select(inner & (nhit > 1), kids[1], top1)
        nxt = dr.select(inner & (nhit == 0), top2, nxt)
        sp = dr.select(inner & (nhit == 0) & (sp > 0), sp - 1, sp)
        cur = dr.select(inner, dr.select(nhit > 0, kids[0], top1), cur)
        if wd.cull:  # the same selects on the entries' distances
            nxtd = dr.select(inner & (nhit > 1), keys[1], dist[0])
            nxtd = dr.select(inner & (nhit == 0), dist[1], nxtd)
            curd = dr.select(inner, dr.select(nhit > 0, keys[0], dist[0]), curd)
            # A lane with no hit child pops as a culled one does (``_reach_pop``): past
            # a top entry already out of reach to the second, which the next step tests
            # in turn, leaf or not.
            pops = inner & (nhit == 0)
            pc, pd, psp, past = _reach_pop(tops, sp_in, t)
            cur, curd, sp = (dr.select(pops, a, b) for a, b in ((pc, cur), (pd, curd), (psp, sp)))
            past = pops & past
    leaf = in_node & (cur != NONE) & ((cur & LEAF_BIT) != 0)
    if wd.cull:
        leaf = leaf & ~past
    load = leaf
    if pend:  # two leaves per round: a lane that already holds one postpones this one
        load = leaf & (tc >= te)
        pend = [dr.select(leaf & ~load, cur, pend[0])]
    tc, te = _leaf_range(wd, cur, load, tc, te)
    if tops is None:
        popped, sp = _pop(T, stack, sp, leaf, wd.stack_size)
    else:
        popped = nxt
        sp = dr.select(leaf & (sp > 0), sp - 1, sp)
    if wd.cull:
        stack = (stack, dr.select(leaf, nxtd, curd))
    st[:] = [dr.select(leaf, popped, cur), sp, stack, tc, te, t, nn, nb, *pend]


def nearest_first(T: _Types, hits: list, keys: list, kids: list, w: int):
    """Sort the ``w`` slots' ``keys`` (entry distances, inf for a miss) and ``kids``
    together, nearest first, in place (``_NETWORKS``); returns the number of ``hits``."""
    for a, b in _NETWORKS[w]:
        swap = keys[b] < keys[a]
        keys[a], keys[b] = dr.select(swap, keys[b], keys[a]), dr.select(swap, keys[a], keys[b])
        kids[a], kids[b] = dr.select(swap, kids[b], kids[a]), dr.select(swap, kids[a], kids[b])
    nhit = dr.zeros(T.UInt32, dr.width(hits[0]))
    for h in hits:
        nhit = dr.select(h, nhit + 1, nhit)
    return nhit


def _push(wd: _WideData, stack, kids, sp, nhit, inner):
    """Push the hit children 1..nhit-1 of lanes ``inner`` far to near (``kids`` sorted
    nearest first); returns the stack.

    Under ``OPTS["push"] = "branch"`` (the default) the writes sit in a symbolic ``if``
    that a packet skips when none of its lanes pushes: each write is a 16-lane scatter,
    which the masked form issues at every visit, with or without lanes to write (5.7% of
    museum-composite's camera any-hit kernel after its three scatters, a perf profile),
    and many visits push nothing (one hit child, or a leaf reached). Kernel-history
    sums, two processes: camera rays closest hit kitchen 67.5 -> 59.7 and 70.1 -> 62.3
    ms, museum-composite 62.1 -> 58.2; museum-composite camera any hit 5.9 -> 5.4;
    incoherent rays level (docs/levers.md)."""

    def write(stack):
        for j in range(1, wd.w):
            stack.write(kids[j], _slot(sp + nhit - 1 - j, wd.stack_size), inner & (nhit > j))
        return (stack,)

    if OPTS["push"] == "masked":
        return write(stack)[0]
    return dr.if_stmt((stack,), inner & (nhit > 1), write, lambda s: (s,), label="trbvh_push")[0]


def new_stack(T: _Types, wd: _WideData, n: int):
    """A lane's traversal stack, the loop state's ``stack`` slot: a ``dr.Local`` of node
    references, or, where ``wd.cull``, (``dr.Local`` of UInt64 reference | entry distance
    << 32, the distance of ``cur``), so pops can skip entries beyond the lane's ``t``.

    Why: a closest-hit ray pushes every box it enters, and once it hits a triangle many
    of them lie beyond that hit. Each such pop used to cost a node visit whose boxes all
    miss, or a leaf's triangle tests (a numpy simulation of our nearest-first order,
    1,500 rays: kitchen random rays 2.3 such pops per ray beside 6.2 node visits,
    museum-composite 3.4 beside 13.8)."""
    if not wd.cull:
        return dr.alloc_local(T.UInt32, wd.stack_size)
    return dr.alloc_local(T.UInt64, wd.stack_size), dr.zeros(T.Float, n)


def _entry(T: _Types, ref, dist):
    """A stack entry of ``new_stack``'s culling form: ``ref`` | ``dist``'s bits << 32."""
    return T.UInt64(ref) | (T.UInt64(dr.reinterpret_array(T.UInt32, dist)) << 32)


def _culled(cur, curd, t, in_node):
    """Lanes ``in_node`` whose ``cur`` was entered (at ``curd``) beyond their ``t``: none
    of its triangles can be nearer than the hit already found. The root (node 0) is never
    culled, which also covers a persistent lane's fresh ray (its ``cur`` distance is left
    from the ray before)."""
    return in_node & (cur != 0) & (cur != NONE) & (curd > t * CULL_SCALE)


def _reach_pop(tops: list, sp, t) -> tuple:
    """The pop of a lane under culling, from its stack's two top entries (``_tops``) and
    ``sp`` before the pop: the top entry if it is within reach of ``t``, else the second
    (NONE on an empty stack), which the next step tests in turn, so a run of out-of-reach
    entries costs one step per two. Returns (cur, its distance, sp, took the second)."""
    top1, top2, d1, d2 = tops
    take1 = (top1 != NONE) & (d1 <= t * CULL_SCALE)
    down = dr.select(take1, sp - 1, dr.select(sp >= 2, sp - 2, 0))
    return dr.select(take1, top1, top2), dr.select(take1, d1, d2), down, ~take1


def _skip_culled(st: list, culled, tops: list) -> None:
    """Pop lanes ``culled`` past their ``cur`` (``_reach_pop``). ``st`` as in
    ``_node_step``, updated in place."""
    cur, sp, (stack, curd), t = st[0], st[1], st[2], st[5]
    pc, pd, psp, _ = _reach_pop(tops, sp, t)
    st[:3] = [dr.select(culled, pc, cur), dr.select(culled, psp, sp),
              (stack, dr.select(culled, pd, curd))]  # fmt: skip


def _early_tops(T: _Types, wd: _WideData, stack, sp, mask):
    """``_tops`` at the start of a node visit when ``OPTS["pop"]`` is "early", else None
    (``_descend`` then pops after the box tests)."""
    return _tops(T, wd, stack, sp, mask) if OPTS["pop"] == "early" else None


def _tops(T: _Types, wd: _WideData, stack, sp, mask):
    """The stack's top and second entries (NONE where absent), read where ``mask``; where
    ``wd.cull``, their entry distances follow (inf where absent)."""
    local = stack[0] if wd.cull else stack
    out, dist = [], []
    for depth in (1, 2):
        has = mask & (sp >= depth)
        val = local.read(_slot(sp - depth, wd.stack_size), has)
        if wd.cull:
            dist.append(dr.select(has, dr.reinterpret_array(T.Float, T.UInt32(val >> 32)), dr.inf))
            val = T.UInt32(val & 0xFFFFFFFF)
        out.append(dr.select(has, val, T.UInt32(NONE)))
    return out + dist


def _leaf_range(wd: _WideData, leaf, mask, tc, te):
    """(first, end) of leaf reference ``leaf`` where ``mask``, else (tc, te)."""
    first = leaf & ((1 << wd.count_shift) - 1)
    end = first + ((leaf >> wd.count_shift) & 0xF) + 1
    return dr.select(mask, first, tc), dr.select(mask, end, te)


def _tri_step(T: _Types, wd: _WideData, ray: _Ray, st: list, counters: bool):
    """One triangle test of every lane with a pending reference; ``st`` = [tc, te, t,
    ref, u, v, nt], updated in place."""
    tc, te, t, ref, u, v, nt, *pend = st
    tri_on = tc < te
    hit, th, uh, vh = _wide_triangle(T, wd.tri, ray, tc, t, tri_on)
    if counters:
        nt = dr.select(tri_on, nt + 1, nt)
    t, ref = dr.select(hit, th, t), dr.select(hit, tc, ref)
    u, v = dr.select(hit, uh, u), dr.select(hit, vh, v)
    tc = dr.select(tri_on, tc + 1, tc)
    if pend:  # the first leaf is done: the postponed one is next
        refill = (tc >= te) & (pend[0] != NONE)
        tc, te = _leaf_range(wd, pend[0], refill, tc, te)
        pend = [dr.select(refill, NONE, pend[0])]
    st[:] = [tc, te, t, ref, u, v, nt, *pend]


def _leaf_rounds(T, wd, ray, st, any_hit: bool, counters: bool):
    """One while-while round (Aila & Laine 2009) on ``st`` = [cur, sp, stack, tc, te, t,
    ref, u, v, nn, nb, nt, ni]: nodes until every lane of the packet holds a leaf (or is
    done), then triangles until every lane has finished its leaf; each inner trip
    executes only its own phase's code."""
    cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni = st
    # Two leaves per round (``wd.leaves``): lanes holding one leaf go on to the next, so
    # a packet's triangle phase starts with fewer idle lanes; ``pend`` holds the second
    # (NONE again when the round ends).
    pend = [cur | NONE] if wd.leaves == 2 else []

    def ncond(cur, sp, stack, tc, te, t, ref, nn, nb, ni, *pend):
        room = (tc >= te) | (pend[0] == NONE) if pend else tc >= te
        return _unhit(room & (cur != NONE), ref, any_hit)

    def nbody(cur, sp, stack, tc, te, t, ref, nn, nb, ni, *pend):
        s = [cur, sp, stack, tc, te, t, nn, nb, *pend]
        on = ncond(cur, sp, stack, tc, te, t, ref, nn, nb, ni, *pend)
        _node_step(T, wd, ray, s, counters, on)
        cur, sp, stack, tc, te, t, nn, nb, *pend = s
        return cur, sp, stack, tc, te, t, ref, nn, nb, ni + 1 if counters else ni, *pend

    cur, sp, stack, tc, te, t, ref, nn, nb, ni, *pend = dr.while_loop(
        (cur, sp, stack, tc, te, t, ref, nn, nb, ni, *pend), ncond, nbody, label="trbvh_nodes"
    )

    def tcond(tc, te, t, ref, u, v, nt, ni, *pend):
        return _unhit(tc < te, ref, any_hit)

    def tbody(tc, te, t, ref, u, v, nt, ni, *pend):
        s = [tc, te, t, ref, u, v, nt, *pend]
        _tri_step(T, wd, ray, s, counters)
        return (*s[:7], ni + 1 if counters else ni, *s[7:])

    tc, te, t, ref, u, v, nt, ni, *pend = dr.while_loop(
        (tc, te, t, ref, u, v, nt, ni, *pend), tcond, tbody, label="trbvh_tris"
    )
    st[:] = [cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni]


def _combined_step(T, wd, ray, st: list, counters: bool) -> None:
    """One trip of the combined loop on ``st`` (as in ``_leaf_rounds``), updated in place:
    one triangle test for lanes with one pending, then a node step for lanes without
    (a lane that finishes its leaf goes on in the same trip). Each lane takes the same
    steps in the same order as node-first trips would (``OPTS["step_order"] = "node"``),
    grouped differently: a trip's triangle and node addresses now both come from the
    trip before, so the core overlaps their cache misses, where node-first made the
    triangle loads wait for the node visit's tests and sort (persistent lanes, diffuse
    and random rays: closest hit 1.0-1.15x, docs/levers.md)."""
    cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni = st
    tri_first = OPTS["step_order"] == "tri"
    if tri_first:
        s = [tc, te, t, ref, u, v, nt]
        _tri_step(T, wd, ray, s, counters)
        tc, te, t, ref, u, v, nt = s
    s = [cur, sp, stack, tc, te, t, nn, nb]
    # Any hit: a lane whose triangle just hit is done (it would have left the loop).
    _node_step(T, wd, ray, s, counters, _unhit((tc >= te) & (cur != NONE), ref, wd.any_hit))
    cur, sp, stack, tc, te, t, nn, nb = s
    if not tri_first:
        s = [tc, te, t, ref, u, v, nt]
        _tri_step(T, wd, ray, s, counters)
        tc, te, t, ref, u, v, nt = s
    st[:] = [cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni + 1 if counters else ni]


def _root_visit(T: _Types, wd: _WideData, ray: _Ray, st: list, counters: bool) -> None:
    """The first node step of lanes still at the root (wide node 0), in a symbolic ``if``
    that packets skip once past it; ``st`` as in ``_leaf_rounds``, updated in place.

    Why a step of its own: every lane of a packet starts at the root, so its words can
    be width-1 arrays read once per tree (``wide.top_words``), which a loop reads with
    broadcast loads instead of 16-lane gathers. Camera rays, any hit, kernel times
    (``trbvh bench-levers SCENE "" root=gather --sets primary --repeat 11 --clock
    kernels``): museum-composite (one node and 0.9 triangles a ray) 6.7 -> 5.1 ms, the
    Cornell box 8.8 -> 8.1; incoherent rays and the rays of shared occluders level
    (docs/levers.md). The switch's first form gathered the words at a literal
    address, which Dr.Jit turns into broadcasts only outside a ``dr.freeze`` recording:
    replayed, it changed nothing, and it was off by default."""
    _top_visit(T, wd, ray, st, counters, st[0] == 0, lambda cur: wd.root, "trbvh_root",
               empty=True)  # fmt: skip


def _level1_visit(T: _Types, wd: _WideData, ray: _Ray, st: list, counters: bool) -> None:
    """The node step of lanes at a depth-1 node (an inner child of the root), with no
    triangle pending, in a symbolic ``if`` that packets skip when none is; ``st`` as in
    ``_leaf_rounds``, updated in place.

    Why: right after the root visit nearly every lane of a packet sits at one of the
    root's at most ``W`` inner children, so the words of its node can be picked among
    theirs (``WideBvh.level1``, width-1 arrays) by selects, where a node read is a
    16-lane gather per word."""
    cur, tc, te, ref = st[0], st[3], st[4], st[6]
    at1 = cur == wd.level1[0][0]
    for i, _ in wd.level1[1:]:
        at1 |= cur == i
    on = _unhit(at1 & (tc >= te), ref, wd.any_hit)
    if wd.cull:  # left to the next node step, which skips it
        on = on & ~_culled(cur, st[2][1], st[5], on)
    _top_visit(T, wd, ray, st, counters, on, lambda cur: _Root.pick(wd.level1, cur), "trbvh_level1")


def _top_visit(T: _Types, wd: _WideData, ray: _Ray, st: list, counters: bool, on, top: Callable,
               label: str, empty: bool = False) -> None:  # fmt: skip
    """The node step of lanes ``on`` with their node's words ``top(cur)`` (a ``_Root``),
    in a symbolic ``if`` that packets skip when no lane is on (``_root_visit``,
    ``_level1_visit``); ``st`` as in ``_leaf_rounds``, updated in place."""
    cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni = st

    def visit(cur, sp, stack, tc, te, t, nn, nb, ni):
        s = [cur, sp, stack, tc, te, t, nn, nb]
        _node_step(T, wd, ray, s, counters, on, top=top(cur), empty=empty)
        return (*s, ni + 1 if counters else ni)

    def skip(cur, sp, stack, tc, te, t, nn, nb, ni):
        return cur, sp, stack, tc, te, t, nn, nb, ni

    cur, sp, stack, tc, te, t, nn, nb, ni = dr.if_stmt(
        (cur, sp, stack, tc, te, t, nn, nb, ni), on, visit, skip, label=label
    )
    st[:] = [cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni]


def _traverse_wide(wb, o, d, tmin, tmax, any_hit: bool, counters: bool, active=True,
                   lists: bool = False):  # fmt: skip
    """The per-ray loop on wide ``wb``; ``lists``: each ray starts from its group's entry
    list (``entry``) instead of the root."""
    T = _wide_types(wb, o)
    wd = _WideData(T, wb, any_hit, extra_slots=_late("entry").extra_slots(lists))
    n = dr.width((o, d, tmin, tmax))
    ray = _Ray(T, o, d, tmin, adaptive=adaptive_scaling(wb))
    t0 = T.Float(tmax) + dr.zeros(T.Float, n)
    ok = _ray_ok(T, ray, d, t0, active)
    zero = dr.zeros(T.UInt32, n)  # per-lane zero (the dr.Local literal trap)
    cur, sp, stack = dr.select(ok, zero, NONE), zero, new_stack(T, wd, n)  # the root: node 0
    if lists:
        cur, sp, stack = _late("entry").start(wb, T, wd, (o, d, tmin, tmax, active), n, ok, stack)
    state = (
        cur,
        sp,
        stack,
        zero,  # tri_cur
        zero,  # tri_end
        t0,  # t
        zero + NONE,  # ref of the closest hit
        dr.zeros(T.Float, n),  # u
        dr.zeros(T.Float, n),  # v
        zero,  # nodes
        zero,  # boxes
        zero,  # tris
        zero,  # iters
    )

    def cond(cur, sp, stack, tc, te, t, ref, u, v, nn, nb, nt, ni):
        return _alive(cur, tc, te, ref, any_hit)

    def body(*st):
        st = list(st)
        _combined_step(T, wd, ray, st, counters)
        return tuple(st)

    def body_ww(*st):
        st = list(st)
        if wd.root is not None:
            _root_visit(T, wd, ray, st, counters)
        if wd.level1:
            _level1_visit(T, wd, ray, st, counters)
        _leaf_rounds(T, wd, ray, st, any_hit, counters)
        return tuple(st)

    labels = ("cur", "sp", "stack", "tri_cur", "tri_end", "t", "ref", "u", "v", "nodes",
              "boxes", "tris", "iters")  # fmt: skip
    step = body_ww if OPTS["structure"] == "while_while" else body
    out = dr.while_loop(state, cond, step, labels=labels, label=f"trbvh_traverse_w{wd.w}")
    return T, out


COHERENCE_SAMPLE = 2048  # packets that packet_coherence reads (32K rays)
PACKET = 16  # lanes per LLVM vector with AVX-512 (what the coherence statistic groups)
COHERENT = 0.9


def packet_coherence(d) -> float:
    """Mean length of the mean unit direction of consecutive ``PACKET``-ray groups: 1 when
    the rays of a packet are parallel (camera rays), ~0 for random directions. Measured
    on at most ``COHERENCE_SAMPLE`` packets spread evenly over the rays: the query rules
    read it once or twice per call, and all packets of 1M rays took 2.7 ms, 5% of a
    conference camera-ray query."""
    packets = dr.width(d[0]) // PACKET
    if packets == 0:
        return 0.0
    if _replays(d):  # its 16 x 3 gathers took 0.4 ms per call to trace
        return float(_frozen(_coherence)(packets, d)[0])
    return float(_coherence(packets, d)[0])


def is_coherent(d, coherence: Callable[[], float] | None = None) -> bool:
    """Whether rays with directions ``d`` are coherent (``packet_coherence`` >=
    ``COHERENT``): the test the loop rules share, on ``coherence``'s cached read where a
    caller (``query_loop``) hands one down, else on a read of its own."""
    return (coherence or (lambda: packet_coherence(d)))() >= COHERENT


def _coherence(packets: int, d):
    """``packet_coherence`` of ``d`` (``packets``: its whole packets, a Python value, so
    a recording's key), as a 1-wide Float."""
    step = max(1, packets // COHERENCE_SAMPLE)
    Float = type(d[0])
    UInt32 = dr.uint32_array_t(Float)
    # One lane per packet, its 16 directions summed in registers: one kernel and one
    # reduction (block sums per axis took ~8 launches, 0.9 ms a read).
    first = dr.arange(UInt32, min(packets, COHERENCE_SAMPLE)) * (step * PACKET)
    m = [dr.zeros(Float, dr.width(first)) for _ in range(3)]
    for j in range(PACKET):
        u = [dr.gather(Float, d[k], first + j) for k in range(3)]
        inv = dr.rsqrt(dr.maximum(u[0] * u[0] + u[1] * u[1] + u[2] * u[2], 1e-30))
        m = [m[k] + u[k] * inv for k in range(3)]
    r = dr.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]) / PACKET
    return dr.mean(r)
