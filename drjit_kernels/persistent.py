"""Persistent lanes (after Aila & Laine 2009): a shared ray queue that keeps every lane
of a packet busy on incoherent rays.

A 16-lane packet of incoherent rays waits for its slowest ray: SIMD efficiency 0.25-0.5
on diffuse and random rays (README traversal table). Here a lane whose ray is finished
takes the next one from a queue shared by all lanes, so a packet runs full until the
queue is dry. Each trip is one combined triangle + node step (``traverse._combined_step``),
finished lanes swap every ``OPTS["swap_every"]``-th trip, and a lane claims
``queue_chunk`` rays at a time. Only evaluated calls on the LLVM backend take this path
(``use_persistent``): the lane count is sized for Dr.Jit's LLVM blocks.
"""

from __future__ import annotations

from collections.abc import Callable

import drjit as dr
import numpy as np

from . import traverse as tv

# Small trees have short rays, whose swap costs more than the idle lanes it saves
# (Cornell box, 26 wide nodes: random rays 0.63 -> 0.46x Embree with persistent lanes).
MIN_NODES = 4096
CHUNKS_PER_LANE = 64  # a persistent lane's claims per batch, at least (``queue_chunk``)
# The trip model (``pays_off``): packets of consecutive rays that ``trip_sample`` traces,
# and the fit of a persistent lane's cost to the plain loop's.
SAMPLE_PACKETS = 256
# Any-hit queries are 5-10x shorter (25-70 ms against 100-500), and a sample's packets run
# on one thread: a quarter of the packets keeps the sample near 1-2% of the query.
ANY_SAMPLE_PACKETS = 64
TRIP_SLOPE, SWAP_TRIPS = 0.9, 16.0


def use_persistent(
    bvh,
    d,
    any_hit: bool,
    counters: bool,
    coherence: Callable[[], float] | None = None,
    trips: Callable[[], tuple[float, float]] | None = None,
) -> bool:
    """Whether a query on ``bvh`` takes the persistent-lane path (``trace_persistent``).

    Only wide BVHs without counters, outside symbolic loops/calls (an integrator's loop
    traces each lane's own ray; there is nothing to redistribute).
    ``traverse.OPTS["persistent"]``: "0" never, "1" always, "auto" for queries on
    incoherent rays (``traverse.packet_coherence`` < ``traverse.COHERENT``) in trees of
    at least ``MIN_NODES`` wide nodes. Measured against the plain loop on the same rays
    (docs/levers.md), with one combined step per trip and swaps every
    ``traverse.OPTS["swap_every"]`` trips: closest hit on diffuse and random rays
    1.0-1.5x on conference, kitchen, museum-composite; any hit 1.15-1.5x on conference
    and museum-composite, kitchen 0.9-1.1x; camera rays 0.7x (their packets are already
    coherent) and the Cornell box ~0.7x (short rays: the swap costs as much as the
    traversal), hence the "auto" rule. ``coherence``: returns
    ``traverse.packet_coherence(d)``, read only if the rule needs it (``traverse.query_loop``
    shares it). ``trips``: returns ``trip_sample``'s (trips a ray, SIMD efficiency) of the
    batch; where given, a query on incoherent rays in a large tree takes persistent lanes
    only where ``pays_off`` says so (closest hit since 198e8da, any hit since abcd8b9:
    one fit serves both, docs/levers.md)."""
    mode = tv.OPTS["persistent"]
    if mode == "0" or counters or isinstance(bvh, tv.Bvh) or dr.flag(dr.JitFlag.SymbolicScope):
        return False
    if dr.backend_v(d[0]) != dr.JitBackend.LLVM:  # the lane count is sized for traverse.LLVM_BLOCK
        return False
    if dr.flag(dr.JitFlag.FreezingScope):  # the "auto" rule reads a statistic back
        return mode == "1"
    if mode == "1":
        return True
    if dr.width(d[0]) < 4 * tv.PACKET:
        return False
    big = bvh.num_nodes >= MIN_NODES
    if not big or tv.is_coherent(d, coherence):
        return False
    # A batch of fewer rays than a full sample would have its sample trace all of it
    # once more, for a choice that moves little time: it keeps the lanes unweighed.
    if trips is None or dr.width(d[0]) < sample_packets(any_hit) * tv.PACKET:
        return True
    return pays_off(*trips())


def pays_off(trips: float, efficiency: float) -> bool:
    """Whether persistent lanes beat the plain loop on a batch (closest or any hit) whose
    rays take ``trips`` plain-loop trips on average at SIMD ``efficiency`` (``trip_sample``).

    The plain loop's packet runs as long as its slowest ray, ``trips / efficiency`` trips;
    a persistent lane pays about ``TRIP_SLOPE`` of a trip per trip of its ray plus a
    swap, ``SWAP_TRIPS`` trips a ray. Fitted to six rows of in-process A/Bs (docs/levers.md,
    ``persistent=0`` against the default, CPU clock): plain / persistent time 0.83 on
    kitchen's random rays (10 trips at 0.47), 1.08 on its diffuse rays (18.7 at 0.51),
    1.2-2.5 on conference's and museum-composite's (10-26 trips at 0.26-0.37); the
    threshold sits between kitchen's two. Any hit, on the rays its shared occluders leave
    (scores of the traced subsets, one-off probe), fits the same threshold: kitchen's
    diffuse (12-13) and random (5-7) rays ran faster on the plain loop (CPU ms 50.9 ->
    44.8, 33.4 -> 28.6), museum-composite's (19-38) and conference's diffuse (21-22) on
    persistent lanes (99.8 -> 72.5, 59.2 -> 54.7, 55.7 -> 49.4)."""
    return trips * (1.0 / max(efficiency, 1e-6) - TRIP_SLOPE) > SWAP_TRIPS


def sample_packets(any_hit: bool) -> int:
    """Packets that ``trip_sample`` traces for a closest-hit or ``any_hit`` query."""
    return ANY_SAMPLE_PACKETS if any_hit else SAMPLE_PACKETS


def trip_sample(wb, o, d, tmin, tmax, active=True, any_hit: bool = False) -> tuple[float, float]:
    """(mean loop trips a ray, SIMD efficiency) of the plain loop's query (closest or
    ``any_hit``) on ``sample_packets`` packets of consecutive rays spread evenly over the
    batch (whole packets, as the loop groups them: efficiency = mean trips / mean of each
    packet's longest). A replayed query with counters (one-off timings): 1.5-6.5 ms next
    to closest-hit queries of 100-500 ms; for any hit, 64 packets, 0.5-1.2 ms (0.3 ms of
    kernels) next to queries of 25-70 ms."""
    packets = dr.width((o, d, tmin, tmax)) // tv.PACKET
    if packets == 0:
        return 0.0, 1.0
    m = sample_packets(any_hit)
    count, stride = min(packets, m) * tv.PACKET, max(1, packets // m) * tv.PACKET
    c = tv.counted_sample(wb, (o, d, tmin, tmax, active), any_hit, count, stride, tv.PACKET)
    its = np.asarray(c["iters"], dtype=np.float64)[:count].reshape(-1, tv.PACKET)
    peak = float(its.max(axis=1).mean())
    return float(its.mean()), float(its.mean() / peak) if peak else 1.0


def _pack(T: tv._Types, a, b):
    """Two 32-bit values (Float or UInt32) as one UInt64: ``a`` low, ``b`` high."""
    bits = [x if dr.is_integral_v(x) else dr.reinterpret_array(T.UInt32, x) for x in (a, b)]
    return T.UInt64(bits[0]) | (T.UInt64(bits[1]) << 32)


def queue_chunk(n: int) -> int:
    """Rays a persistent lane claims from the queue at once, for a batch of ``n``:
    ``traverse.OPTS["chunk"]``, fewer where the batch is small. Why chunks: the queue's
    counter is one cache line that both threads' packets increment (a locked add), and
    claimed ray by ray it took 8% of kitchen's diffuse closest-hit kernel in a CPU-time
    profile (perf: the samples after the ``lock xadd``); 16 at a time, closest hit on
    incoherent rays ran 5-10% faster (docs/levers.md). The cost is a tail: when the
    queue runs dry, a lane still holds up to ``chunk - 1`` rays of its own, so a batch
    keeps at least ``CHUNKS_PER_LANE`` chunks per active lane (16 per thread)."""
    chunk = int(tv.OPTS["chunk"])
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    lanes = tv.PACKET * max(1, dr.thread_count())
    return max(1, min(chunk, n // (CHUNKS_PER_LANE * lanes)))


def full_lanes() -> int:
    """Persistent lanes of a batch of at least this many rays (fewer rays, a lane each)."""
    return tv.LLVM_BLOCK * max(1, dr.thread_count())


def _batch_width(T: tv._Types, res: list, rays0) -> list:
    """The first ``dr.width(rays0)`` slots of ``res``, read in a kernel that also reads
    ``rays0`` (its low bit, always set with ``| 1``): a replayed recording sizes a kernel
    from the inputs it reads, and one that read only ``res`` and an ``arange`` would keep
    the recorded width (docs/platform-findings.md)."""
    i = dr.arange(T.UInt32, dr.width(rays0))
    live = (rays0 | 1) != 0
    return [dr.gather(T.UInt64, r, i, live) for r in res]


def trace_persistent(wb, o, d, tmin, tmax, any_hit: bool, active=True, queue=None):
    """The persistent-lane loop (module docstring) on the rays (o, d, tmin, tmax):
    returns (t, ref, u, v). The queue is one counter (``dr.scatter_inc``); a lane claims
    ``queue_chunk`` consecutive rays at a time and traces them one after another. Which
    lane traces which ray varies from run to run; each ray's result does not. Rays go in
    as 4 x UInt64 (o, d, tmin, tmax; an inactive ray gets tmax = NaN, which
    ``traverse._ray_ok`` refuses), results come out as 2 x UInt64, so a swap costs 6
    memory operations; it is a symbolic ``if``, skipped by packets in which no lane has
    finished. Each trip then takes one combined triangle + node step
    (``traverse.OPTS["persistent_step"]``, ``traverse._combined_step``).

    ``queue``: None, or (``n``, ``size``) for a recording that serves every batch of at
    least ``full_lanes()`` rays up to ``size``: the queue length ``n`` (an opaque UInt32
    of one element, the ray count) is then a kernel input instead of a literal, and the
    results are written to ``size`` slots and read back at the batch's own width
    (``_batch_width``), so a recording keyed on ``size`` replays at any such count."""
    T = tv._wide_types(wb, o)
    wd = tv._WideData(T, wb, any_hit, persistent=True)
    adaptive = tv.adaptive_scaling(wb)
    n = dr.width((o, d, tmin, tmax))
    f = [T.Float(x) + dr.zeros(T.Float, n) for x in (*o, *d, tmin)]
    f.append(dr.select(T.Bool(active), T.Float(tmax), dr.nan) + dr.zeros(T.Float, n))
    # Structure of arrays: packing is one element-wise kernel, no scatter.
    rays = [_pack(T, f[2 * j], f[2 * j + 1]) for j in range(4)]
    # Every ray below the queue length is written once (a NaN tmax too): no memset.
    size, end_n = (n, n) if queue is None else (queue[1], queue[0])
    res = [dr.empty(T.UInt64, size), dr.empty(T.UInt64, size)]
    dr.eval(rays)
    # Dr.Jit's LLVM backend makes one block per thread for kernels of up to 2 * LLVM_BLOCK
    # lanes per thread and runs a block's packets one after another: the first packet of
    # each block drains the shared queue and the others find it empty, so each thread
    # gets one persistent packet.
    lanes = max(1, min(n, full_lanes()))
    counter = dr.zeros(T.UInt32, 1)
    zero, fz = dr.zeros(T.UInt32, lanes), dr.zeros(T.Float, lanes)
    idle = tv._Ray(T, [fz, fz, fz], [fz + 1, fz, fz], fz).state()  # placeholder constants
    chunk = queue_chunk(n)
    state = (zero + tv.NONE, zero, zero, zero + tv.NONE, zero,
             tv.new_stack(T, wd, lanes), zero, zero, fz, zero + tv.NONE, fz, fz,
             zero, *idle)  # fmt: skip

    def swap(done, rid, nxt, end, cur, sp, tc, te, t, ref, u, v, *rs):
        """Write the finished ray's result, load the lane's next ray (lanes ``done``)."""
        wr = done & (rid != tv.NONE)
        dr.scatter(res[0], _pack(T, t, ref), rid, wr)
        dr.scatter(res[1], _pack(T, u, v), rid, wr)
        claim = done & (nxt >= end)
        base = dr.scatter_inc(counter, zero, claim) * chunk
        nxt = dr.select(claim, base, nxt)
        end = dr.select(claim, dr.minimum(base + chunk, end_n), end)
        load = done & (nxt < end)
        g = []
        for j in range(4):
            g += tv._split64(T, dr.gather(T.UInt64, rays[j], nxt, load))
        ray = tv._Ray(T, g[0:3], g[3:6], g[6], adaptive=adaptive)
        ok = tv._ray_ok(T, ray, g[3:6], g[7], load)
        rs = [dr.select(load, a, b) for a, b in zip(ray.state(), rs, strict=True)]
        cur = dr.select(load, dr.select(ok, zero, tv.NONE), cur)
        sp, tc, te = (dr.select(load, zero, x) for x in (sp, tc, te))
        t, ref = dr.select(load, g[7], t), dr.select(load, tv.NONE, ref)
        u, v = dr.select(load, fz, u), dr.select(load, fz, v)
        rid = dr.select(done, dr.select(load, nxt, tv.NONE), rid)
        nxt = dr.select(load, nxt + 1, nxt)
        return (done, rid, nxt, end, cur, sp, tc, te, t, ref, u, v, *rs)

    def cond(rid, nxt, *rest):
        return (rid != tv.NONE) | (nxt < end_n)

    period = int(tv.OPTS["swap_every"])
    if period < 1 or period & (period - 1):
        raise ValueError(f"swap_every must be a power of two, got {period}")

    def body(rid, nxt, end, cur, sp, stack, tc, te, t, ref, u, v, trip, *rs):
        done = ~tv._alive(cur, tc, te, ref, any_hit)
        # Finished lanes swap every ``period``-th trip only: the swap's branch then runs
        # once per ``period`` trips instead of nearly every trip (some lane of 16 finishes
        # in most), for at most ``period - 1`` idle trips per ray (docs/levers.md:
        # 4 while lanes claimed rays one by one, 2 since they claim chunks).
        if period > 1:
            done = done & ((trip & (period - 1)) == 0)
        _, rid, nxt, end, cur, sp, tc, te, t, ref, u, v, *rs = dr.if_stmt(
            (done, rid, nxt, end, cur, sp, tc, te, t, ref, u, v, *rs),
            done,
            swap,
            lambda *a: a,
            label="trbvh_swap",
        )
        st = [cur, sp, stack, tc, te, t, ref, u, v, zero, zero, zero, zero]
        ray = tv._Ray(T, None, None, None, state=tuple(rs), adaptive=adaptive)
        if tv.OPTS["persistent_step"] == "combined":
            tv._combined_step(T, wd, ray, st, False)
        else:
            tv._leaf_rounds(T, wd, ray, st, any_hit, False)
        cur, sp, stack, tc, te, t, ref, u, v = st[:9]
        return (rid, nxt, end, cur, sp, stack, tc, te, t, ref, u, v, trip + 1, *rs)

    dr.while_loop(state, cond, body, label=f"trbvh_persistent_w{wd.w}")
    if queue is not None:
        res = _batch_width(T, res, rays[0])
    (t, ref), (u, v) = tv._split64(T, res[0]), tv._split64(T, res[1])
    return T, (t, dr.reinterpret_array(T.UInt32, ref), u, v)
