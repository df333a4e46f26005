"""Any hit through shared occluders (``drjit_kernels.occluders``): the same answers as the
per-ray traversal, decided mostly without it, and the rule and cost model that pick it."""

from __future__ import annotations

import drjit as dr
import numpy as np
import pytest
from drjit.llvm import Array3f, Bool, Float, UInt32
from test_traverse import random_rays, soup
from test_wide import _camera_rays, _opts, _persistent_case
from trbvh.drjit_kernels import occluders, persistent, traverse, wide
from trbvh.drjit_kernels.build import build


def _args(rays: np.ndarray) -> tuple:
    o = Array3f(*(Float(rays[:, k]) for k in range(3)))
    d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
    return o, d, Float(rays[:, 6]), Float(rays[:, 7])


def _wall_triangles(rng, n: int):
    """A soup of ``n`` small triangles in front of two large ones (a wall at z = 2,
    triangles ``n`` and ``n + 1``): the wall is every ray's popular occluder, the soup
    the neighbours'."""
    pos, idx = soup(rng, n)
    wall = np.array(
        [[-9, -9, 2], [9, -9, 2], [9, 9, 2], [-9, -9, 2], [9, 9, 2], [-9, 9, 2]], np.float32
    )
    base = len(pos)
    pos = np.concatenate([pos, wall])
    idx = np.concatenate([idx, base + np.arange(6, dtype=np.uint32).reshape(2, 3)])
    return pos, idx


def _wall_scene(rng, n: int, split: str = "off"):
    from trbvh.drjit_kernels.build import BuildConfig

    return wide.collapse(build(*_wall_triangles(rng, n), BuildConfig(split=split)), 4)


def _cases(rng, n: int) -> list:
    """Camera-like rays (some short of the soup or the wall), the same rays starting past
    most of the soup (``tmin``), random rays with invalid and inactive lanes, and rays
    pointing away (none occluded)."""
    cam = _camera_rays(n)
    cam[::5, 7] = rng.uniform(0.5, 4.0, len(cam[::5]))
    late = cam.copy()
    late[:, 6] = 3.5
    late[:, 7] = np.where(late[:, 7] > 3.5, late[:, 7], np.inf)
    rand, active = _persistent_case(rng, n)
    away = cam.copy()
    away[:, 5] = -away[:, 5]
    away[:, 2] = -3.0
    every = np.ones(n, bool)
    return [(cam, every), (late, every), (rand, active), (away, every)]


@pytest.mark.parametrize("stride,split", [(2, "off"), (8, "off"), (8, "on")])
@pytest.mark.parametrize("n_rays", [37, 3001])
def test_shared_occluders_give_the_per_ray_answer(stride, split, n_rays, monkeypatch):
    """Forced on (``occluders=K``), every ray's occlusion equals the per-ray loop's, for
    ray counts that do not fill the last stride, with leaders of leaders (3001 rays at
    stride 2 have 10 levels), and on a pre-split tree (a triangle's pieces are
    references of their own)."""
    rng = np.random.default_rng(stride + n_rays)
    wb = _wall_scene(rng, 700, split)
    for rays, active in _cases(rng, n_rays):
        _opts(monkeypatch, occluders="0")
        want = traverse.occluded(wb, *_args(rays), active=Bool(active)).numpy()
        _opts(monkeypatch, occluders=str(stride))
        assert traverse.query_loop(wb, _args(rays)[1], True, False) == ("occluders", stride)
        got = traverse.occluded(wb, *_args(rays), active=Bool(active)).numpy()
        assert np.array_equal(want, got)
        assert not got[~active].any()


def test_shared_occluders_decide_most_rays(monkeypatch):
    """The passes trace only the leaders and the rays no shared occluder decides: on
    camera rays towards the wall, under a tenth of the followers."""
    rng = np.random.default_rng(3)
    wb = _wall_scene(rng, 700)
    rays = _camera_rays(4096)
    o, d, t0, t1 = _args(rays)
    traced = []

    def trace(o, d, tmin, tmax, active):
        traced.append(len(tmax))
        return traverse._occluded_refs(wb, o, d, tmin, tmax, False, active, False)[0]

    _opts(monkeypatch, occluders="8")
    ref = occluders.occluded_refs(wb, o, d, t0, t1, 8, True, trace, check=None)
    want = traverse._occluded_refs(wb, o, d, t0, t1, False, True, False)[0]
    assert np.array_equal(ref.numpy() != traverse.NONE, want.numpy() != traverse.NONE)
    bottom, *rest = traced  # the bottom level (512 / 8 = 64 rays), then the undecided
    assert bottom == 8 and sum(rest) < 4096 // 10


def test_a_found_occluder_is_a_hit_of_the_ray(monkeypatch):
    """Every reference the passes return is a triangle the ray hits within its
    [tmin, tmax): checked against brute force on the original triangles."""
    from oracle_bvh import brute_force

    rng = np.random.default_rng(9)
    pos, idx = soup(rng, 400)
    wb = wide.collapse(build(pos, idx), 4)
    rays = random_rays(rng, 2000, tmax=1.5)
    o, d, t0, t1 = _args(rays)
    _opts(monkeypatch, occluders="4")
    ref = occluders.occluded_refs(
        wb, o, d, t0, t1, 4, True, lambda *a: traverse._occluded_refs(wb, *a[:4], False,
        a[4], False)[0], check=None)  # fmt: skip
    ref = ref.numpy()
    hit = ref != traverse.NONE
    tri = np.asarray(wb.ref_tri)[ref[hit]]
    for r, t in zip(np.flatnonzero(hit)[:200], tri[:200], strict=True):
        bt, bprim = brute_force(pos, idx[t : t + 1], rays[r : r + 1])
        assert np.isfinite(bt[0]) and bt[0] < rays[r, 7]


def test_popular_counts_a_split_triangle_once():
    """On a pre-split tree the wall is many references; the popular set counts its rays
    by original triangle, so both wall triangles are in it, once each."""
    rng = np.random.default_rng(11)
    wb = _wall_scene(rng, 300, "on")
    ref_tri = np.asarray(wb.ref_tri)
    assert (ref_tri >= 300).sum() > 2  # the wall was split into pieces
    o, d, t0, t1 = _args(_camera_rays(4096))
    refs = traverse._occluded_refs(wb, o, d, t0, t1, False, True, False)[0]
    T = traverse._wide_types(wb, o)
    pop = occluders._popular(T, wb, refs)
    assert int(pop.count[0]) == pop.n
    tris = ref_tri[np.asarray(pop.ref)[: pop.n]]
    assert len(set(tris)) == len(tris) and {300, 301} <= set(tris)


def test_rule(monkeypatch):
    rng = np.random.default_rng(4)
    wb = _wall_scene(rng, 50)
    d = [Float(np.ones(4096, np.float32))]
    assert traverse.OPTS["occluders"] == "auto"
    assert occluders.use_occluders(wb, d, False) == 0  # small tree, few rays
    monkeypatch.setattr(occluders, "MIN_NODES", 1)
    assert occluders.use_occluders(wb, d, False) == 0  # 4096 < MIN_RAYS
    assert occluders.STRIDE[True] < occluders.STRIDE[False]
    monkeypatch.setattr(occluders, "MIN_RAYS", 4096)
    for c in (0.1, 0.99):  # incoherent, coherent
        assert occluders.use_occluders(wb, d, False, lambda c=c: c) == occluders.STRIDE[c > 0.9]
    assert occluders.use_occluders(wb, d, True) == 0  # counters
    _opts(monkeypatch, occluders="4")
    assert occluders.use_occluders(wb, [Float(np.ones(7, np.float32))], False) == 0
    assert occluders.use_occluders(wb, [Float(np.ones(8, np.float32))], False) == 4
    _opts(monkeypatch, occluders="0")
    assert occluders.use_occluders(wb, d, False) == 0


def test_cost_model_takes_the_wall_and_skips_open_sky(monkeypatch):
    """Under "auto" a sample of the bottom level is traced with counters and the model
    decides: deep rays that the wall occludes take the passes; rays that hit nothing
    (one root visit each) and random rays in a soup without a wall (each stopped by a
    triangle of its own) are turned down on the replay and traced in full instead
    (``occluded_refs`` returns None). With the passes' fixed cost spread over these
    4096 rays, the root-visit rays are turned down on their counts alone, before the
    bottom level (here every ray) is traced."""
    rng = np.random.default_rng(5)
    wall = _wall_scene(rng, 3000)
    pos, idx = soup(rng, 3000)
    bare = wide.collapse(build(pos, idx), 4)
    cam = _camera_rays(4096)
    away = cam.copy()
    away[:, 5] = -away[:, 5]
    away[:, 2] = -3.0
    rand = random_rays(rng, 4096)
    rand[:, :3] = rng.uniform(-0.5, 0.5, (4096, 3))  # inside the soup
    out, traced = {}, {}
    for name, wb, rays, coherence, fixed in (
        ("wall", wall, cam, 1.0, 0.0), ("away", wall, away, 1.0, 0.0),
        ("soup", bare, rand, 0.0, 0.0), ("away, fixed cost", wall, away, 1.0, 8e6),
    ):  # fmt: skip
        monkeypatch.setattr(occluders, "PASS_NS", fixed)  # 0: a small batch, no fixed cost
        o, d, t0, t1 = _args(rays)
        traced[name] = []

        def trace(*a, wb=wb, name=name):
            traced[name].append(len(a[3]))
            return traverse._occluded_refs(wb, *a[:4], False, a[4], False)[0]

        out[name] = occluders.occluded_refs(
            wb, o, d, t0, t1, 8, True, trace, check=lambda c=coherence: c
        )
    assert out["wall"] is not None and out["away"] is out["soup"] is out["away, fixed cost"] is None
    assert traced == {"wall": [4096], "away": [4096], "soup": [4096], "away, fixed cost": []}


def _wall_case(monkeypatch, seed: int) -> tuple:
    """(tree, rays, the per-ray loop's references) of camera rays at a wall, some short
    of it, with the passes' fixed cost and minimum batch lowered for 4096 rays (two
    levels: 4096 rays, 512 leaders)."""
    rng = np.random.default_rng(seed)
    wb = _wall_scene(rng, 3000)
    monkeypatch.setattr(occluders, "PASS_NS", 0.0)  # a small batch: no fixed cost
    monkeypatch.setattr(occluders, "MIN_RAYS", 512)
    rays = _camera_rays(4096)
    rays[::7, 7] = rng.uniform(0.5, 4.0, len(rays[::7]))  # some short of the wall
    args = _args(rays)
    want = traverse._occluded_refs(wb, *args, False, True, False)[0].numpy()
    return wb, args, want


def _popular_calls(monkeypatch, seed: int, coherence: float, **opts) -> list:
    """The shared-occluder answer on ``_wall_case``, checked against the per-ray loop's,
    under ``opts``; returns the ``_test_popular`` calls as (lanes, first popular one
    tested, popular ones there are)."""
    wb, (o, d, t0, t1), want = _wall_case(monkeypatch, seed)
    calls = []
    test_popular = occluders._test_popular

    def counted(T, ray, t1, ok, ref, pop, start=0, stop=occluders.POPULAR):
        calls.append((len(t1), start, pop.n))
        return test_popular(T, ray, t1, ok, ref, pop, start, stop)

    monkeypatch.setattr(occluders, "_test_popular", counted)
    _opts(monkeypatch, freeze="0", **opts)  # traced: a replayed level calls no Python
    trace = lambda *a: traverse._occluded_refs(wb, *a[:4], False, a[4], False)[0]  # noqa: E731
    ref = occluders.occluded_refs(wb, o, d, t0, t1, 8, True, trace, check=lambda: coherence)
    assert ref is not None
    assert np.array_equal(ref.numpy() != traverse.NONE, want != traverse.NONE)
    return calls


@pytest.mark.parametrize("mode", ["upper", "all"])
@pytest.mark.parametrize("coherence", [1.0, 0.0])
def test_top_level_of_coherent_batches_skips_the_popular_tests(mode, coherence, monkeypatch):
    """``occ_popular="upper"``: on a coherent batch the top level (every ray) tests its
    neighbours' occluders only, and the rays they leave undecided are traced; incoherent
    batches, and every batch under "all", test the popular ones there too. The answer is
    the per-ray loop's either way."""
    calls = _popular_calls(monkeypatch, 12, coherence, occ_popular=mode)
    widths = [lanes for lanes, *_ in calls]
    assert (4096 in widths) == (mode == "all" or coherence < traverse.COHERENT)
    assert 4096 // 8 in widths  # the leaders (the cost model's sample) test them always


@pytest.mark.parametrize("coherence", [0.0, 1.0])
@pytest.mark.parametrize("phases", ["16", "1:16", "1:2:16"])
def test_later_popular_phases_test_the_undecided_only(phases, coherence, monkeypatch):
    """``occ_phases``: on incoherent batches the first phase tests the first popular
    ones on every ray, each later phase the rest on the followers still undecided,
    compacted (fewer lanes than the level has); coherent batches test them in one phase.
    The answer is the per-ray loop's whatever the phases."""
    calls = _popular_calls(monkeypatch, 13, coherence, occ_phases=phases)
    if coherence >= traverse.COHERENT:
        assert {start for _, start, _ in calls} == {0}
        return
    n = {k for *_, k in calls}
    assert len(n) == 1 and n.pop() == 2  # the wall's two triangles
    # Phases past the popular ones there are are skipped ("1:2:16": the one from 2).
    ends = [0] + [int(x) for x in phases.split(":")[:-1]]
    assert {start for _, start, _ in calls} == {e for e in ends if e < 2}
    for lanes, start, _ in calls:  # later phases: compacted, within one level's width
        assert (lanes in (4096, 512)) == (start == 0) and 0 < lanes <= 4096


def _record_samples(monkeypatch) -> list:
    """The (any_hit, count, stride[, run]) of every ``traverse.counted_sample`` call from
    now on, in a list that the calls append to; the samples themselves are taken."""
    sampled, sample = [], traverse.counted_sample
    monkeypatch.setattr(traverse, "counted_sample", lambda *a: sampled.append(a[2:]) or sample(*a))
    return sampled


def test_the_undecided_rays_take_the_batch_coherence(monkeypatch):
    """The rays no shared occluder decides are traced on the loop that the whole batch's
    ``packet_coherence`` picks, read once per query (a second read on the subset was a
    kernel and a read-back for the same class); the answer is the per-ray loop's."""
    wb, (o, d, t0, t1), want = _wall_case(monkeypatch, 14)
    monkeypatch.setattr(occluders, "MIN_NODES", 1)
    monkeypatch.setattr(persistent, "MIN_NODES", 1)  # the rule reads the coherence
    reads, traced = [], []
    coherence, refs = traverse.packet_coherence, traverse._occluded_refs
    monkeypatch.setattr(traverse, "packet_coherence", lambda d: reads.append(1) or coherence(d))

    def counted(bvh, o, *args, **kwargs):
        traced.append(len(o[0]))
        return refs(bvh, o, *args, **kwargs)

    monkeypatch.setattr(traverse, "_occluded_refs", counted)
    monkeypatch.setattr(occluders, "COST_SAMPLE", 100)
    sampled = _record_samples(monkeypatch)
    ref = traverse._occluded_refs(wb, o, d, t0, t1)[0].numpy()
    assert np.array_equal(ref != traverse.NONE, want != traverse.NONE)
    # The batch, the bottom level (512 leaders), the undecided rays: one coherence read;
    # before the bottom level, the cost model's counted sample (every 6th leader).
    assert len(traced) == 3 and traced[:2] == [4096, 512] and 0 < traced[2] < 4096
    # (trip samples of whole packets, persistent.trip_sample, pass their run of 16)
    assert [a for a in sampled if len(a) == 3] == [(True, 86, 6 * 8)]
    assert len(reads) == 1


@pytest.mark.parametrize("mode", ["spread", "batch"])
def test_the_bottom_level_takes_the_incoherent_loop(mode, monkeypatch):
    """The bottom level's leaders are ``stride**L`` rays apart, so under
    ``occ_bottom=spread`` they take the loop of incoherent rays (persistent lanes) in a
    coherent batch too, whose undecided rays keep the batch's loop; under "batch" both
    take the batch's, in the query and in its report (``takes_passes``). The answer is
    the per-ray loop's either way."""
    wb, (o, d, t0, t1), want = _wall_case(monkeypatch, 14)
    monkeypatch.setattr(occluders, "MIN_NODES", 1)
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    # Trips at which persistent lanes pay (``persistent.pays_off``), so the loop that
    # incoherent rays take is theirs, whatever this small wall's own sample says.
    monkeypatch.setattr(persistent, "trip_sample", lambda *a: (26.6, 0.26))
    _opts(monkeypatch, occ_bottom=mode)
    loops, wide_query = [], traverse._wide_query

    def counted(loop, bvh, o, *args, **kwargs):
        loops.append((loop, len(o[0])))
        return wide_query(loop, bvh, o, *args, **kwargs)

    monkeypatch.setattr(traverse, "_wide_query", counted)
    sampled = _record_samples(monkeypatch)
    ref = traverse._occluded_refs(wb, o, d, t0, t1)[0].numpy()
    assert np.array_equal(ref != traverse.NONE, want != traverse.NONE)
    # The counted sample (``traverse.counted_sample``'s own recording of the plain loop:
    # counters), the bottom level, the undecided rays.
    bottom = "persistent" if mode == "spread" else "plain"
    assert sampled == [(True, 512, 8)] and loops[0] == (bottom, 512)
    assert loops[1][0] == "plain" and len(loops) == 2
    # The report (bench-trace's loop column) traces its bottom level on the same loop.
    loops.clear()
    assert occluders.takes_passes(wb, o, d, t0, t1, 8)
    assert sampled == [(True, 512, 8)] * 2 and loops == [(bottom, 512)]


@pytest.mark.parametrize("coherence", [1.0, 0.0])
@pytest.mark.parametrize("k", ["4", "2", "0"])
def test_undecided_rays_of_coherent_batches_take_leaders_of_their_own(k, coherence, monkeypatch):
    """``occ_rest=K``: in a coherent batch the rays no level decided trace every K-th of
    them first, the others test those leaders' occluders, and only the rest are traced:
    fewer rays traced than were undecided. Incoherent batches, and "0", trace the
    undecided rays in one call. The answer is the per-ray loop's either way."""
    wb, (o, d, t0, t1), want = _wall_case(monkeypatch, 15)
    monkeypatch.setattr(occluders, "REST_MIN", 16)
    _opts(monkeypatch, occ_rest=k)
    traced = []

    def trace(o, d, tmin, tmax, active, spread=False):
        traced.append(len(tmax))
        return traverse._occluded_refs(wb, o, d, tmin, tmax, False, active, False)[0]

    calls = []
    rest_refs = occluders._rest_refs
    monkeypatch.setattr(occluders, "_rest_refs", lambda T, wb, rays, *a: calls.append(
        len(rays[3])) or rest_refs(T, wb, rays, *a))  # fmt: skip
    ref = occluders.occluded_refs(wb, o, d, t0, t1, 8, True, trace, check=lambda: coherence)
    assert np.array_equal(ref.numpy() != traverse.NONE, want != traverse.NONE)
    (undecided,) = calls
    assert undecided >= 16  # enough rays for leaders of their own
    after = traced[1:]  # the bottom level (512 leaders) first
    if coherence < traverse.COHERENT or k == "0":
        assert after == [undecided]
    else:
        lead = -(-undecided // int(k))
        assert after[0] == lead and sum(after) < undecided


def test_replayed_level_tests_are_the_traced_ones(monkeypatch):
    """A level's first tests replay a ``dr.freeze`` recording in evaluated queries
    (``_first_tests``): the references equal the traced tests', popular ones included,
    on a second tree and rays of the same widths (the recording's inputs, not its
    first call's arrays) and on a second call."""
    T = traverse._wide_types(None, _args(_camera_rays(8))[0])
    trees = [_wall_scene(np.random.default_rng(s), 700) for s in (16, 17)]
    for wb, seed in zip(trees, (16, 17), strict=True):
        rng = np.random.default_rng(seed)
        rays = _camera_rays(2048)
        rays[:, :2] += rng.uniform(-0.2, 0.2, 2)  # another view of the same widths
        o, d, t0, t1 = _args(rays)
        level = (o, d, t0, t1, Bool(True))
        leaders = traverse._gather_rays(dr.arange(UInt32, 256) * 8, *level)
        lref = traverse._occluded_refs(wb, *leaders[:4], False, True, False)[0]
        got = {}
        for freeze in ("0", "1", "1"):
            _opts(monkeypatch, freeze=freeze)
            pop = occluders._popular(T, wb, lref)
            ref, _ = occluders._level(T, wb, level, lref, 8, pop, True, False)
            got.setdefault(freeze, []).append(ref.numpy())
        assert pop.n > 0 and (got["0"][0] != traverse.NONE).mean() > 0.5
        for r in got["1"]:
            assert np.array_equal(r, got["0"][0])


@pytest.mark.parametrize("seed", range(4))
def test_most_frequent_matches_a_counting_reference(seed):
    """``_most_frequent`` picks the triangles ``np.unique`` counts most often (two times
    at least, ties by triangle index, NONE references left out), and for each one of
    that triangle's references."""
    rng = np.random.default_rng(seed)
    n = [40, 3000, 15625, 7][seed]
    tri = rng.integers(0, [5, 400, 20000, 3][seed], n).astype(np.uint64)
    ref = (tri * 3 + rng.integers(0, 3, n)).astype(np.uint64)  # three pieces a triangle
    ref[rng.random(n) < 0.2] = traverse.NONE
    got = occluders._most_frequent(tri << 32 | ref)
    hit = ref != traverse.NONE
    u, counts = np.unique(tri[hit], return_counts=True)
    order = np.argsort(-counts, kind="stable")[: occluders.POPULAR]
    want = u[order[counts[order] >= 2]]
    assert np.array_equal(got // 3, want)  # the triangles, in order
    assert np.isin(got, ref[hit]).all()  # each a reference seen
    once = np.array([1, 1, 2, 3, 4], np.uint64)  # seen once: not popular
    assert occluders._most_frequent(once << 32 | once * 3).tolist() == [3]


@pytest.mark.parametrize("steps", [1, 8])
def test_size_classes_bound_the_padding_and_the_recordings(steps):
    """``traverse.size_class``: at least ``m``, at most ``1/steps`` more (powers of two
    for 1 step), and at most ``steps`` classes per octave, so a subset's queries record
    once per class however its count moves between batches."""
    m = np.arange(1, 1 << 14)
    c = np.array([traverse.size_class(int(x), steps) for x in m])
    assert (c >= m).all() and (np.diff(c) >= 0).all()
    big = m > steps
    assert (c[big] <= m[big] * (1 + 1 / steps)).all()
    for lo in (1 << 9, 1 << 12):
        assert len(np.unique(c[(m > lo) & (m <= 2 * lo)])) == steps
    if steps == 1:
        assert (c & (c - 1) == 0).all()


def test_fill_answers_a_padded_subset(monkeypatch):
    """``_fill`` hands ``answer`` the compacted rays padded to their size class with
    inactive lanes, and writes back the live lanes only: the same references as an
    exact subset, for two counts of one class (one width, so one recording)."""
    rng = np.random.default_rng(5)
    wb = _wall_scene(rng, 700)
    o, d, t0, t1 = _args(_camera_rays(4096))
    rays = (o, d, t0, t1, Bool(True))
    want = traverse._occluded_refs(wb, o, d, t0, t1, False, True, False)[0].numpy()
    widths = []

    def answer(o, d, tmin, tmax, active):
        widths.append((len(tmax), int(dr.count(active)[0])))
        return traverse._occluded_refs(wb, o, d, tmin, tmax, False, active, False)[0]

    for m in (1000, 1010):
        todo = np.zeros(4096, bool)
        todo[rng.choice(4096, m, replace=False)] = True
        ref = UInt32(np.where(todo, traverse.NONE, 7).astype(np.uint32))
        got = occluders._fill(ref, Bool(todo), rays, answer).numpy()
        assert np.array_equal(got[todo], want[todo]) and (got[~todo] == 7).all()
    assert widths == [(1024, 1000), (1024, 1010)]


def test_upper_levels_trace_their_undecided_rays_first(monkeypatch):
    """``occ_eager``: a level's undecided rays (leaders of the level below) are traced
    before the level below tests them, so their followers test their own occluders, not
    none: fewer undecided rays on the lowest level than without, the same answers as
    the per-ray loop. Three levels here: 4096 rays, 512 and 64 leaders."""
    wb, (o, d, t0, t1), want = _wall_case(monkeypatch, 21)
    monkeypatch.setattr(occluders, "MIN_SAMPLE", 64)
    counts = {}
    for eager in ("0", "1"):
        _opts(monkeypatch, occ_eager=eager, occ_rest="0")
        traced = []

        def trace(o, d, tmin, tmax, active, spread=False, traced=traced):
            traced.append(int(dr.count(active)[0]))
            return traverse._occluded_refs(wb, o, d, tmin, tmax, False, active, False)[0]

        ref = occluders.occluded_refs(wb, o, d, t0, t1, 8, True, trace, check=lambda: 1.0)
        assert np.array_equal(ref.numpy() != traverse.NONE, want != traverse.NONE)
        assert traced[0] == 64  # the bottom level
        counts[eager] = traced[1:]
    assert len(counts["0"]) == 1 and len(counts["1"]) == 2
    assert counts["1"][0] > 0 and counts["1"][1] < counts["0"][0]
