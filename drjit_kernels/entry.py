"""Entry lists: the top of the tree traversed once per group of coherent rays.

Multi-level ray tracing (Reshetov, Soupikov & Hurley 2005) in its simplest form. Camera
rays spend most of their node visits near the root, where the boxes are large and
overlap: on conference's camera rays 9 of a ray's 12 wide-node visits lie in the top four
levels (a numpy simulation of our nearest-first order, 2,400 rays). The ``GROUP``
consecutive rays of a group (neighbouring pixels in scanline order) share those visits'
outcome. So one lane per group walks the top ``DEPTH`` levels once with an *interval
ray* (the interval of the group's origins and of its reciprocal directions, a box test
that no ray of the group can pass where the interval fails), and writes the subtrees it
reaches, nearest first, to the group's entry list of at most ``SLOTS`` references. Each
ray then starts its own traversal with that list on its stack instead of the root.

Why the results are the per-ray loop's: a ray's hit lies in a triangle, inside every box
above it, so the ray passes through those boxes and the interval test, which bounds the
test of every ray of the group (with margins for float rounding: ``MARGIN``,
``T_MARGIN``), keeps them. A list entry's distance is the interval's entry distance, a
lower bound of every ray's, so the closest-hit loop's culling of entries beyond a hit
(``traverse._culled``) stays exact. A group whose rays' direction signs differ, or whose
reciprocal directions are not finite, starts at the root: its list is the root alone.

What it measured (camera rays, closest hit, 1M rays, kernel times, the per-ray and packet
loops; docs/levers.md): the lists cut wide-node visits per ray by 50-85% (conference
12.2 -> 3.0, kitchen 9.6 -> 3.4, museum-composite 3.8 -> 2.0), yet the traversal kernel
got only 0-30% faster, and the lists' own kernel (one lane per group: 16 rays' bounds,
then the walk) costs about what it saves: conference ~0.9x the time, kitchen level,
museum-composite 1.1-1.15x. The top levels' visits are the cheap ones (cache-resident,
and the root's and depth-1 nodes' words are read once per tree); the time goes to the
deeper nodes and the triangles. So ``OPTS["entry"]`` is "0" by default, a lever kept to
measure it again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import drjit as dr

from . import traverse as tv
from .layout import LEAF_BIT

# ``traverse.OPTS``: "entry_group" rays per group (consecutive in the batch),
# "entry_depth" levels the interval ray descends below the root at most, "entry_slots"
# entries of a group's list at most (a ray's stack grows by that less one).
# The interval test must keep every box that any ray of the group passes in float32:
# boxes grow by MARGIN of their coordinates' and the origins' magnitudes (covering the
# roundings of ``plane - origin``), and distances move out by T_MARGIN of themselves
# (the product's). Both are orders of magnitude above float32's 2^-24: a looser list
# only costs a visit, a tighter one could lose a hit.
MARGIN = 2.0**-16
T_MARGIN = 2.0**-18
_BIG_INV = 1e30  # reciprocal directions beyond this (|d| ~ 1e-30, or 0) start at the root


@dataclass(frozen=True)
class Params:
    """``GROUP``, ``DEPTH``, ``SLOTS`` of the module docstring."""

    group: int
    depth: int
    slots: int

    @staticmethod
    def of_opts() -> Params:
        o = tv.OPTS
        return Params(int(o["entry_group"]), int(o["entry_depth"]), int(o["entry_slots"]))


@dataclass
class EntryLists:
    """Per group ``g`` (rays ``GROUP*g ..``): ``count[g]`` entries ``refs[SLOTS*g + j]``
    (node or leaf references, nearest first) at interval entry distances ``dist``."""

    refs: Any
    dist: Any
    count: Any


def _ray_bounds(T, o, d, tmin, tmax, active, i, inside, n: int) -> tuple[list, list]:
    """Ray ``i``'s terms of the group bounds: (lo terms: o, 1/d, tmin; hi terms: o,
    1/d, tmax, bad, valid), neutral (+-inf, 0) where the ray is not valid."""
    oj = [tv.ray_input(T.Float, o[k], i, inside, n) for k in range(3)]
    dj = [tv.ray_input(T.Float, d[k], i, inside, n) for k in range(3)]
    t0, t1 = (tv.ray_input(T.Float, x, i, inside, n) for x in (tmin, tmax))
    ok = inside & tv.ray_valid(T, oj, dj, t0, t1, tv.ray_input(T.Bool, active, i, inside, n))
    inv = [1.0 / dj[k] for k in range(3)]
    bad = ok & (dr.abs(inv[0]) >= _BIG_INV)
    for k in (1, 2):
        bad |= ok & (dr.abs(inv[k]) >= _BIG_INV)
    lo = [dr.select(ok, x, dr.inf) for x in (*oj, *inv, t0)]
    hi = [dr.select(ok, x, -dr.inf) for x in (*oj, *inv, t1)]
    return lo, hi + [dr.select(bad, 1.0, 0.0), dr.select(ok, 1.0, 0.0)]


def group_bounds(T, o, d, tmin, tmax, active, n: int, group: int) -> tuple[list, list]:
    """Per group of ``group`` consecutive rays, (lo, hi): the minima of (o, 1/d, tmin)
    and the maxima of (o, 1/d, tmax, any bad 1/d, any valid ray) over its valid rays.
    One lane per group gathers its rays in turn: Dr.Jit's block reductions took ~1 ms
    per reduced array of 1M rays, 16 arrays here (one-off measurement)."""
    g = dr.arange(T.UInt32, (n + group - 1) // group) * group
    lo = hi = None
    for j in range(group):
        i = g + j
        a, b = _ray_bounds(T, o, d, tmin, tmax, active, i, i < n, n)
        lo = a if lo is None else [dr.minimum(x, y) for x, y in zip(lo, a, strict=True)]
        hi = b if hi is None else [dr.maximum(x, y) for x, y in zip(hi, b, strict=True)]
    return lo, hi


class _Frustum:
    """The interval ray of each group: origin bounds ``olo``/``ohi``, reciprocal direction
    bounds ``ilo``/``ihi``, the direction signs ``pos``, ``tlo``/``thi`` the bounds of the
    rays' [tmin, tmax], and ``usable``: some ray is valid and the interval is sound."""

    def __init__(self, lo: list, hi: list, scene_mag: float) -> None:
        """From the groups' (lo, hi) bounds (``group_bounds``)."""
        self.olo, self.ilo, self.tlo = lo[0:3], lo[3:6], lo[6]
        self.ohi, self.ihi, self.thi = hi[0:3], hi[3:6], hi[6]
        # Sound: some ray valid, none with a near-zero direction component, and one
        # direction sign per axis (the interval's reciprocals do not straddle zero).
        self.usable = (hi[8] > 0) & (hi[7] == 0)
        for k in range(3):
            self.usable &= (self.ilo[k] > 0) | (self.ihi[k] < 0)
        pos = [self.ilo[k] > 0 for k in range(3)]
        self.pos = pos
        # The origins each plane is measured from (``interval_boxes``): the farthest along
        # the direction for the near plane, the nearest for the far one.
        self.o_near = [dr.select(pos[k], self.ohi[k], self.olo[k]) for k in range(3)]
        self.o_far = [dr.select(pos[k], self.olo[k], self.ohi[k]) for k in range(3)]
        # ``plane - origin`` rounds by at most 2^-24 of |plane| + |origin|; MARGIN of
        # that times the largest |reciprocal| bounds its error in t, per axis.
        self.err = []
        for k in range(3):
            omag = dr.maximum(dr.abs(self.olo[k]), dr.abs(self.ohi[k]))
            imag = dr.maximum(dr.abs(self.ilo[k]), dr.abs(self.ihi[k]))
            self.err.append(MARGIN * (scene_mag + omag) * imag)


def interval_boxes(T, node_box, fr: _Frustum, node, w: int, active) -> tuple[list, list]:
    """The interval test of ``w``-wide ``node``'s child boxes (``wide`` layout, float
    planes): (hit per slot, entry distance per slot), conservative for every ray of the
    group (module docstring)."""
    planes = tv.all_planes(T, node_box, node, w, active)  # planes[p][c]
    hits, tns = [], []
    for c in range(w):
        tn, tf = fr.tlo, fr.thi
        for k in range(3):
            lo, hi = planes[k][c], planes[3 + k][c]
            # The nearest entry over the interval is (near plane - farthest origin) times
            # the smallest reciprocal where that difference is positive, the largest
            # where it is negative; likewise the farthest exit. With the near plane the
            # low one for a positive direction, the formula is the same for both signs.
            xn = dr.select(fr.pos[k], lo, hi) - fr.o_near[k]
            xf = dr.select(fr.pos[k], hi, lo) - fr.o_far[k]
            n0 = xn * dr.select(xn >= 0, fr.ilo[k], fr.ihi[k]) - fr.err[k]
            f1 = xf * dr.select(xf >= 0, fr.ihi[k], fr.ilo[k]) + fr.err[k]
            tn, tf = dr.maximum(tn, n0), dr.minimum(tf, f1)
        tn = tn - dr.abs(tn) * T_MARGIN
        tf = tf + dr.abs(tf) * T_MARGIN
        hits.append(active & (tn <= tf))  # NaN planes (empty slots) fail here too
        tns.append(tn)
    return hits, tns


def entry_lists(wb, T, o, d, tmin, tmax, active, n: int, par: Params) -> EntryLists:
    """The entry lists of the ``ceil(n / GROUP)`` groups of rays (``o``, ``d``, ``tmin``,
    ``tmax``, ``active``: the query's), one lane per group: a depth-first walk of the top
    ``DEPTH`` levels, nearest child first, that writes a subtree to the list where it stops
    (a leaf, depth ``DEPTH``, or a visit whose hit children would overflow ``SLOTS``
    entries with those still pending) and drops the children the interval misses."""
    mag = max(abs(x) for x in (*wb.bounds_lo, *wb.bounds_hi))
    lo, hi = group_bounds(T, o, d, tmin, tmax, active, n, par.group)
    return _walk(wb, T, _Frustum(lo, hi, mag), par)


def _walk(wb, T, fr: _Frustum, par: Params) -> EntryLists:
    """The depth-first walk of ``entry_lists`` for the groups of ``fr``, from the root."""
    from .wide import EMPTY

    depth, slots = par.depth, par.slots
    m = dr.width(fr.usable)
    w = wb.width
    stack_n = 1 + (w - 1) * depth
    refs = dr.full(T.UInt32, EMPTY, m * slots)
    dist = dr.zeros(T.Float, m * slots)
    zero = dr.zeros(T.UInt32, m)
    st_ref = dr.alloc_local(T.UInt32, stack_n)
    st_dep = dr.alloc_local(T.UInt32, stack_n)
    st_dist = dr.alloc_local(T.Float, stack_n)
    st_ref[0], st_dep[0], st_dist[0] = zero, zero, dr.zeros(T.Float, m)
    base = dr.arange(T.UInt32, m) * slots
    node_box, node_child = T.UInt64(wb.node_box), T.UInt32(wb.node_child)

    def cond(sp, count, *_):
        return sp > 0

    def body(sp, count, st_ref, st_dep, st_dist):
        sp = sp - 1
        node, dep, dd = st_ref[sp], st_dep[sp], st_dist[sp]
        cand = fr.usable & ((node & LEAF_BIT) == 0) & (dep < depth)
        hits, tns = interval_boxes(T, node_box, fr, node, w, cand)
        kids = [dr.gather(T.UInt32, node_child, w * node + c, cand) for c in range(w)]
        hits = [h & (c != EMPTY) for h, c in zip(hits, kids, strict=True)]
        keys = [dr.select(h, dr.maximum(tn, fr.tlo), dr.inf)
                for h, tn in zip(hits, tns, strict=True)]  # fmt: skip
        nhit = tv.nearest_first(T, hits, keys, kids, w)  # misses last
        expand = cand & (count + sp + nhit <= slots)
        emit = ~expand
        dr.scatter(refs, node, base + count, emit)
        dr.scatter(dist, dd, base + count, emit)
        count = dr.select(emit, count + 1, count)
        for j in range(w):  # far to near, so the nearest is popped first
            slot = sp + nhit - 1 - j
            on = expand & (nhit > j)
            st_ref.write(kids[j], slot, on)
            st_dep.write(dep + 1, slot, on)
            st_dist.write(keys[j], slot, on)
        sp = dr.select(expand, sp + nhit, sp)
        return (sp, count, st_ref, st_dep, st_dist)

    out = dr.while_loop(
        (zero + 1, zero, st_ref, st_dep, st_dist), cond, body,
        labels=("sp", "count", "st_ref", "st_dep", "st_dist"), label="trbvh_entry_lists",
    )  # fmt: skip
    count = out[1]
    dr.eval(refs, dist, count)
    return EntryLists(refs, dist, count)


def extra_slots(lists: bool) -> int:
    """Stack entries a ray may hold beyond a root start's (``traverse._WideData``): its
    list less the entry it starts at, where it starts from a list."""
    return Params.of_opts().slots - 1 if lists else 0


def start(wb, T, wd, rays: tuple, n: int, ok, stack, k: int = 1) -> tuple:
    """(cur, sp, stack) of the ``ceil(n / k)`` lanes of a loop (``k`` consecutive rays
    each: ``packets``) on ``wd`` (a ``traverse._WideData``), started from the entry
    lists of ``rays`` (o, d, tmin, tmax, active, ``n`` of them): ``cur`` the nearest
    entry (NONE where not ``ok``), the others pushed far to near so they pop nearest
    first, with their distances where ``wd.cull`` (``stack`` as ``traverse.new_stack``)."""
    par = Params.of_opts()  # groups hold whole lanes (checked by ``traverse.query_loop``)
    lists = entry_lists(wb, T, *rays, n, par)
    m = (n + k - 1) // k
    g = dr.arange(T.UInt32, m) * k // par.group
    cnt = dr.gather(T.UInt32, lists.count, g, ok)
    base = g * par.slots
    cur = dr.select(ok, dr.gather(T.UInt32, lists.refs, base, ok), tv.NONE)
    local = stack[0] if wd.cull else stack
    for j in range(1, par.slots):
        has = ok & (cnt > j)
        ref = dr.gather(T.UInt32, lists.refs, base + j, has)
        if wd.cull:
            ref = tv._entry(T, ref, dr.gather(T.Float, lists.dist, base + j, has))
        local.write(ref, tv._slot(cnt - 1 - j, wd.stack_size), has)
    sp = dr.select(ok, cnt - 1, 0)
    if wd.cull:
        return cur, sp, (local, dr.gather(T.Float, lists.dist, base, ok))
    return cur, sp, local


MIN_NODES = 4096  # as the packet loop's: small trees have few top levels to share


def use_entry(wb, d, any_hit: bool, counters: bool, coherence=None) -> bool:
    """Whether an evaluated query on wide ``wb`` starts its rays from entry lists (the
    "entry" loop of ``traverse.query_loop``). ``traverse.OPTS["entry"]``: "0" never,
    "1" always, "auto" for closest-hit queries on coherent rays (``traverse.is_coherent``)
    in trees of at least ``MIN_NODES`` wide nodes, without counters. Not any hit: its
    loops test leaf children first, and a list holds its leaves in distance order
    (museum-composite's camera rays, any hit, plain loop: 4.1 -> 47.3 ms under "1",
    docs/levers.md). Never inside symbolic loops: the lists
    are a kernel of their own, over groups of the batch's consecutive rays."""
    mode = tv.OPTS["entry"]
    if mode == "0" or dr.flag(dr.JitFlag.SymbolicScope):
        return False
    if mode == "1":
        return True
    if any_hit or counters or dr.flag(dr.JitFlag.FreezingScope) or dr.width(d[0]) < 4 * tv.PACKET:
        return False
    if wb.num_nodes < MIN_NODES:
        return False
    return tv.is_coherent(d, coherence)
