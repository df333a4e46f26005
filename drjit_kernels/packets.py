"""Packet traversal of a ``wide.WideBvh``: ``K`` coherent rays per lane.

The per-ray loop of ``traverse`` gathers every node once per ray: a 16-lane packet of
camera rays that all visit the same node still issues 16 loads per word, because Dr.Jit
has no packet-uniform load. Here one lane carries ``K`` neighbouring rays (Wald et al.
2001's ray packets, vectorised across packets instead of within one): a node's 12 plane
words and 2 child words, and a triangle's 5 words, are gathered once per lane and tested
against all ``K`` rays, so each fetch serves ``K`` rays. The lane follows the union of
its rays' paths: a child is visited if any live ray of the packet hits its box, children
are ordered by the nearest entry distance over the packet's rays (any hit: leaf children
first, as in ``traverse._descend``), and a ray's own ``t`` culls only its own tests.

What it costs: the box and triangle arithmetic is still per ray, and a ray also tests
boxes and triangles that only its neighbours needed. That pays where the rays of a
packet are coherent (camera rays: neighbouring pixels take nearly the same path) and
loses on incoherent ones, hence ``use_packets``'s rule. Results are those of the per-ray
loop (the same watertight test and box culling, per ray); on an exact tie between two
triangles at the same ``t`` the one found first wins, and the visiting order may differ.
"""

from __future__ import annotations

from collections.abc import Callable

import drjit as dr

from . import entry
from . import traverse as tv
from .layout import LEAF_BIT

NONE = tv.NONE
K_DEFAULT = 2  # rays per lane under "auto" (docs/levers.md: 2 beat 4 and 8)
# Small trees have short paths, where a packet's extra box and triangle tests cost more
# than its shared fetches save (Cornell box camera rays: 0.93 -> 0.74x Embree at k = 2).
MIN_NODES = 4096


def use_packets(
    wb, d, any_hit: bool, counters: bool, coherence: Callable[[], float] | None = None
) -> int:
    """Rays per lane for an evaluated query on ``wb`` (0: use the per-ray loops).

    ``traverse.OPTS["packets"]``: "0" never, "K" always with K rays per lane, "auto":
    ``K_DEFAULT`` for closest-hit queries on coherent rays (``traverse.packet_coherence``
    >= ``traverse.COHERENT``: camera rays in scanline or tile order) in trees of at least
    ``MIN_NODES`` wide nodes. Measured (docs/levers.md): camera rays, closest hit,
    conference and kitchen 1.1-1.35x the per-ray loop, museum-composite level; any hit
    0.6-1.0x (a packet waits for its last ray's occluder), incoherent rays 0.7-0.8x.
    Never inside symbolic loops (an integrator traces one ray per lane) nor with
    counters (they are per ray). ``coherence``: as in ``persistent.use_persistent``."""
    mode = tv.OPTS["packets"]
    if mode == "0" or counters or dr.flag(dr.JitFlag.SymbolicScope):
        return 0
    if dr.backend_v(d[0]) != dr.JitBackend.LLVM:
        return 0
    if mode != "auto":
        return int(mode)
    if any_hit or dr.flag(dr.JitFlag.FreezingScope) or dr.width(d[0]) < 4 * tv.PACKET:
        return 0
    if wb.num_nodes < MIN_NODES:
        return 0
    return K_DEFAULT if tv.is_coherent(d, coherence) else 0


class _Packet:
    """The ``k`` rays of every lane: ray ``r`` of lane ``i`` is input ray ``k*i + r``."""

    def __init__(self, T, wb, o, d, tmin, tmax, k: int, active) -> None:
        n = dr.width((o, d, tmin, tmax))
        self.n, self.k, self.m = n, k, (n + k - 1) // k
        lane = dr.arange(T.UInt32, self.m)
        # Per-ray inputs are read in place (no copy); width-1 ones are used as they are.
        self.full = [T.Float(x) for x in (*o, *d, tmin, tmax)]
        self.act = T.Bool(active)
        adaptive = tv.adaptive_scaling(wb)
        self.idx, self.rays, self.ok, self.t0 = [], [], [], []
        self.strays = []  # per ray slot r > 0: the lanes whose ray r is traced on its own
        for r in range(k):
            idx = lane * k + r
            inside = idx < n
            g = [tv.ray_input(T.Float, x, idx, inside, n) for x in self.full]
            ray = tv._Ray(T, g[0:3], g[3:6], g[6], adaptive=adaptive)
            act = tv.ray_input(T.Bool, self.act, idx, inside, n)
            ok = tv._ray_ok(T, ray, g[3:6], g[7], act & inside)
            if r:  # a ray whose direction signs differ from ray 0's is traced on its own
                same = _all([a == b for a, b in zip(ray.neg, self.rays[0].neg, strict=True)])
                self.strays.append(inside & ~same)
                ok = ok & same
            self.idx.append(idx)
            self.rays.append(ray)
            self.ok.append(ok)
            self.t0.append(g[7])

    def live(self, refs: list, any_hit: bool) -> list:
        """Rays still tracing: valid ones, less any-hit rays that found their hit."""
        if not any_hit:
            return self.ok
        return [ok & (ref == NONE) for ok, ref in zip(self.ok, refs, strict=True)]


def _all(masks: list):
    out = masks[0]
    for x in masks[1:]:
        out = out & x
    return out


def _any(masks: list):
    out = masks[0]
    for x in masks[1:]:
        out = out | x
    return out


def _node_step(T, wd, pk: _Packet, st: list, ts: list, live: list, in_node) -> None:
    """One node visit of lanes ``in_node``: the node's words fetched once, its boxes
    tested by every live ray; ``st`` = [cur, sp, stack, tc, te], updated in place."""
    from .wide import EMPTY

    cur = st[0]
    tops = tv._early_tops(T, wd, st[2], st[1], in_node)
    culled = reach = None
    if wd.cull:  # a node is out of reach once it is for every live ray of the lane
        reach = dr.full(T.Float, -dr.inf, dr.width(cur))
        for r in range(pk.k):
            reach = dr.select(live[r], dr.maximum(reach, ts[r]), reach)
        culled = tv._culled(cur, st[2][1], reach, in_node)
        in_node = in_node & ~culled
    inner = in_node & ((cur & LEAF_BIT) == 0)
    w = wd.w
    # Every ray of a packet has ray 0's direction signs (``_Packet``): one octant fetch.
    if wd.nq is not None:  # 8-bit nodes: the bytes decoded once, tested per ray
        planes = tv._q_planes(T, wd.nq, pk.rays[0].neg, cur, w, inner)
        tests = tv._q_tests
    else:
        planes = tv._octant_planes(T, wd.box, pk.rays[0].neg, cur, w, inner)
        tests = tv._octant_tests
    kids = tv._wide_kids(T, wd, cur, inner)
    hits = [c != EMPTY for c in kids]
    seen = [dr.zeros(T.Bool, dr.width(cur)) for _ in range(w)]
    keys = [dr.full(T.Float, dr.inf, dr.width(cur)) for _ in range(w)]
    for r in range(pk.k):
        h, tn = tests(pk.rays[r], ts[r], planes, w)
        for j in range(w):
            hr = h[j] & live[r]
            seen[j] = seen[j] | hr
            keys[j] = dr.select(hr & (tn[j] < keys[j]), tn[j], keys[j])
    hits = [a & b for a, b in zip(hits, seen, strict=True)]
    s = [*st, reach, None, None]  # nn, nb: unused by _descend
    tv._descend(T, wd, s, in_node, inner, hits, keys, kids, tops)
    if culled is not None:
        tv._skip_culled(s, culled, tops)
    st[:] = s[:5]


def _tri_step(T, pk: _Packet, wd, st: list, res: list, live: list) -> None:
    """One triangle of every lane with one pending, fetched once and tested by every
    live ray; ``st`` = [tc, te], ``res`` = per ray [t, ref, u, v], updated in place."""
    tc, te = st
    on = tc < te
    f = tv._tri_words(T, wd.tri, tc, on)
    for r in range(pk.k):
        t, ref, u, v = res[r]
        hit, th, uh, vh = tv._tri_test(T, pk.rays[r], f, t, on & live[r])
        res[r] = [dr.select(hit, th, t), dr.select(hit, tc, ref),
                  dr.select(hit, uh, u), dr.select(hit, vh, v)]  # fmt: skip
    st[:] = [dr.select(on, tc + 1, tc), te]


def trace_packets(wb, o, d, tmin, tmax, any_hit: bool, k: int, active=True, lists: bool = False):
    """Closest (or any) hit of every ray, ``k`` rays per lane (while-while loop, as
    ``traverse._leaf_rounds``). Returns (T, (t, ref, u, v)) with one entry per input
    ray, as ``persistent.trace_persistent``; a ray whose direction signs differ from
    its lane's first ray is left a miss here (``add_strays`` traces it). ``lists``: each
    lane starts from its rays' group's entry list (``entry``) instead of the root."""
    T = tv._wide_types(wb, o)
    wd = tv._WideData(T, wb, any_hit, packets=True, extra_slots=entry.extra_slots(lists))
    pk = _Packet(T, wb, o, d, tmin, tmax, k, active)
    m, zero = pk.m, dr.zeros(T.UInt32, pk.m)
    res0 = [[pk.t0[r], zero + NONE, dr.zeros(T.Float, m), dr.zeros(T.Float, m)]
            for r in range(k)]  # fmt: skip
    start, sp, stack = dr.select(_any(pk.ok), zero, NONE), zero, tv.new_stack(T, wd, m)
    if lists:  # the root is wide node 0, or the group's list
        rays = (o, d, tmin, tmax, active)
        start, sp, stack = entry.start(wb, T, wd, rays, pk.n, _any(pk.ok), stack, k)
    state = (start, sp, stack, zero, zero,
             *[x for rr in res0 for x in rr])  # fmt: skip

    def unflat(flat) -> list:
        return [list(flat[4 * r : 4 * r + 4]) for r in range(k)]

    def refs(flat) -> list:
        return [flat[4 * r + 1] for r in range(k)]

    def cond(cur, sp, stack, tc, te, *flat):
        return ((cur != NONE) | (tc < te)) & _any(pk.live(refs(flat), any_hit))

    def body(cur, sp, stack, tc, te, *flat):
        def ncond(cur, sp, stack, tc, te, *flat):
            return (tc >= te) & (cur != NONE) & _any(pk.live(refs(flat), any_hit))

        def nbody(cur, sp, stack, tc, te, *flat):
            st = [cur, sp, stack, tc, te]
            live = pk.live(refs(flat), any_hit)
            _node_step(T, wd, pk, st, [flat[4 * r] for r in range(k)], live, ncond(*st, *flat))
            return (*st, *flat)

        cur, sp, stack, tc, te, *flat = dr.while_loop(
            (cur, sp, stack, tc, te, *flat), ncond, nbody, label="trbvh_packet_nodes"
        )

        def tcond(tc, te, *flat):
            return (tc < te) & _any(pk.live(refs(flat), any_hit))

        def tbody(tc, te, *flat):
            st, res = [tc, te], unflat(flat)
            _tri_step(T, pk, wd, st, res, pk.live(refs(flat), any_hit))
            return (*st, *[x for rr in res for x in rr])

        tc, te, *flat = dr.while_loop((tc, te, *flat), tcond, tbody, label="trbvh_packet_tris")
        return (cur, sp, stack, tc, te, *flat)

    out = dr.while_loop(state, cond, body, label=f"trbvh_packets_w{wd.w}_k{k}")
    res = unflat(out[5:])
    dr.eval(res)  # one traversal kernel for all k rays' outputs
    # Back to one entry per ray: ray j is ray j % k of lane j // k (a gather per field
    # and ray, in one kernel; scatters from the loop's outputs relaunched the loop).
    j = dr.arange(T.UInt32, pk.n)
    lane, slot = j // k, j % k
    full = []
    for f in range(4):
        v = dr.gather(type(res[0][f]), res[0][f], lane)
        for r in range(1, k):
            v = dr.select(slot == r, dr.gather(type(res[r][f]), res[r][f], lane), v)
        full.append(v)
    return T, tuple(full)


def add_strays(wb, o, d, tmin, tmax, any_hit: bool, k: int, active, ans):
    """``ans`` (``traverse._wide_query``'s answer of ``trace_packets``, where the rays
    left out of their packets are misses) with those rays traced one per lane. Their
    indices are compacted here, outside the packet loop, so that loop reads nothing back
    and replays like the others; each set is padded to a power of two with inactive
    lanes, so its own (replayed) query records once per size class, not per count."""
    T = tv._wide_types(wb, o)
    pk = _Packet(T, wb, o, d, tmin, tmax, k, active)
    for r, mask in enumerate(pk.strays, start=1):
        lanes, live = tv.compress_padded(mask)
        if lanes is None:
            continue
        ids = lanes * k + r
        o2, d2, t0, t1, act = tv._gather_rays(ids, o, d, tmin, tmax, active)
        part = tv._wide_query("plain", wb, o2, d2, t0, t1, any_hit, False, 1, act & live)
        if any_hit:
            dr.scatter(ans[0], part[0], ids, live)
        else:
            for f in ("t", "prim", "u", "v", "valid"):
                dr.scatter(getattr(ans, f), getattr(part, f), ids, live)
    return ans
