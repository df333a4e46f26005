"""Any hit through the occluders other rays of the batch stopped at.

An any-hit query may stop at *any* triangle the ray hits in ``[tmin, tmax)``, not only
the nearest, so a triangle that occludes one ray is a candidate for the others: Haines &
Greenberg's shadow cache (1986), applied across a batch instead of along a sequence.
Embree's 16-ray packets share each node fetch among coherent rays; Dr.Jit has no
packet-uniform load (``packets`` module docstring), so here rays share *results*:

1. every ``stride``-th ray (a *leader*) is decided first (by this path again while there
   are enough of them: leaders of leaders, down to a bottom level that is traced), and
   the triangle it stopped at is kept;
2. every other ray tests the occluders of the two leaders around it (neighbours in the
   batch: neighbouring pixels for camera rays), then the ``POPULAR`` triangles that most
   leaders stopped at (walls, floors: the occluders of rays from all over the scene),
   most popular first, in a loop that a packet leaves once its lanes are decided (not
   on the top level of a coherent batch, whose leaders are its rays' near neighbours:
   ``_level``); the first four on every ray, the others on the rays still undecided,
   compacted (``_later_phases``: a packet ran as many tests as its slowest lane);
3. the rays that no test hits are traced in full, compacted: on each level above the
   lowest before the level below tests them (``OPTS["occ_eager"]``), so that their
   followers test an occluder of their own leader and not none; on the lowest level
   in one call at the end, in a coherent batch (camera rays) every fourth of them
   first, the others testing those leaders' occluders (``_rest_refs``: they come in
   runs of neighbouring pixels), and then the rest.

Why each level's undecided rays are traced at once: on kitchen's camera rays 96% of the
followers that no test decided had a leader that was undecided itself (67% had two), and
tracing the 5,316 undecided leaders of the level above first took the undecided rays of
the lowest level from 46,718 to 16,590 (conference: 76,824 to 57,873; one-off count).

The answer (occluded or not) is exactly the full traversal's: a test that hits is a hit
of the ray (the same watertight test the traversal uses, on the whole triangle, within
the ray's ``[tmin, tmax)``, which the traversal's conservative boxes would have reached
too), and a ray no test decides is traced in full. Which triangle is returned may
differ. What changes is the cost: on conference, kitchen and museum-composite's camera,
diffuse and random rays, 18-100% of the followers are decided by the neighbours'
occluders and 35-100% by 16 popular ones (one-off measurement, stride 8), two to
eighteen triangle tests instead of a traversal. Where that does not pay (rays that are
cheap to trace anyway, or that few shared occluders stop), a cost model turns the
passes down (``_sample``), and the rays are traced as usual: on a traversal's cost,
counted on up to ``COST_SAMPLE`` rays of the bottom level (``_traversal_ns``), before
the bottom level is traced; or on the bottom level's popular occluders replayed on it
(``_worth_it``). Its overhead is then that of those steps (museum-composite camera
rays, turned down on the count: 0.3 ms, against 1.0 when the whole bottom level, 15,625
rays, was counted; one-off script). (One loop over the neighbours' and the popular
occluders, with a select for the candidate, measured 5-15% slower than the two unrolled
neighbour tests and a loop over the popular ones.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import drjit as dr
import numpy as np

from . import traverse as tv

NONE = tv.NONE
# Leader stride under "auto", for coherent packets or not (docs/levers.md): camera
# rays lean on their neighbours' occluders (kitchen: 37 ms at 8, 50 at 32), rays from
# all over on the popular ones, for which sparser leaders suffice.
STRIDE = {True: 8, False: 32}
MIN_NODES = 4096  # smaller trees: a traversal costs about what the tests cost
MIN_RAYS = 1 << 14  # "auto": fewer rays trace in full (the passes' fixed costs)
MIN_SAMPLE = 256  # "auto": the bottom level (the cost model samples it) has at least this many rays
COST_SAMPLE = 1024  # rays of the bottom level traced with counters, at most (_traversal_ns)
POPULAR = 16  # most frequent leader occluders, tested by every undecided ray
POPULAR_SAMPLE = 1 << 14  # leaders whose occluders are counted for the popular set
FILL_STEPS = 8  # size classes per octave of the compacted subsets (``_fill``)
REST_MIN = 1 << 12  # undecided rays that take leaders of their own (``_rest_refs``)


def use_occluders(wb, d, counters: bool, coherence: Callable[[], float] | None = None) -> int:
    """Leader stride for an evaluated any-hit query on ``wb`` (0: no shared occluders).

    ``traverse.OPTS["occluders"]``: "0" never, "K" every K-th ray a leader wherever
    there are at least ``2 K`` rays, "auto": ``STRIDE`` by the rays' coherence
    (``traverse.packet_coherence``, read through ``coherence`` where given) for at least
    ``MIN_RAYS`` rays in trees of at least ``MIN_NODES`` wide nodes. Never with counters
    (they count one traversal per ray), inside symbolic loops (an integrator's lanes are
    its rays: there is no batch to share across) or while freezing (the passes read
    sizes back)."""
    mode = tv.OPTS["occluders"]
    if mode == "0" or counters or dr.flag(dr.JitFlag.SymbolicScope):
        return 0
    if dr.flag(dr.JitFlag.FreezingScope):  # the passes read sizes back
        return 0
    if mode != "auto":
        stride = int(mode)
        return stride if stride > 1 and _has_leaders(dr.width(d[0]), stride) else 0
    if not _has_leaders(dr.width(d[0]), 0) or wb.num_nodes < MIN_NODES:
        return 0
    return STRIDE[tv.is_coherent(d, coherence)]


def _has_leaders(n: int, stride: int) -> bool:
    """Whether ``n`` rays are enough for leaders of their own: ``MIN_RAYS`` under "auto",
    two strides under a forced stride."""
    return n >= (MIN_RAYS if tv.OPTS["occluders"] == "auto" else 2 * stride)


def occluded_refs(wb, o, d, tmin, tmax, stride: int, active, trace: Callable, check=None):
    """Any hit of every ray through the leaders' occluders (module docstring): the
    leaf-order reference of a triangle each ray hits (NONE where none is), or None where
    ``check`` is given and the cost model (``_sample``) expects the passes to cost more
    than they save; the caller then traces every ray itself. ``check``: returns the
    batch's ``traverse.packet_coherence`` (the model's cost per traversal step).

    Levels (``_levels``): the bottom one is traced in full (under ``check`` once the
    cost model, ``_sample``, has not turned the passes down), each level above tests
    its followers against the level below (``_level``) and, but for the lowest, traces
    the rays it left undecided (``OPTS["occ_eager"]``); the lowest level's undecided
    rays are traced at the end (``_rest_refs``). ``trace(o, d, tmin, tmax, active)``
    traces a subset in full and returns its references."""
    T = tv._wide_types(wb, o)
    coherent = False  # a forced stride (no ``check``): every level tests popular ones
    if check is None:
        sizes, rays = _levels(T, wb, (o, d, tmin, tmax, active), stride)
        ref, popular = trace(*rays(len(sizes) - 1)), None
    else:
        coherent = check() >= tv.COHERENT
        sizes, rays, ref, popular = _decide(T, wb, (o, d, tmin, tmax, active), stride, coherent,
                                            trace)  # fmt: skip
        if ref is None:
            return None
    if len(sizes) == 1:  # the bottom level is every ray: all traced already
        return ref
    eager = tv.OPTS["occ_eager"] != "0"
    for level in range(len(sizes) - 2, -1, -1):
        tests = not (level == 0 and coherent and tv.OPTS["occ_popular"] == "upper")
        lrays = rays(level)
        ref, ok = _level(T, wb, lrays, ref, stride, popular, tests, not coherent)
        popular = None  # the sample's set serves the level above it only
        # The leaders' NONE is an answer where the level below was traced or filled.
        todo = ok & (ref == NONE)
        if eager or level == len(sizes) - 2:
            todo &= _followers(T, dr.width(ok), stride)
        if level and eager:
            dr.eval(ref, todo)  # one kernel: the mask read apart would rerun the tests
            ref = _fill(ref, todo, lrays, trace)
    batch = (o, d, tmin, tmax, active)
    return _fill(ref, todo, batch, lambda *s: _rest_refs(T, wb, s, coherent, trace))


def _fill(ref, todo, rays: tuple, answer: Callable):
    """``ref`` with the lanes ``todo`` (of ``rays``, o, d, tmin, tmax, active) replaced by
    ``answer`` of those rays, compacted: one compaction (a sync), one gather of the
    rays, one scatter back.

    The compacted rays are padded with inactive lanes to their size class
    (``traverse.size_class``, eighths of an octave: at most 1/8 more lanes, which leave
    their loops at once): the recordings ``answer`` replays are keyed on its width, and
    an exact count, new with every batch of rays, recorded them again at every call
    (kitchen's camera rays, any hit, 15 draws of 1M rays each traced once: median 40.4
    ms a call with exact counts, 13.2 with the classes; a one-off script)."""
    idx, live = tv.compress_padded(todo, FILL_STEPS)
    if idx is not None:
        o, d, tmin, tmax, active = tv._gather_rays(idx, *rays)
        dr.scatter(ref, answer(o, d, tmin, tmax, active & live), idx, live)
    return ref


def _followers(T, n: int, stride: int):
    """The followers among ``n`` rays whose every ``stride``-th one is a leader."""
    return dr.arange(T.UInt32, n) % stride != 0


def _rest_refs(T, wb, rays: tuple, coherent: bool, trace: Callable):
    """The references of ``rays``, the batch's rays that no level decided: traced in
    full, but in a coherent batch with leaders of their own first (``OPTS["occ_rest"]``,
    the leaders' stride; "0": off), every ``k``-th ray traced and the others testing the
    occluders of the two around them (``_level``, no popular ones), where there are at
    least ``REST_MIN`` of them.

    Why: the undecided rays of camera rays come in runs of neighbouring pixels (the gap
    between consecutive ones is 1 pixel at the 10th to 90th percentile on conference
    and kitchen), a surface that neither leader 8 pixels away hit, so a leader every
    ``k`` of them sees what its neighbours see: with ``k`` = 2 / 4 the neighbours'
    occluders decided 59% / 30% of the others on conference, 76% / 69% on kitchen (a
    one-off count, float64 tests of the fully traced rays' occluders)."""
    k = int(tv.OPTS["occ_rest"])
    n = dr.width(rays[:4])
    if not coherent or k < 2 or n < REST_MIN:
        return trace(*rays)
    lead = tv._gather_rays(dr.arange(T.UInt32, -(-n // k)) * k, *rays)
    ref, ok = _level(T, wb, rays, trace(*lead), k, popular_tests=False)
    # The leaders were traced: NONE is their answer (no occluder), not an undecided one.
    return _fill(ref, ok & (ref == NONE) & _followers(T, n, k), rays, trace)


def takes_passes(wb, o, d, tmin, tmax, stride: int, active=True) -> bool:
    """Whether ``occluded_refs`` with ``check`` takes the passes on these rays (what the
    cost model says, for reports)."""
    T = tv._wide_types(wb, o)
    c = tv.packet_coherence(d)
    trace = tv.subset_trace(wb, lambda: c)  # the query's own, so the report is its answer
    rays = (o, d, tmin, tmax, active)
    return _decide(T, wb, rays, stride, c >= tv.COHERENT, trace)[2] is not None


def _decide(T, wb, rays: tuple, stride: int, coherent: bool, trace: Callable) -> tuple:
    """(the levels' sizes, level -> its rays, the bottom level's references and their
    ``_popular`` set) of ``rays`` (o, d, tmin, tmax, active): the bottom level traced by
    ``trace`` once the cost model's counted sample (``_sample``) has not turned the
    passes down; references and set None where the model turns them down."""
    sizes, level = _levels(T, wb, rays, stride)
    return sizes, level, *_sample(T, wb, sizes, level, stride, coherent, trace)


def _levels(T, wb, rays: tuple, stride: int) -> tuple:
    """(the levels' ray counts, level -> its rays): level 0 is ``rays``, level ``l + 1``
    every ``stride``-th ray of level ``l``, while a level has leaders of its own
    (``_has_leaders``) and, under "auto", they would be at least ``MIN_SAMPLE`` rays
    (the cost model samples the bottom level)."""
    sizes = [dr.width(rays[:4])]
    forced = tv.OPTS["occluders"] != "auto"
    while _has_leaders(sizes[-1], stride):
        nxt = (sizes[-1] + stride - 1) // stride
        if not forced and nxt < MIN_SAMPLE:
            break
        sizes.append(nxt)

    def level(j: int) -> tuple:
        """Level ``j``'s rays."""
        if j == 0:
            return rays
        count, step = _picks(sizes, stride, j)
        return tv._gather_rays(dr.arange(T.UInt32, count) * step, *rays)

    return sizes, level


def _picks(sizes: list, stride: int, j: int, every: int = 1) -> tuple[int, int]:
    """(count, step): level ``j``'s rays of ``_levels`` (or every ``every``-th of them)
    are the batch's rays ``step * arange(count)``."""
    return -(-sizes[j] // every), every * stride**j


def _sample(T, wb, sizes: list, level: Callable, stride: int, coherent: bool,
            trace: Callable) -> tuple:  # fmt: skip
    """(the bottom level's references, traced by ``trace``, and their ``_popular`` set),
    or (None, None) where the cost model turns the passes down for the batch (levels of
    ``sizes`` rays, ``level`` as in ``_levels``): first on a traversal's cost alone
    (``_traversal_ns``, from a counted sample of the bottom level), before the bottom
    level is gathered or traced, then on the popular set's replay (``_worth_it``)."""
    bottom = len(sizes) - 1
    count, step = _picks(sizes, stride, bottom, -(-sizes[bottom] // COST_SAMPLE))
    full = _traversal_ns(wb, level(0), count, step, coherent)
    if full is None or _fixed_ns(full, stride, sizes[0]) + 2 * TEST_NS >= GAIN * full:
        return None, None  # not even if the first test decided every ray
    rays = level(bottom)
    ref = trace(*rays, True)  # far apart in the batch: traced as incoherent rays
    popular = _worth_it(T, wb, rays, ref, full, stride, sizes[0])
    return (ref, popular) if popular is not None else (None, None)


def _traversal_ns(wb, rays: tuple, count: int, step: int, coherent: bool) -> float | None:
    """A full traversal's cost per ray (ns), from the rays ``step * arange(count)`` of
    ``rays`` (o, d, tmin, tmax, active) traced with counters (``traverse.counted_sample``;
    None if none of them can be traced). The cost model counts at most ``COST_SAMPLE`` rays of
    the bottom level, not all of them: counted, the whole bottom level took the plain
    loop on rays ``stride**L`` apart (camera rays on kitchen and conference: 15,625 of
    1M, 1.3-2.3 ms of kernels), and on museum-composite's camera rays, which the model
    turns down on the count, the decision was 14% of the query (kernel history). The
    bottom level itself is traced only once the count has not turned the passes down."""
    c = tv.counted_sample(wb, rays, True, count, step)
    nodes, tris = np.asarray(c["nodes"]), np.asarray(c["tris"])
    ok = nodes > 0  # the traceable rays (the padding lanes are not)
    if not ok.any():
        return None
    return UNIT_NS[coherent] * float(NODE_TESTS * nodes[ok].mean() + tris[ok].mean())


def _traceable(T, ok, word) -> np.ndarray:
    """``word`` (UInt32 below ``2**31``) of the traceable lanes ``ok``, read back as one
    packed word per ray: one kernel and one sync (a mask read apart was a second)."""
    w = np.asarray(T.UInt32(ok) | (word << 1))
    return w[(w & 1) != 0] >> 1


def _fixed_ns(full: float, stride: int, n: int) -> float:
    """The passes' cost per ray before any test: the leaders' traversals and the fixed
    cost of the passes, spread over the batch of ``n`` rays."""
    return full / stride + PASS_NS / n


def _level(T, wb, rays: tuple, lref, stride: int, popular: Popular | None = None,
           popular_tests: bool = True, phased: bool = True) -> tuple:  # fmt: skip
    """(references, traceable lanes) of ``rays`` (o, d, tmin, tmax, active) whose every
    ``stride``-th ray is a leader with reference ``lref`` (NONE where undecided): the
    followers test their two leaders' occluders, then, with ``popular_tests``, the
    popular ones (``popular``, or ``_popular`` of ``lref``), in phases where ``phased``
    (``_later_phases``; the caller passes it for incoherent batches: on camera rays
    the neighbours decide most, and the compaction cost conference 17-20 ms -> 19-24,
    bench-levers); NONE where none hits.

    Why the popular ones can be left out: on the top level of camera rays (leaders 8
    pixels apart) the rays the neighbours leave undecided pass by silhouettes, and the
    popular ones decided 0.2% (conference) and 1.7% (kitchen) of the followers, while
    every packet holding one such ray ran all ``POPULAR`` tests (one-off count;
    docs/levers.md for the times)."""
    pop = (popular or _popular(T, wb, lref)) if popular_tests else None
    ends = [int(x) for x in tv.OPTS["occ_phases"].split(":")] if phased else [POPULAR]
    ref, ok = _first_tests(T, wb, rays, lref, stride, pop, ends[0])
    if pop is not None:
        ref = _later_phases(T, wb, rays, ok, ref, pop, _followers(T, dr.width(ok), stride), ends)
    return ref, ok


def _first_tests(T, wb, rays: tuple, lref, stride: int, pop: Popular | None, stop: int):
    """``_tests``, replayed from a ``dr.freeze`` recording where the query is
    (``traverse._replays``). Why: traced, a level's tests took 0.3-0.5 ms of Python while
    both cores waited (conference camera rays, any hit: three levels a query, a one-off
    timing). The recording is keyed on the widths (the tests make arrays of the level's
    width) and on the options."""
    pw = () if pop is None else (pop.tri, pop.ref, pop.count)
    args = (stride, stop, tv.adaptive_scaling(wb))
    if not (tv._replays(*rays[:4]) and dr.is_array_v(rays[0][0])):
        return _tests(T, args, wb.tri, rays, lref, pop)
    key = (*args, tuple(tv.OPTS.items()), dr.width(rays[:4]), dr.width(lref))
    out = tv._frozen(_tests_replayed)(key, wb.tri, rays, lref, pw)
    return out["ref"], out["ok"]


def _tests_replayed(key: tuple, tri, rays: tuple, lref, pw: tuple) -> dict:
    """The body ``_first_tests`` records (its arrays by name)."""
    T = tv._wide_types(None, rays[0])
    ref, ok = _tests(T, key[:3], tri, rays, lref, Popular(*pw, None) if pw else None)
    return {"ref": ref, "ok": ok}


def _tests(T, args: tuple, tri, rays: tuple, lref, pop: Popular | None) -> tuple:
    """(references, traceable lanes) of ``rays`` after the first tests of ``_level``:
    the followers' two leaders' occluders, then the popular ones ``pop`` (where given)
    before ``stop``; the leaders' references ``lref`` written in at their places.
    ``args``: (stride, stop, the tree's adaptive scaling)."""
    stride, stop, adaptive = args
    n = dr.width(rays[:4])
    idx = dr.arange(T.UInt32, n)
    ray, t1, ok = _rays(T, adaptive, *rays)
    own = idx // stride
    last = dr.width(lref) - 1
    nbrs = [dr.gather(T.UInt32, lref, j) for j in (own, dr.minimum(own + 1, last))]
    ref = _test_refs(T, tri, ray, t1, ok, dr.full(T.UInt32, NONE, n), nbrs)
    if pop is not None:
        _, ref = _test_popular(T, ray, t1, ok, ref, pop, 0, stop)
    dr.scatter(ref, lref, dr.arange(T.UInt32, dr.width(lref)) * stride)
    return ref, ok


def _rays(T, adaptive: bool, o, d, tmin, tmax, active) -> tuple:
    """(``traverse._Ray``, tmax as a full Float, the traceable lanes); ``adaptive``:
    ``traverse.adaptive_scaling`` of the tree."""
    ray = tv._Ray(T, o, d, tmin, adaptive=adaptive)
    t1 = T.Float(tmax) + dr.zeros(T.Float, dr.width((o, d, tmin, tmax)))
    return ray, t1, tv._ray_ok(T, ray, d, t1, active)


def _test_refs(T, tri, ray, t1, ok, ref, cands: list):
    """``ref`` with each candidate reference of ``cands`` tested, in order, where ``ok``
    and still NONE. Each test is a symbolic ``if``: a packet whose lanes are all decided
    (or have no candidate) skips it (with a select, every packet paid every test).
    ``tri``: ``WideBvh.tri``."""
    tri = T.UInt64(tri)

    def test(ref, cand):
        hit, *_ = tv._wide_triangle(T, tri, ray, cand, t1, ok)
        return (dr.select(hit, cand, ref),)

    for cand in cands:
        todo = ok & (ref == NONE) & (cand != NONE)
        (ref,) = dr.if_stmt((ref, cand), todo, test, lambda ref, cand: (ref,), label="trbvh_ref")
    return ref


def _later_phases(T, wb, rays: tuple, ok, ref, pop: Popular, follower, ends: list):
    """``ref`` with the popular triangles ``pop`` tested (``_test_popular``) where still
    NONE, in the phases after the first (``ends``: the ends of the phases' ranges of
    popular ones, ``OPTS["occ_phases"]``; the first phase is ``_tests``'), each on the
    followers still undecided, compacted, so that a packet runs the tests its lanes
    need, not the most any of them needs: on kitchen's diffuse rays a packet ran 14.8
    tests of the 16 where its rays needed 4.7 (one-off count), and after the first four
    38% of the rays are left undecided. ``ok``: the traceable lanes."""
    adaptive = tv.adaptive_scaling(wb)
    for a, b in zip(ends, ends[1:], strict=False):
        if a >= pop.n:  # no popular ones left to test
            break
        dr.eval(ref, ok)  # one kernel: the mask read apart would rerun ref's loops
        todo = ok & (ref == NONE) & follower  # none left: an empty compaction, no kernel
        ref = _fill(ref, todo, rays, lambda *sub, a=a, b=b: _phase(T, adaptive, sub, pop, a, b))
    return ref


def _phase(T, adaptive: bool, rays: tuple, pop: Popular, a: int, b: int):
    """The references of ``rays`` (NONE where none hits) from the popular ones ``a`` to
    ``b`` of ``pop``."""
    ray, t1, ok = _rays(T, adaptive, *rays)
    return _test_popular(T, ray, t1, ok, dr.full(T.UInt32, NONE, dr.width(t1)), pop, a, b)[1]


def _test_popular(T, ray, t1, ok, ref, pop: Popular, start: int = 0, stop: int = POPULAR):
    """(tests made, ``ref``) with the popular triangles ``pop`` ``start`` to ``stop``
    (of those there are) tested, most popular first, where ``ok`` and still NONE. A
    loop, so a packet stops once all its lanes are decided."""
    end = dr.minimum(pop.count, stop)

    def cond(m, ref):
        return ok & (ref == NONE) & (m < end)

    def body(m, ref):
        hit, *_ = tv._wide_triangle(T, pop.tri, ray, m, t1, cond(m, ref))
        return m + 1, dr.select(hit, dr.gather(T.UInt32, pop.ref, m), ref)

    m = dr.full(T.UInt32, start, dr.width(ref))
    return dr.while_loop((m, ref), cond, body, label="trbvh_popular")


@dataclass(frozen=True)
class Popular:
    """The popular triangles (``_popular``), most popular first."""

    tri: Any  # UInt64: 5 words each, in the layout of ``WideBvh.tri``
    ref: Any  # UInt32: the reference of each
    count: Any  # UInt32, opaque: a value, not a literal, so no count compiles a kernel
    n: int | None  # the same count, on the host (None inside a recording: not read there)


def _popular(T, wb, lref) -> Popular:
    """Up to ``POPULAR`` triangles that the most leaders (two at least) stopped at."""
    # Counted by original triangle: the pieces of a pre-split triangle are references of
    # their own, each a small share of the triangle's rays (and one test covers them all).
    step = max(1, dr.width(lref) // POPULAR_SAMPLE)  # bounds the host sort (_most_frequent)
    r = dr.gather(T.UInt32, lref, dr.arange(T.UInt32, (dr.width(lref) + step - 1) // step) * step)
    tri = dr.gather(T.UInt32, T.UInt32(wb.ref_tri), r, r != NONE)
    best = _most_frequent((T.UInt64(tri) << 32 | T.UInt64(r)).numpy())
    top = np.full(POPULAR, NONE, np.uint32)
    top[: len(best)] = best
    # Read through a gather: a kernel loading a numpy-backed array directly records its
    # alignment and would recompile on every call (docs/platform-findings.md).
    j = dr.arange(T.UInt32, 5 * POPULAR)
    pref = dr.gather(T.UInt32, T.UInt32(top), j // 5)
    ptri = dr.gather(T.UInt64, T.UInt64(wb.tri), 5 * pref + j % 5, pref != NONE)
    pref = dr.gather(T.UInt32, pref, dr.arange(T.UInt32, POPULAR) * 5)
    dr.eval(ptri, pref)
    return Popular(ptri, pref, dr.opaque(T.UInt32, len(best)), len(best))


def _most_frequent(words: np.ndarray) -> np.ndarray:
    """A reference of each of the ``POPULAR`` triangles most frequent in ``words``
    (``triangle << 32 | reference``, NONE references left out), two times at least,
    most frequent first, ties by triangle index.

    Why one sort of packed words: ``np.unique`` with first indices ran a stable argsort,
    0.75 ms on 15,625 references against 0.1 for a sort (a one-off micro-benchmark),
    with both cores waiting; and one read-back is one sync."""
    words = np.sort(words[(words & 0xFFFFFFFF) != NONE])
    tri = words >> 32
    first = np.flatnonzero(np.r_[True, tri[1:] != tri[:-1]])
    counts = np.diff(np.r_[first, len(words)])
    if len(counts) > POPULAR:  # the candidates: counts at least the POPULAR-th largest
        cand = np.flatnonzero(counts >= np.partition(counts, len(counts) - POPULAR)[-POPULAR])
    else:
        cand = np.arange(len(counts))
    order = cand[np.argsort(-counts[cand], kind="stable")][:POPULAR]
    order = order[counts[order] >= 2]
    return (words[first[order]] & 0xFFFFFFFF).astype(np.uint32)


# The cost model of ``_sample``, in ns per ray (measured here: 2-core LLVM, 16 lanes).
# A full traversal costs UNIT_NS per triangle test and NODE_TESTS tests per node visit
# (a 4-wide node visit is ~3x a triangle test's instructions); incoherent packets cost
# about twice as much per step (divergence, cache misses: conference, kitchen,
# museum-composite any hit, 5.6-13 ns against 2.8-3.3 for camera rays). A shared-
# occluder test costs TEST_NS (one 1M-ray kernel of 18 tests: 22 ms). The undecided
# rays are the hard ones, traced compacted (RESIDUAL: 1.5x a mean ray); the passes'
# fixed cost (the levels' kernels, a compaction, read-backs, and Python tracing the
# loops) is PASS_NS.
UNIT_NS = {True: 3.0, False: 6.0}
NODE_TESTS = 3.0
TEST_NS = 1.2
RESIDUAL = 1.5
PASS_NS = 8e6
GAIN = 0.9  # take the passes where they promise at least a 10% saving


def _worth_it(T, wb, rays: tuple, ref, full: float, stride: int, n: int):
    """The sample's ``_popular`` set where the passes should pay on a batch of ``n`` rays,
    else None; from its sample ``rays`` (the bottom level, every ``stride**L``-th ray)
    and their references ``ref``, and a traversal's cost ``full`` (``_traversal_ns``):
    the share the shared occluders decide from the sample's popular ones tested on the
    sample. The neighbours' occluders, which a sample of far-apart rays cannot replay,
    only add to that share."""
    ray, t1, ok = _rays(T, tv.adaptive_scaling(wb), *rays)
    none = dr.full(T.UInt32, NONE, dr.width(ref))
    popular = _popular(T, wb, ref)
    tested, got = _test_popular(T, ray, t1, ok, none, popular)
    # ``_traversal_ns`` found traceable rays among a subset of these: there are some.
    w = _traceable(T, ok, T.UInt32(got != NONE) | (tested << 1))
    decided = float((w & 1).mean())
    tests = 2.0 + float((w >> 1).mean())  # the two neighbours', then the loop
    cached = _fixed_ns(full, stride, n) + TEST_NS * tests + (1 - decided) * RESIDUAL * full
    return popular if cached < GAIN * full else None
