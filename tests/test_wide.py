"""Wide BVH collapse (``drjit_kernels.wide``) and its traversal against brute force."""

from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np
import pytest
from drjit.llvm import Array3f, Bool, Float, UInt32
from oracle_bvh import brute_force, median_split_bvh
from oracles import quantise
from test_traverse import _near_tie, _prims, occluded, random_rays, soup, trace, uv_sphere
from trbvh.drjit_kernels import persistent, traverse, wide
from trbvh.drjit_kernels.build import build
from trbvh.drjit_kernels.layout import LEAF_BIT

CASES = [pytest.param(w, q, id=f"w{w}{'q' if q else ''}") for w, q in
         [(2, False), (4, False), (4, True), (8, False), (8, True)]]  # fmt: skip


def _refs(wb) -> np.ndarray:
    return np.asarray(wb.node_child, dtype=np.uint32).reshape(-1, wb.width)


@pytest.mark.parametrize("width", [2, 4, 6, 8])
def test_8bit_records_have_the_size_the_traversal_reads(width):
    """``wide.q_words`` (what ``traverse._q_record`` and bench-trace's gather bound
    count) is the size of each record ``collapse`` writes; widths without 8-bit records
    (``wide.quantisable``) are refused by name instead of getting truncated ones."""
    rng = np.random.default_rng(width)
    bvh = median_split_bvh(*soup(rng, 300))
    if not wide.quantisable(width):
        with pytest.raises(ValueError, match=f"multiple of 4, got {width}"):
            wide.collapse(bvh, width, quantised=True)
        return
    wb = wide.collapse(bvh, width, quantised=True)
    assert len(np.asarray(wb.node_q)) == wb.num_nodes * wide.q_words(width)


def test_collapse_structure():
    """Every leaf range appears once, child boxes contain their triangles, the stack
    bound covers every root-to-node path, quantised boxes contain the exact ones."""
    rng = np.random.default_rng(1)
    pos, idx = soup(rng, 900)
    bvh = median_split_bvh(pos, idx, max_leaf=4)
    verts = bvh.to_numpy()["ref_verts"]
    for w in (2, 4, 8):
        wb = wide.collapse(bvh, w, quantised=w % 4 == 0)
        refs, boxes = _refs(wb), wb.boxes_numpy()
        leaf = ((refs & LEAF_BIT) != 0) & (refs != wide.EMPTY)
        first = refs[leaf] & ((1 << wide.COUNT_SHIFT) - 1)
        count = ((refs[leaf] >> wide.COUNT_SHIFT) & 0xF) + 1
        covered = np.zeros(bvh.num_refs, int)
        for f, c, b in zip(first, count, boxes[leaf], strict=True):
            covered[f : f + c] += 1
            tri = verts[f : f + c].reshape(-1, 3)
            assert (tri >= b[:3]).all() and (tri <= b[3:]).all()
        assert (covered == 1).all()
        internal = (refs & LEAF_BIT) == 0
        assert sorted(refs[internal]) == list(range(1, wb.num_nodes))  # a tree, BFS order
        assert internal.any(1).sum() < wb.num_nodes or wb.num_nodes == 1
        assert wb.stack_bound <= (w - 1) * wb.report["depth"]


@pytest.mark.parametrize("w,q", CASES)
@pytest.mark.parametrize("seed,n_tris", [(0, 1), (2, 200), (3, 700)])
def test_wide_matches_brute_force(w, q, seed, n_tris):
    rng = np.random.default_rng(seed)
    pos, idx = soup(rng, n_tris, spread=0.15 if n_tris > 10 else 1.0)
    rays = random_rays(rng, 1500)
    rays[::3, 6] = rng.uniform(0, 1.5, len(rays[::3]))
    rays[1::3, 7] = rng.uniform(0.5, 3, len(rays[1::3]))
    t_ref, p_ref = brute_force(pos, idx, rays)
    wb = wide.collapse(median_split_bvh(pos, idx, max_leaf=4), w, quantised=q)
    hit = trace(wb, rays, counters=True)
    t, p = hit.t.numpy(), _prims(hit)
    ok = ~_near_tie(pos, idx, rays, t_ref)
    assert np.array_equal(np.isfinite(t[ok]), np.isfinite(t_ref[ok]))
    both = ok & np.isfinite(t_ref)
    assert np.allclose(t[both], t_ref[both], rtol=1e-5, atol=1e-6)
    assert both.any() and np.mean(p[both] == p_ref[both]) > 0.995
    assert np.array_equal(occluded(wb, rays)[ok], np.isfinite(t_ref[ok]))
    # counters: a node fetch tests between 1 and w boxes; a hit needs a triangle test
    nodes, boxes, tris = hit.nodes.numpy(), hit.boxes.numpy(), hit.tris.numpy()
    assert (nodes <= boxes).all() and (boxes <= w * nodes).all()
    assert (tris <= wb.num_refs).all() and tris[hit.valid.numpy()].min() >= 1


@pytest.mark.parametrize("w,q", CASES)
def test_wide_watertight(w, q):
    pos, idx = uv_sphere()
    wb = wide.collapse(median_split_bvh(pos, idx, max_leaf=4), w, quantised=q)
    edges = np.concatenate([idx[:, [0, 1]], idx[:, [1, 2]], idx[:, [2, 0]]])
    targets = np.vstack([pos, pos[edges].mean(1)])
    o = np.zeros_like(targets) + np.float32([0.13, -0.21, 0.05])
    rays = np.c_[o, targets - o, np.zeros(len(o)), np.full(len(o), np.inf)].astype(np.float32)
    assert trace(wb, rays).valid.numpy().all()
    assert occluded(wb, rays).all()


@pytest.mark.parametrize("impl", ["numpy", "drjit"])
@pytest.mark.parametrize("w", [4, 8])
def test_quantised_boxes_are_conservative(impl, w):
    """Far-from-origin, thin and flat boxes: the dequantised box contains the exact one;
    the Dr.Jit kernels (``quantise_dr``, what ``collapse`` uses) give the numpy
    reference's records (``oracles.quantise``)."""
    rng = np.random.default_rng(4 + w)
    n = 300
    lo = rng.normal(0, 1, (n, w, 3)) * 10.0 ** rng.integers(-3, 6, (n, 1, 1))
    ext = np.abs(rng.normal(0, 1, (n, w, 3))) * 10.0 ** rng.integers(-8, 2, (n, 1, 1))
    ext[::7, :, 1] = 0  # flat boxes
    boxes = np.concatenate([lo, lo + ext], 2).astype(np.float32)
    valid = rng.uniform(size=(n, w)) < 0.8
    valid[:, 0] = True
    rec = quantise(boxes, valid)
    if impl == "drjit":
        from drjit.llvm import UInt64

        got = np.asarray(wide.quantise_dr(boxes, valid, UInt64)).reshape(rec.shape)
        assert np.array_equal(got, rec)
        rec = got
    head = rec[:, :2].copy().view(np.uint32)
    o = head[:, :3].view(np.float32)
    e = np.stack([(head[:, 3] >> (8 * k)) & 0xFF for k in range(3)], 1).astype(np.int64) - 127
    planes = rec[:, 2:].copy().view(np.uint8).reshape(n, 6, w).astype(np.float32)
    s = np.exp2(e).astype(np.float32)
    deq_lo = o[:, None, :] + planes[:, :3].transpose(0, 2, 1) * s[:, None, :]
    deq_hi = o[:, None, :] + planes[:, 3:].transpose(0, 2, 1) * s[:, None, :]
    assert (deq_lo[valid] <= boxes[..., :3][valid]).all()
    assert (deq_hi[valid] >= boxes[..., 3:][valid]).all()


def _ray_frame_case(rng, n: int, w: int) -> tuple:
    """Nodes far from the origin, thin and flat, and rays that start on their planes, in
    them, far away, along an axis or nearly: (boxes, valid, o, d, tmin, tmax)."""
    scale = 10.0 ** rng.integers(-4, 7, (n, 1, 1))
    lo = (rng.normal(0, 1, (n, w, 3)) + rng.normal(0, 30, (n, 1, 3))) * scale
    ext = np.abs(rng.normal(0, 1, (n, w, 3))) * scale * 10.0 ** rng.integers(-6, 1, (n, w, 1))
    ext[::5, :, 2] = 0  # flat boxes
    boxes = np.concatenate([lo, lo + ext], 2).astype(np.float32)
    valid = rng.uniform(size=(n, w)) < 0.85
    valid[:, 0] = True
    b64 = boxes.astype(np.float64)
    target = b64[np.arange(n), rng.integers(0, w, n)]  # a point in or near some child
    t = rng.uniform(-0.2, 1.2, (n, 3))
    p = target[:, :3] + t * (target[:, 3:] - target[:, :3])
    plane = rng.integers(0, 6, n)  # a quarter of the rays start on a child's plane
    on = rng.uniform(size=n) < 0.25
    p[on, plane[on] % 3] = target[on, plane[on]]
    d = rng.normal(0, 1, (n, 3))
    d[::7, 1:] = 0  # along x
    d[1::7, 0] = 0  # parallel to a plane
    d[2::7, 2] *= 1e-30  # nearly parallel: a huge reciprocal
    back = rng.uniform(0, 1, (n, 1)) * scale[:, 0] * 60 * (rng.uniform(size=(n, 1)) < 0.5)
    o = (p - back * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    tmin = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0, 1, n) * scale[:, 0, 0], 0.0)
    tmax = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0, 100, n) * scale[:, 0, 0], np.inf)
    return boxes, valid, o, d.astype(np.float32), tmin.astype(np.float32), tmax.astype(np.float32)


def _grazing_case(rng, n: int, w: int) -> tuple:
    """Nodes whose planes quantise exactly (integers in [0, 254] times a power of two)
    and rays that touch an edge of a child box (x = hi.x, y = lo.y at the same t) from
    just before it, far from the node's origin: the slabs in the ray's frame cancel there
    (``|b|`` ~ 254 next to ``t`` ~ 2^-m), and a test without the bound misses them."""
    k = 2.0 ** rng.integers(-6, 7, (n, 1, 1))
    lo = rng.integers(0, 200, (n, w, 3)).astype(np.float64)
    hi = lo + rng.integers(1, 55, (n, w, 3))
    lo[:, 0], hi[:, 0] = np.minimum(lo[:, 0], 0), np.maximum(hi[:, 0], 254)  # extent 254
    boxes = (np.concatenate([lo, hi], 2) * k).astype(np.float32)
    valid = np.ones((n, w), bool)
    b64 = boxes.astype(np.float64)
    slot = rng.integers(0, w, n)
    box = b64[np.arange(n), slot]
    step = 3.0 * 2.0 ** -rng.integers(6, 14, n) * k[:, 0, 0]  # exact: 3 * 2^-m
    o = np.stack([box[:, 3] - step, box[:, 1] - step, (box[:, 2] + box[:, 5]) / 2], 1)
    d = np.stack([np.full(n, 3.0), np.full(n, 3.0), rng.uniform(-1e-3, 1e-3, n)], 1)
    z0 = np.zeros(n, np.float32)
    return boxes, valid, o.astype(np.float32), d.astype(np.float32), z0, z0 + np.inf


def _slabs_hit64(boxes, o, d, tmin, tmax) -> np.ndarray:
    """(n, w): whether each ray meets each exact child box within [tmin, tmax], in
    float64 (an axis-parallel ray inside a slab is not limited by it)."""
    o64, d64 = o.astype(np.float64)[:, None], d.astype(np.float64)[:, None]
    lo, hi = boxes[..., :3].astype(np.float64), boxes[..., 3:].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o64) / d64, (hi - o64) / d64
    tn, tf = np.minimum(t0, t1), np.maximum(t0, t1)
    inside = (o64 >= lo) & (o64 <= hi)
    tn = np.where(d64 == 0, np.where(inside, -np.inf, np.inf), tn)
    tf = np.where(d64 == 0, np.where(inside, np.inf, -np.inf), tf)
    near = np.maximum(tn.max(2), tmin[:, None].astype(np.float64))
    return near <= np.minimum(tf.min(2), tmax[:, None].astype(np.float64))


@pytest.mark.parametrize("w", [4, 8])
def test_ray_frame_box_test_is_conservative(w):
    """The 8-bit nodes' box test in the ray's frame (``traverse._wide_boxes_qr``: one FMA
    per plane, its cancellation bounded per axis) never misses an exact child box the
    ray meets, on the stiff nodes and rays of ``_ray_frame_case`` and the grazing ones of
    ``_grazing_case``; and it still culls (it misses most of the boxes the exact test
    misses)."""
    from drjit.llvm import UInt32, UInt64

    rng = np.random.default_rng(11 + w)
    parts = [_ray_frame_case(rng, 4000, w), _grazing_case(rng, 2000, w)]
    boxes, valid, o, d, tmin, tmax = (np.concatenate(x) for x in zip(*parts, strict=True))
    nq = wide.quantise_dr(boxes, valid, UInt64)
    T = traverse._Types(Float)
    T.UInt64 = UInt64
    ray = traverse._Ray(T, [Float(o[:, k]) for k in range(3)],
                        [Float(d[:, k]) for k in range(3)], Float(tmin))  # fmt: skip
    node = dr.arange(UInt32, len(o))
    hits, _ = traverse._wide_boxes_qr(T, nq, ray, node, Float(tmax), w, Bool(True))
    got = np.stack([h.numpy() for h in hits], 1)
    exact = _slabs_hit64(boxes, o, d, tmin, tmax) & valid
    missed = np.argwhere(exact & ~got)
    assert not len(missed), f"ray {missed[0][0]} misses slot {missed[0][1]}"
    assert (got & ~exact & valid).sum() < 0.2 * (~exact & valid).sum()


def _opts(monkeypatch, **levers) -> None:
    """Set ``traverse.OPTS`` switches for the rest of the test (restored after it)."""
    for key, value in levers.items():
        monkeypatch.setitem(traverse.OPTS, key, value)


def test_ray_sorting_keeps_results(monkeypatch):
    rng = np.random.default_rng(6)
    pos, idx = soup(rng, 400)
    wb = wide.collapse(median_split_bvh(pos, idx), 4)
    rays = random_rays(rng, 1000)
    _opts(monkeypatch, sort_rays="0")
    a = trace(wb, rays)
    _opts(monkeypatch, sort_rays="1")
    b = trace(wb, rays)
    occ = occluded(wb, rays)
    for f in ("t", "prim", "u", "v"):
        assert np.array_equal(getattr(a, f).numpy(), getattr(b, f).numpy())
    assert np.array_equal(occ, a.valid.numpy())


def _persistent_case(rng, n: int) -> tuple:
    """Random rays with finite and infinite tmax, some invalid (NaN origin, tmin > tmax)
    and some inactive: every kind of lane the queue hands out."""
    rays = random_rays(rng, n)
    rays[::3, 7] = rng.uniform(0.1, 3.0, len(rays[::3]))
    rays[5::97, 0] = np.nan
    rays[7::89, 6] = 5.0
    rays[7::89, 7] = 1.0
    active = rng.uniform(size=n) > 0.1
    return rays, active


def _any_hit_counters(wb, o, d, tmin, tmax, active=True) -> dict:
    """The counters of the any-hit loop itself, traced (``occluded`` returns no trip
    count): its state's node visits, triangle tests and loop trips."""
    out = traverse._traverse_wide(wb, o, d, tmin, tmax, True, True, active)[1]
    return {"nodes": out[9], "tris": out[11], "iters": out[12]}


def test_counted_nodes_mark_the_traceable_rays(monkeypatch):
    """With counters, a ray visits at least one node exactly where it can be traced
    (``traverse._ray_ok``): ``occluders._traversal_ns`` reads the mask off the count.
    Closest and any hit, the plain loop (counters take it), invalid and inactive lanes."""
    rng = np.random.default_rng(41)
    pos, idx = soup(rng, 500)
    wb = wide.collapse(median_split_bvh(pos, idx), 4, quantised=True)
    rays, active = _persistent_case(rng, 3000)
    o = Array3f(*(Float(rays[:, k]) for k in range(3)))
    d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
    t0, t1 = Float(rays[:, 6]), Float(rays[:, 7])
    T = traverse._wide_types(wb, o)
    ok = traverse._ray_ok(T, traverse._Ray(T, o, d, t0), d, t1, Bool(active)).numpy()
    assert 0 < ok.sum() < len(ok)
    _, nodes, _ = traverse.occluded(wb, o, d, t0, t1, counters=True, active=Bool(active))
    assert np.array_equal(nodes.numpy() > 0, ok)
    hit = traverse.intersect(wb, o, d, t0, t1, counters=True, active=Bool(active))
    assert np.array_equal(hit.nodes.numpy() > 0, ok)


@pytest.mark.parametrize("any_hit", [True, False], ids=["any", "closest"])
@pytest.mark.parametrize("freeze", ["1", "0"])
def test_counted_sample_gives_the_sampled_rays_counters(freeze, any_hit, monkeypatch):
    """``traverse.counted_sample``: the node visits, triangle tests and loop trips of
    every ray of the sample (single rays ``stride`` apart, or runs of 16 consecutive
    ones), those of the counted query on the sampled rays themselves, closest or any
    hit, replayed or traced (``freeze``), for samples of new sizes (their counts are
    inputs of one recording per power of two) and with a width-1 ``tmin`` and
    ``active``; the padding lanes count nothing."""
    rng = np.random.default_rng(43)
    pos, idx = soup(rng, 500)
    wb = wide.collapse(median_split_bvh(pos, idx), 4, quantised=True)
    rays, active = _persistent_case(rng, 3000)
    _opts(monkeypatch, freeze=freeze)
    cols = [Float(rays[:, k]) for k in range(8)]
    args = (Array3f(*cols[:3]), Array3f(*cols[3:6]), cols[6], cols[7], Bool(active))
    broadcast = (args[0], args[1], Float(0.0), args[3], Bool(True))  # width-1 tmin, active
    # The batch's own tmin and active first: the broadcast ones overwrite the reference's.
    cases = [(300, 10, 1, args), (7, 401, 1, args), (290, 10, 1, args),
             (160, 160, 16, args), (300, 10, 1, broadcast), (260, 11, 1, broadcast),
             (96, 480, 16, broadcast)]  # fmt: skip
    for count, stride, run, rays_of in cases:
        if rays_of is broadcast:
            rays[:, 6], active[:] = 0.0, True
        c = traverse.counted_sample(wb, rays_of, any_hit, count, stride, run)
        got = {k: v.numpy() for k, v in c.items()}
        for v in got.values():  # padding
            assert len(v) == 1 << (count - 1).bit_length() and not v[count:].any()
        j = np.arange(count)
        sub = j // run * stride + j % run
        r = rays[sub]
        sample = (Array3f(*r[:, :3].T), Array3f(*r[:, 3:6].T), Float(r[:, 6]), Float(r[:, 7]))
        if any_hit:  # the any-hit loop itself: ``occluded`` returns no trip count
            want = _any_hit_counters(wb, *sample, Bool(active[sub]))
        else:
            h = traverse.intersect(wb, *sample, counters=True, active=Bool(active[sub]))
            want = {"nodes": h.nodes, "tris": h.tris, "iters": h.iters}
        for k, v in want.items():
            assert np.array_equal(got[k][:count], v.numpy()), k


def _query(wb, rays, active, any_hit: bool):
    o = Array3f(*(Float(rays[:, k]) for k in range(3)))
    d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
    args = (wb, o, d, Float(rays[:, 6]), Float(rays[:, 7]))
    if any_hit:
        return traverse.occluded(*args, active=Bool(active)).numpy()
    h = traverse.intersect(*args, active=Bool(active))
    return [getattr(h, f).numpy() for f in ("t", "prim", "u", "v", "valid")]


@pytest.mark.parametrize(
    "step,swap,chunk",
    [("combined", "4", "1"), ("combined", "1", "1"), ("rounds", "1", "1"),
     ("combined", "4", "16"), ("combined", "1", "7")],
)  # fmt: skip
@pytest.mark.parametrize("n_rays", [1, 37, 5000])
def test_persistent_lanes_match_plain_loop(n_rays, step, swap, chunk, monkeypatch):
    # The tree has quantised nodes, and with quantised="auto" the persistent lanes read
    # them while the plain loop reads the float boxes: conservative boxes, the same hits.
    # Lanes claiming rays in chunks (one chunk per 32 rays allowed here, so 5000 rays
    # take chunks of 16 or 7, the last one short) hand out every ray once.
    monkeypatch.setattr(persistent, "CHUNKS_PER_LANE", 1)
    rng = np.random.default_rng(n_rays)
    pos, idx = soup(rng, 600)
    wb = wide.collapse(median_split_bvh(pos, idx), 4, quantised=True)
    rays, active = _persistent_case(rng, n_rays)
    _opts(monkeypatch, persistent="0")
    plain = [_query(wb, rays, active, a) for a in (False, True)]
    _opts(monkeypatch, persistent="1", persistent_step=step, swap_every=swap, quantised="auto",
          chunk=chunk)  # fmt: skip
    assert persistent.use_persistent(wb, [Float(rays[:, 3])], True, False)
    if n_rays == 5000:  # up to 16 threads: 5000 rays allow chunks of 16
        assert persistent.queue_chunk(n_rays) == int(chunk)
    pers = [_query(wb, rays, active, a) for a in (False, True)]
    for a, b in zip(plain[0], pers[0], strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    assert np.array_equal(plain[1], pers[1])
    assert not pers[1][~active].any() and not pers[0][4][~active].any()


def test_combined_step_orders_take_the_same_steps(monkeypatch):
    """A combined trip's two orders (``traverse.OPTS["step_order"]``) group the same
    per-lane steps differently: the same hits and the same node and triangle counts,
    on the combined loop and on persistent lanes."""
    rng = np.random.default_rng(8)
    wb = wide.collapse(median_split_bvh(*soup(rng, 600)), 4)
    rays, active = _persistent_case(rng, 3000)
    o = Array3f(*(Float(rays[:, k]) for k in range(3)))
    d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
    args = (wb, o, d, Float(rays[:, 6]), Float(rays[:, 7]))
    out = {}
    for order in ("node", "tri"):
        _opts(monkeypatch, step_order=order, structure="combined", persistent="0")
        h = traverse.intersect(*args, counters=True, active=Bool(active))
        occ, nodes, tris = traverse.occluded(*args, counters=True, active=Bool(active))
        row = [getattr(h, f).numpy() for f in ("t", "prim", "nodes", "tris")]
        row += [occ.numpy(), nodes.numpy(), tris.numpy()]
        _opts(monkeypatch, structure="while_while", persistent="1")
        h = traverse.intersect(*args, active=Bool(active))
        out[order] = row + [h.t.numpy(), h.prim.numpy(), _query(wb, rays, active, True)]
    assert out["tri"][2].sum() > 0 and out["tri"][3].sum() > 0
    for a, b in zip(out["node"], out["tri"], strict=True):
        assert np.array_equal(a, b, equal_nan=True)


def _floored_soup(rng, n: int) -> tuple:
    """``soup`` and two large triangles, which the TRBVH build puts in a leaf child of the
    root, beside inner ones: one across the soup, one in front of part of it, so the
    leaf holds the closest hit of some rays."""
    pos, idx = soup(rng, n)
    m = len(pos)
    big = np.float32([[-3, -3, -3], [3, -3, 3], [3, 3, -3], [-3, -3, -2], [3, -3, -2], [3, 3, -2]])
    more = np.array([[m, m + 1, m + 2], [m + 3, m + 4, m + 5]], idx.dtype)
    return np.concatenate([pos, big]), np.concatenate([idx, more])


@pytest.mark.parametrize("n_rays", [1, 37, 5000])
@pytest.mark.parametrize("width,quantised", [(4, True), (4, False), (8, True)])
@pytest.mark.parametrize("floor", [False, True])
def test_root_visit_with_broadcast_loads_matches(n_rays, width, quantised, floor, monkeypatch):
    """The ``root=broadcast`` switch (the root's words read once per tree) and the
    depth-1 visit (``level1=select``, its children's words picked by selects) give the
    same hits and counters as visiting the root like any node, also with invalid and
    inactive lanes (their packets take both branches of the root step). ``floor``: the
    root has a leaf child too, so lanes reach a depth-1 node (popped) with its
    triangles still to test, which the depth-1 visit must leave to the triangle loop."""
    rng = np.random.default_rng(n_rays + 1)
    if floor:
        bvh = build(*_floored_soup(rng, 600))
    else:
        bvh = median_split_bvh(*soup(rng, 600))
    wb = wide.collapse(bvh, width, quantised=quantised)
    kids = wb.node_child.numpy()[:width]
    leafy = any(c & LEAF_BIT and c != wide.EMPTY for c in kids)
    assert len(wb.level1) >= 2 and leafy == floor
    rays, active = _persistent_case(rng, n_rays)
    out = {}
    for root, level1 in (("gather", "gather"), ("broadcast", "gather"), ("broadcast", "select")):
        # The 8-bit boxes in the top visits too: the same boxes as a gathered visit's
        # (their float planes: test_top_visits_on_float_boxes_agree).
        _opts(monkeypatch, root=root, level1=level1, persistent="0", top_box="q")
        o = Array3f(*(Float(rays[:, k]) for k in range(3)))
        d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
        args = (wb, o, d, Float(rays[:, 6]), Float(rays[:, 7]))
        h = traverse.intersect(*args, counters=True, active=Bool(active))
        occ, nodes, tris = traverse.occluded(*args, counters=True, active=Bool(active))
        row = [getattr(h, f).numpy() for f in ("t", "prim", "u", "v", "nodes", "tris")]
        out[root, level1] = row + [occ.numpy(), nodes.numpy(), tris.numpy()]
    want = out.pop(("gather", "gather"))
    for got in out.values():
        for a, b in zip(want, got, strict=True):
            assert np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("quantised", [False, True])
def test_level1_pick_reads_each_lanes_node(quantised):
    """``_Root.pick``: per lane, the words of its depth-1 node (``WideBvh.level1``), as a
    gather of the node's record, planes and child references would read them."""
    rng = np.random.default_rng(5)
    pos, idx = soup(rng, 600)
    wb = wide.collapse(median_split_bvh(pos, idx), 4, quantised=quantised)
    nodes = np.array([int(i.numpy()[0]) for i, _ in wb.level1])
    kids = wb.node_child.numpy()[:4]
    assert sorted(nodes) == sorted(int(c) for c in kids if c < traverse.LEAF_BIT)
    T = traverse._wide_types(wb, [Float(0.0)])
    level1 = [(T.UInt32(i), traverse._Root.of(T, r)) for i, r in wb.level1]
    cur = rng.choice(nodes, 40)
    top = traverse._Root.pick(level1, UInt32(cur))
    qw = wide.q_words(4)
    fields = {"box": (wb.node_box, 12), "kids": (wb.node_child, 4)}
    if quantised:
        fields["q"] = (wb.node_q, qw)
    for name, (arr, size) in fields.items():
        got = np.stack([w.numpy() for w in getattr(top, name)], 1)
        assert np.array_equal(got, arr.numpy().reshape(-1, size)[cur]), name


@pytest.mark.parametrize("root,level1", [("gather", "gather"), ("broadcast", "gather"),
                                         ("broadcast", "select")])  # fmt: skip
@pytest.mark.parametrize("quantised", [False, True])
def test_replays_keep_their_own_tree(root, level1, quantised, monkeypatch):
    """Evaluated (replayed) queries, call after call, on two trees of the same sizes (one
    recording serves both): the answers of the first, traced calls, and the trees' arrays
    left as they were. With the root's words read once per tree (``WideBvh.root``,
    ``root=broadcast``) and its inner children's (``WideBvh.level1``, ``level1=select``)
    too. A bug: ``child64`` was made from a view of ``node_child``'s
    numpy buffer, the two arrays shared memory, and a replay rebound ``node_child`` to
    ``child64`` (half its width: ``MIN_NODES`` rules then read half the nodes)."""

    def tree(seed: int):  # one big triangle spans [-2, 2]^3: the same bounds
        pos, idx = soup(np.random.default_rng(seed), 400)
        n = len(pos)
        pos = np.concatenate([pos, np.float32([[-2, -2, -2], [2, 2, 2], [2, -2, 2]])])
        idx = np.concatenate([idx, np.array([[n, n + 1, n + 2]], idx.dtype)])
        return wide.collapse(median_split_bvh(pos, idx), 4, quantised=quantised)

    trees = [tree(0), tree(100)]
    keys = {(t.stack_bound, t.num_triangles, t.bounds_lo, t.bounds_hi) for t in trees}
    assert len(keys) == 1 and trees[0].root[1][0].numpy() != trees[1].root[1][0].numpy()
    rays, active = _persistent_case(np.random.default_rng(11), 4000)
    _opts(monkeypatch, persistent="0", packets="0", occluders="0")
    want = [[_query(wb, rays, active, a) for a in (False, True)] for wb in trees]
    before = [(wb.node_child.index, wb.child64.index) for wb in trees]
    _opts(monkeypatch, root=root, level1=level1)
    for _ in range(3):
        for wb, exp in zip(trees, want, strict=True):
            got = [_query(wb, rays, active, a) for a in (False, True)]
            for a, b in zip(got[0] + [got[1]], exp[0] + [exp[1]], strict=True):
                assert np.array_equal(a, b, equal_nan=True)
    assert [(wb.node_child.index, wb.child64.index) for wb in trees] == before
    assert quantised == bool(trees[0].root[0]) and len(trees[0].root[2]) == 4
    assert len(trees[0].level1) >= 2
    bare = dataclasses.replace(trees[0], root=((), (), ()), level1=())  # like any node
    got = [_query(bare, rays, active, a) for a in (False, True)]
    for a, b in zip(got[0] + [got[1]], want[0][0] + [want[0][1]], strict=True):
        assert np.array_equal(a, b, equal_nan=True)


def test_persistent_rule(monkeypatch):
    rng = np.random.default_rng(3)
    pos, idx = soup(rng, 50)
    binary = median_split_bvh(pos, idx)
    wb = wide.collapse(binary, 4)
    rand = random_rays(rng, 4096)
    d_rand = [Float(rand[:, 3 + k]) for k in range(3)]
    d_par = [Float(np.full(4096, x, np.float32)) for x in (0.0, 0.6, 0.8)]
    assert traverse.packet_coherence(d_rand) < 0.5
    assert traverse.packet_coherence(d_par) == pytest.approx(1.0, abs=1e-6)
    assert traverse.OPTS["persistent"] == "auto"
    assert not persistent.use_persistent(wb, d_rand, False, False)  # small tree: plain loop
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    assert persistent.use_persistent(wb, d_rand, False, False)
    assert not persistent.use_persistent(wb, d_par, False, False)  # coherent: plain loop
    assert persistent.use_persistent(wb, d_rand, True, False)  # any hit too
    assert not persistent.use_persistent(wb, d_rand, False, True)  # counters: plain loop
    assert not persistent.use_persistent(binary, d_rand, False, False)


def test_persistent_rule_weighs_sampled_trips(monkeypatch):
    """Where a batch's sampled trips are given, persistent lanes only where they pay
    (``pays_off``): short rays at fair efficiency (kitchen's random rays: 10 trips at
    0.47) stay on the plain loop, long or badly packed ones (conference's: 26.6 at 0.26)
    take the lanes, for closest and any hit; forced modes ignore the sample."""
    rng = np.random.default_rng(3)
    wb = wide.collapse(median_split_bvh(*soup(rng, 50)), 4)
    rand = random_rays(rng, 4096)
    d = [Float(rand[:, 3 + k]) for k in range(3)]
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    short, long = (lambda: (10.1, 0.47)), (lambda: (26.6, 0.26))
    assert not persistent.pays_off(10.1, 0.47) and persistent.pays_off(19.0, 0.49)
    assert not persistent.use_persistent(wb, d, False, False, trips=short)
    assert persistent.use_persistent(wb, d, False, False, trips=long)
    assert not persistent.use_persistent(wb, d, True, False, trips=short)
    assert persistent.use_persistent(wb, d, True, False, trips=long)
    assert traverse.query_loop(wb, d, False, False, trips=short) == ("plain", 1)
    # sampled_loop (the query's and bench-trace's dispatch) samples only where the rule
    # gets that far: not for parallel rays, which the coherence rule decides first.
    calls = []
    monkeypatch.setattr(persistent, "trip_sample", lambda *a: calls.append(1) or short())
    o = [Float(rand[:, k]) for k in range(3)]
    args = (Float(0.0), Float(np.inf))
    assert traverse.sampled_loop(wb, o, d, *args, False) == ("plain", 1) and len(calls) == 1
    monkeypatch.setattr(persistent, "trip_sample", lambda *a: calls.append(1) or long())
    assert traverse.sampled_loop(wb, o, d, *args, False) == ("persistent", 1) and len(calls) == 2
    d_par = [Float(np.full(4096, x, np.float32)) for x in (0.0, 0.6, 0.8)]
    assert traverse.sampled_loop(wb, o, d_par, *args, False)[0] != "persistent" and len(calls) == 2

    # A batch smaller than its query's sample keeps the lanes, and is not sampled.
    def unused():
        raise AssertionError("sampled a batch smaller than its sample")

    for any_hit in (False, True):
        few = persistent.sample_packets(any_hit) * 16 - 16
        d_few = [x[:few] for x in d]
        assert persistent.use_persistent(wb, d_few, any_hit, False, trips=unused)
        d_full = [x[: few + 16] for x in d]
        assert not persistent.use_persistent(wb, d_full, any_hit, False, trips=short)
    monkeypatch.setitem(traverse.OPTS, "persistent", "1")
    assert persistent.use_persistent(wb, d, False, False, trips=short)
    assert persistent.use_persistent(wb, d, True, False, trips=short)


def test_any_hit_query_weighs_its_own_trips(monkeypatch):
    """An any-hit query hands the rule a sample of its own rays' any-hit trips
    (``trip_sample(..., any_hit=True)``), and answers the same on either loop."""
    rng = np.random.default_rng(4)
    wb = wide.collapse(median_split_bvh(*soup(rng, 200)), 4)
    rand = random_rays(rng, 4096)
    o, d = ([Float(rand[:, j + k]) for k in range(3)] for j in (0, 3))
    args = (Float(0.0), Float(np.full(4096, np.inf, np.float32)))
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    monkeypatch.setitem(traverse.OPTS, "occluders", "0")
    want = traverse.occluded(wb, o, d, *args).numpy()
    calls, loops, wide_query = [], [], traverse._wide_query

    def counted(loop, *a, **k):
        loops.append(loop)
        return wide_query(loop, *a, **k)

    monkeypatch.setattr(traverse, "_wide_query", counted)
    for trips, loop in (((10.1, 0.47), "plain"), ((26.6, 0.26), "persistent")):
        sample = lambda *a, t=trips: calls.append(a[-1]) or t  # noqa: E731
        monkeypatch.setattr(persistent, "trip_sample", sample)
        assert np.array_equal(traverse.occluded(wb, o, d, *args).numpy(), want)
        assert calls[-1] is True and loops[-1] == loop


def test_trip_sample_matches_the_counted_loop():
    """``trip_sample`` reads whole packets of consecutive rays spread over the batch: its
    trips and efficiency are those of the plain loop's counters on the same packets."""
    rng = np.random.default_rng(8)
    wb = wide.collapse(median_split_bvh(*soup(rng, 300)), 4, quantised=True)
    n = 16 * 600  # 600 packets: every 2nd of them sampled (any hit: every 9th)
    rays = random_rays(rng, n)
    o, d = ([Float(rays[:, j + k]) for k in range(3)] for j in (0, 3))
    got = persistent.trip_sample(wb, o, d, 0.0, Float(np.full(n, np.inf, np.float32)))
    h = traverse.intersect(wb, o, d, Float(0.0), Float(np.inf), counters=True)
    its = np.asarray(h.iters, np.float64).reshape(-1, 16)[:: 600 // persistent.SAMPLE_PACKETS]
    its = its[: persistent.SAMPLE_PACKETS]
    assert got[0] == pytest.approx(its.mean())
    assert got[1] == pytest.approx(its.mean() / its.max(axis=1).mean())
    # Any hit: the counters of the any-hit loop itself (traced, not replayed, here).
    got_any = persistent.trip_sample(wb, o, d, 0.0, Float(np.inf), any_hit=True)
    its_any = _any_hit_counters(wb, o, d, Float(0.0), Float(np.inf))["iters"]
    m = persistent.ANY_SAMPLE_PACKETS
    its = np.asarray(its_any, np.float64).reshape(-1, 16)[:: 600 // m][:m]
    assert got_any[0] == pytest.approx(its.mean())
    assert got_any[0] < got[0]  # any hit stops at its first hit
    assert got_any[1] == pytest.approx(its.mean() / its.max(axis=1).mean())
    few = [Float(rays[:15, k]) for k in range(6)]  # less than a packet: nothing to sample
    assert 0 < got[1] <= 1 and persistent.trip_sample(wb, few[:3], few[3:], 0.0, 1.0) == (0, 1)


@pytest.mark.parametrize("persistent", ["0", "1"])
def test_stack_size_is_part_of_the_kernel(persistent, monkeypatch):
    # Regression: Dr.Jit 1.5 hashes kernels without the size of dr.alloc_local arrays, so
    # tracing a shallow tree (16-entry stack) first made the kernel for a deep tree (32
    # entries) reuse the 16-entry one; its stack overflowed and the process segfaulted.
    from trbvh.drjit_kernels.build import build

    rng = np.random.default_rng(11)
    shallow = wide.collapse(median_split_bvh(*soup(rng, 20)), 4)
    pos, idx = soup(rng, 60000)
    binary = build(pos, idx)
    deep = wide.collapse(binary, 4)
    assert shallow.stack_bound <= 16 < deep.stack_bound
    rays = random_rays(rng, 20000)
    _opts(monkeypatch, persistent=persistent)
    trace(shallow, rays)
    got = trace(deep, rays)
    want = trace(binary, rays)  # the binary traversal's stack has one fixed size
    assert np.array_equal(got.t.numpy(), want.t.numpy())
    assert np.array_equal(_prims(got), _prims(want))


def test_any_hit_child_orders_agree(monkeypatch):
    rng = np.random.default_rng(21)
    pos, idx = soup(rng, 800)
    wb = wide.collapse(median_split_bvh(pos, idx), 4)
    rays, active = _persistent_case(rng, 3000)
    out = {}
    for order in ("near", "leaves"):
        _opts(monkeypatch, any_order=order)
        out[order] = _query(wb, rays, active, True)
    _opts(monkeypatch, persistent="0")
    closest = _query(wb, rays, active, False)
    assert np.array_equal(out["near"], out["leaves"])
    assert np.array_equal(out["leaves"], closest[4])  # any hit <=> a closest hit exists


@pytest.mark.parametrize("w", [2, 4, 8])
def test_plane_gathers_agree(w, monkeypatch):
    """Near/far planes gathered by direction sign (``planes=octant``) give the same hits
    as gathering all six and selecting, also for axis-aligned rays whose origin lies on
    a slab plane (the 0 * inf = NaN case)."""
    rng = np.random.default_rng(30 + w)
    pos, idx = soup(rng, 600)
    pos = np.round(pos * 8) / 8  # many box planes on a 1/8 grid
    wb = wide.collapse(median_split_bvh(pos, idx), w)
    rays = random_rays(rng, 2000)
    axis = np.arange(len(rays)) % 3
    rays[::2, 3:6] = 0.0
    rays[::2, 3 + axis[::2]] = rng.choice([-1.0, 1.0], len(rays[::2]))
    rays[::2, 0:3] = np.round(rays[::2, 0:3] * 8) / 8  # origins on the grid planes
    out = {}
    for planes in ("select", "octant"):
        _opts(monkeypatch, persistent="0", planes=planes)
        hit = trace(wb, rays, counters=True)
        out[planes] = (hit.t.numpy(), _prims(hit), hit.nodes.numpy(), occluded(wb, rays))
    for a, b in zip(out["select"], out["octant"], strict=True):
        assert np.array_equal(a, b)
    assert np.isfinite(out["octant"][0]).sum() > 100


@pytest.mark.parametrize("w", [4, 8])
def test_two_leaves_per_round_agree(w, monkeypatch):
    """The postponed-leaf lever (``leaves=2``: a lane holding one leaf traverses on to a
    second before the triangle phase) finds the same closest hits and occlusion."""
    rng = np.random.default_rng(40 + w)
    pos, idx = soup(rng, 900)
    wb = wide.collapse(median_split_bvh(pos, idx, max_leaf=4), w)
    rays, active = _persistent_case(rng, 3000)
    out = {}
    for leaves in ("1", "2"):
        _opts(monkeypatch, persistent="0", leaves=leaves)
        hit = trace(wb, rays, counters=True)
        out[leaves] = (hit.t.numpy(), _prims(hit), occluded(wb, rays), hit.tris.numpy())
    _opts(monkeypatch, persistent="1")  # and through the persistent lanes (leaves=2 still)
    persistent = _query(wb, rays, active, False)
    _opts(monkeypatch, leaves="1")
    want = _query(wb, rays, active, False)
    for a, b in zip(out["1"][:3], out["2"][:3], strict=True):
        assert np.array_equal(a, b)
    # a postponed leaf is picked before the first one's hits can cull it: more tests
    assert out["2"][3].sum() > out["1"][3].sum()
    for a, b in zip(persistent, want, strict=True):
        assert np.array_equal(a, b)


def _visits(monkeypatch, w: int, seed: int, cam: bool = False, **levers) -> list:
    """Hits and counters (iterations included) of the builder's ``w``-wide tree on the
    plain loop, then hits and occlusion on persistent lanes, under ``levers``; with
    ``cam``, also closest hits of camera-like rays two per lane. For switches that must
    not change which nodes a ray visits, nor their order. The builder's trees, not the
    median-split oracle's: in those no lane ever pops a leaf at a node whose children all
    miss (the case that needs the stack's second entry)."""
    from trbvh.drjit_kernels.build import build

    rng = np.random.default_rng(seed)
    pos, idx = soup(rng, 900)
    wb = wide.collapse(build(pos, idx), w)
    rays, active = _persistent_case(rng, 3000)
    _opts(monkeypatch, persistent="0", packets="0", **levers)
    hit = trace(wb, rays, counters=True)
    counts = [getattr(hit, f).numpy() for f in ("nodes", "boxes", "tris", "iters")]
    out = [hit.t.numpy(), _prims(hit), occluded(wb, rays), *counts]
    _opts(monkeypatch, persistent="1")
    out += [*_query(wb, rays, active, False), _query(wb, rays, active, True)]
    if cam:
        rays = _camera_rays(4096)
        _opts(monkeypatch, persistent="0", packets="2")
        out += [*_query(wb, rays, np.ones(len(rays), bool), False)]
    assert out[3].sum() > 0 and out[5].sum() > 0  # nodes visited, triangles tested
    return out


def _agree(a: list, b: list) -> None:
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y, equal_nan=True)


@pytest.mark.parametrize("w", [4, 8])
@pytest.mark.parametrize("leaves", ["1", "2"])
def test_early_pops_agree(w, leaves, monkeypatch):
    """Reading the stack's two top entries before a node visit (``pop=early``) visits the
    same nodes in the same order as popping after the box tests (``_visits``)."""
    late = _visits(monkeypatch, w, 50 + w, pop="late", leaves=leaves)
    # Distance culling (``cull``) needs early pops, so it is off on both sides.
    _agree(late, _visits(monkeypatch, w, 50 + w, pop="early", leaves=leaves, cull="0"))


@pytest.mark.parametrize("w", [4, 8])
def test_distance_culling_keeps_every_hit(w, monkeypatch):
    """Skipping stack entries entered beyond the lane's ``t`` (``cull=1``: every loop)
    finds the hits that visiting them finds (``cull=0``), on the plain loop, persistent
    lanes and packets (``_visits``); the plain loop visits a subset of the nodes it
    visited, in the same order, so no ray visits more, and fewer nodes in all."""
    off = _visits(monkeypatch, w, 90 + w, cam=True, cull="0")
    on = _visits(monkeypatch, w, 90 + w, cam=True, cull="1")
    _agree(off[:3] + off[7:], on[:3] + on[7:])
    assert np.all(on[3] <= off[3]) and on[3].sum() < 0.95 * off[3].sum()  # nodes
    assert np.all(on[5] <= off[5])  # triangles
    plain = _visits(monkeypatch, w, 90 + w, cam=True, cull="plain")
    _agree(on[:7], plain[:7])  # the default culls in the plain loop


def _coincident_floor(rng, n: int):
    """Two tessellations of one floor (z = 0.25: a grid of ``n`` x ``n`` squares, and
    fans of 7 triangles over 3 x 3 blocks of it) above small blocks: coplanar triangles
    of different nodes, which a ray hits at ``t`` a rounding apart (the Cornell box's
    blocks standing on its floor)."""
    g = np.linspace(-1.0, 1.0, n + 1, dtype=np.float32)
    x, y = np.meshgrid(g, g)
    grid = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.25, np.float32)], 1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    quads = np.stack([i, i + 1, i + n + 2, i + n + 1], 1)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    c = rng.uniform(-0.9, 0.9, (n * n // 9, 2))
    ang = np.linspace(0, 2 * np.pi, 8)[:-1]
    ring = np.stack([np.cos(ang), np.sin(ang)], 1) * 0.3
    fan = [np.array([[*p, 0.25]]) for p in c]
    fan = np.concatenate(
        [np.concatenate([f, np.c_[f[0, :2] + ring, np.full(7, 0.25)]]) for f in fan]
    )
    base = len(grid) + 8 * np.arange(len(c))[:, None]
    k = np.arange(7)
    fans = np.stack([base + 0 * k, base + 1 + k, base + 1 + (k + 1) % 7], -1).reshape(-1, 3)
    pos, idx = soup(rng, 200, spread=0.05)
    pos[:, 2] = np.minimum(pos[:, 2], 0.2)
    off = len(pos)
    verts = np.concatenate([pos, grid, fan.astype(np.float32)])
    return verts, np.concatenate([idx, tris + off, fans + off]).astype(np.uint32)


def test_distance_culling_keeps_ties_on_coincident_surfaces(monkeypatch):
    """On two coplanar tessellations of one floor, rays from above hit both at ``t`` a
    rounding apart; culling keeps the margin of the box and triangle tests' roundings
    (``traverse.CULL_SCALE``), so it picks the triangle that visiting every entry picks.
    Without the margin, 46 of 100K random rays of the Cornell box changed triangle."""
    rng = np.random.default_rng(11)
    pos, idx = _coincident_floor(rng, 24)
    wb = wide.collapse(build(pos, idx), 4, quantised=True)
    rays = random_rays(rng, 20000)
    rays[:, 0:3] = rng.uniform(-1.2, 1.2, (len(rays), 3))
    rays[:, 2] = rng.uniform(0.5, 2.0, len(rays))
    rays[:, 3:5] *= 0.4
    rays[:, 5] = -np.abs(rays[:, 5]) - 0.3
    rays[:, 3:6] /= np.linalg.norm(rays[:, 3:6], axis=1, keepdims=True)
    out = {}
    for cull in ("0", "1"):
        _opts(monkeypatch, persistent="0", packets="0", cull=cull)
        hit = trace(wb, rays, counters=True)
        out[cull] = (hit.t.numpy(), _prims(hit), hit.nodes.numpy())
    _agree(out["0"][:2], out["1"][:2])
    assert (out["1"][1] >= 0).mean() > 0.5  # most rays hit the floor
    assert out["1"][2].sum() < out["0"][2].sum()


@pytest.mark.parametrize("w", [4, 8])
def test_root_visit_without_stack_reads_agrees(w, monkeypatch):
    """The root visit takes its stack's top entries as absent (``root_tops=none``: every
    lane at the root has an empty stack) instead of reading them, and visits the same
    nodes in the same order (``_visits``)."""
    read = _visits(monkeypatch, w, 60 + w, root_tops="read")
    _agree(read, _visits(monkeypatch, w, 60 + w, root_tops="none"))


@pytest.mark.parametrize("w", [4, 8])
def test_top_visits_on_float_boxes_agree(w, monkeypatch):
    """The root and depth-1 visits on the top nodes' float planes (``top_box=float``)
    find the hits that their 8-bit boxes find (``_visits``: closest and any hit, plain
    loop and persistent lanes); only the counters may differ (tighter boxes)."""
    q = _visits(monkeypatch, w, 80 + w, top_box="q")
    f = _visits(monkeypatch, w, 80 + w, top_box="float")
    _agree(q[:3] + q[7:], f[:3] + f[7:])


def _walled_soup(rng, n: int):
    """A small soup inside five axis-aligned walls of two triangles each (a Cornell box):
    the walls are flat children near the root, where 8-bit boxes are loosest."""
    pos, idx = soup(rng, n, spread=0.05)
    quads = []
    for axis in range(3):
        for side in (-1.0, 1.0) if axis != 2 else (-1.0,):
            u, v = [a for a in range(3) if a != axis]
            corners = np.zeros((4, 3))
            corners[:, axis] = side * 1.5
            corners[:, u] = [-1.5, 1.5, 1.5, -1.5]
            corners[:, v] = [-1.5, -1.5, 1.5, 1.5]
            quads.append(corners)
    walls = np.concatenate(quads).astype(np.float32)
    base = len(pos) + 4 * np.arange(len(quads), dtype=np.uint32)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return np.concatenate([pos, walls]), np.concatenate([idx, tris]).astype(np.uint32)


def test_top_float_boxes_cut_triangle_tests_next_to_walls(monkeypatch):
    """Rays leaving the walls of a walled scene test fewer triangles on the float top
    boxes than on the 8-bit ones (the Cornell box's diffuse rays: 3.85 -> 2.71 a ray),
    and every hit agrees with the 8-bit visit's and with brute force."""
    rng = np.random.default_rng(5)
    pos, idx = _walled_soup(rng, 60)
    wb = wide.collapse(build(pos, idx), 4, quantised=True)
    # Diffuse-like rays leaving the walls: each origin a hair inside a wall, the ray
    # pointing into the box. A flat wall box misses them; its 8-bit box, a quantum
    # thick, holds their origins, so each would test its own wall's triangles.
    rays = random_rays(rng, 4000)
    axis, side = rng.integers(0, 3, len(rays)), rng.choice([-1.0, 1.0], len(rays))
    side[axis == 2] = -1.0
    rows = np.arange(len(rays))
    rays[:, 0:3] = rng.uniform(-1.4, 1.4, (len(rays), 3))
    rays[rows, axis] = side * 1.499
    rays[rows, 3 + axis] = -side * np.abs(rays[rows, 3 + axis])
    out = {}
    for mode in ("q", "float"):
        _opts(monkeypatch, persistent="0", packets="0", top_box=mode)
        hit = trace(wb, rays, counters=True)
        out[mode] = (hit.t.numpy(), _prims(hit), occluded(wb, rays), hit.tris.numpy().sum())
    _agree(out["q"][:3], out["float"][:3])
    t, prim = brute_force(pos, idx, rays)
    assert np.array_equal(out["float"][1], prim)
    assert out["float"][3] < 0.9 * out["q"][3]


def test_replayed_queries_follow_switches_set_in_process(monkeypatch):
    """A switch set between two evaluated queries takes effect in the replayed one too
    (``quantised`` "1" then "0"): each gives the counters of the same query traced
    without recordings. Its recordings are keyed on ``OPTS`` through
    ``backend.key_text`` (Dr.Jit 1.5's own keys can miss a change of value there:
    ``tests/test_build.py::test_frozen_calls_tell_repeated_values_apart``)."""
    rng = np.random.default_rng(9)
    wb = wide.collapse(build(*soup(rng, 900)), 4, quantised=True)
    rays = random_rays(rng, 3000)
    out = {}
    for freeze in ("1", "0"):
        for q in ("1", "0"):
            _opts(monkeypatch, freeze=freeze, quantised=q)  # counters: the plain loop
            out[freeze, q] = trace(wb, rays, counters=True).boxes.numpy()
    assert not np.array_equal(out["0", "1"], out["0", "0"])  # the switch changes the boxes
    for q in ("1", "0"):
        assert np.array_equal(out["1", q], out["0", q])


@pytest.mark.parametrize("w", [4, 8])
def test_branched_pushes_agree(w, monkeypatch):
    """The stack pushes in a symbolic ``if`` that packets skip when no lane pushes
    (``push=branch``) visit the same nodes in the same order as the masked writes of
    every visit (``_visits``), two rays per lane included."""
    masked = _visits(monkeypatch, w, 70 + w, cam=True, push="masked")
    _agree(masked, _visits(monkeypatch, w, 70 + w, cam=True, push="branch"))


def _camera_rays(n: int, coherent: bool = True) -> np.ndarray:
    """Rays from one point through a grid of directions in scanline order (camera-like,
    so neighbours are coherent), a few with direction signs unlike their neighbours'."""
    side = int(np.ceil(np.sqrt(n)))
    j = np.arange(n)
    u, v = (j % side) / side - 0.5, (j // side) / side - 0.5  # crosses 0: sign changes
    d = np.stack([u, v, np.full(n, 1.0)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.tile([0.1, -0.05, -3.0], (n, 1))
    cols = [o, d, np.zeros((n, 1)), np.full((n, 1), np.inf)]
    return np.concatenate(cols, 1).astype(np.float32)


def assert_same_answers(want: list, got: list) -> None:
    """Two loops' (t, prim, u, v, valid, occluded) of the same rays agree; only exact
    ties (two triangles at one t) may pick another triangle."""
    (t0, p0, u0, v0, ok0, occ0), (t1, p1, u1, v1, ok1, occ1) = want, got
    same = p0 == p1
    assert np.array_equal(t0, t1) and same.mean() > 0.99
    assert np.array_equal(u0[same], u1[same]) and np.array_equal(v0[same], v1[same])
    assert np.array_equal(ok0, ok1) and np.array_equal(occ0, occ1)


@pytest.mark.parametrize("q", [False, True], ids=["float", "8bit"])
@pytest.mark.parametrize("k", [2, 3, 4])
@pytest.mark.parametrize("n_rays", [1, 37, 3001])
def test_packets_match_the_per_ray_loop(k, n_rays, q, monkeypatch):
    """``k`` rays per lane (``packets.trace_packets``) give every ray the closest hit and
    occlusion of the per-ray loop on float boxes: camera-like rays (coherent, with
    packets whose rays' direction signs differ, traced apart) and random ones, invalid
    and inactive lanes, ray counts that do not fill the last packet; with the packets
    on float boxes or on 8-bit nodes (``q``: decoded once per lane, tested per ray)."""
    from trbvh.drjit_kernels import packets
    from trbvh.drjit_kernels.build import build

    rng = np.random.default_rng(60 + k + n_rays)
    pos, idx = soup(rng, 900)
    wb = wide.collapse(build(pos, idx), 4, quantised=q)
    cam = _camera_rays(n_rays)
    cam[::5, 7] = rng.uniform(1.0, 4.0, len(cam[::5]))
    rays, active = _persistent_case(rng, n_rays)
    hits = []
    for case in (cam, rays):
        _opts(monkeypatch, persistent="0", packets="0", quantised="0")
        want = [*_query(wb, case, active, False), _query(wb, case, active, True)]
        _opts(monkeypatch, packets=str(k), quantised="1")
        assert packets.use_packets(wb, [Float(case[:, 3])], False, False) == k
        got = [*_query(wb, case, active, False), _query(wb, case, active, True)]
        assert_same_answers(want, got)
        hits.append(want[4].sum())
    assert min(hits) >= n_rays // 10  # both sets hit the soup


def rule_case() -> tuple:
    """A small wide tree and the directions of 4,096 camera-like and random rays, for
    the loop rules' tests: (tree, camera directions, random directions)."""
    rng = np.random.default_rng(4)
    wb = wide.collapse(median_split_bvh(*soup(rng, 50)), 4)
    cam, rand = _camera_rays(4096), random_rays(rng, 4096)
    return wb, *([Float(r[:, 3 + k]) for k in range(3)] for r in (cam, rand))


def test_packet_rule(monkeypatch):
    from trbvh.drjit_kernels import packets

    wb, d_cam, d_rand = rule_case()
    assert traverse.OPTS["packets"] == "auto"
    assert packets.use_packets(wb, d_cam, False, False) == 0  # small tree: per ray
    monkeypatch.setattr(packets, "MIN_NODES", 1)
    assert packets.use_packets(wb, d_cam, False, False) == packets.K_DEFAULT
    assert packets.use_packets(wb, d_rand, False, False) == 0  # incoherent
    assert packets.use_packets(wb, d_cam, True, False) == 0  # any hit
    assert packets.use_packets(wb, d_cam, False, True) == 0  # counters


def test_packet_coherence_samples_spread_packets():
    """The statistic reads at most ``COHERENCE_SAMPLE`` packets, spread over all rays: a
    set whose first half is camera-like and second half random reads about half."""
    rng = np.random.default_rng(8)
    n = 16 * 4 * traverse.COHERENCE_SAMPLE
    d = np.tile([0.0, 0.6, 0.8], (n, 1))
    d[n // 2 :] = random_rays(rng, n - n // 2)[:, 3:6]
    got = traverse.packet_coherence([Float(d[:, k]) for k in range(3)])
    u = d.reshape(-1, 16, 3) / np.linalg.norm(d, axis=1).reshape(-1, 16, 1)
    want = np.linalg.norm(u.mean(1), axis=1).mean()  # every packet
    assert got == pytest.approx(want, abs=0.02) and 0.4 < got < 0.7


def test_query_loop_reads_the_coherence_once(monkeypatch):
    """``traverse.query_loop`` is the dispatch order (binary, shared occluders for any
    hit, packets, persistent, plain), and its rules share one read of the coherence
    statistic."""
    from trbvh.drjit_kernels import packets

    rng = np.random.default_rng(5)
    binary = median_split_bvh(*soup(rng, 50))
    wb = wide.collapse(binary, 4)
    cam, rand = _camera_rays(4096), random_rays(rng, 4096)
    d_cam = [Float(cam[:, 3 + k]) for k in range(3)]
    d_rand = [Float(rand[:, 3 + k]) for k in range(3)]
    monkeypatch.setattr(packets, "MIN_NODES", 1)
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    reads = []
    real = traverse.packet_coherence
    monkeypatch.setattr(traverse, "packet_coherence", lambda d: reads.append(1) or real(d))
    assert traverse.query_loop(wb, d_rand, False, False) == ("persistent", 1)
    assert len(reads) == 1  # packets' rule read it, the persistent rule reused it
    assert traverse.query_loop(wb, d_cam, False, False) == ("packets", packets.K_DEFAULT)
    assert traverse.query_loop(wb, d_cam, True, False) == ("plain", 1)
    assert traverse.query_loop(wb, d_rand, False, True) == ("plain", 1)  # counters
    assert traverse.query_loop(binary, d_rand, False, False) == ("binary", 1)
    # Any hit on enough rays shares occluders first, unless told not to.
    from trbvh.drjit_kernels import occluders

    monkeypatch.setattr(occluders, "MIN_NODES", 1)
    monkeypatch.setattr(occluders, "MIN_RAYS", 4096)
    assert traverse.query_loop(wb, d_cam, True, False) == ("occluders", occluders.STRIDE[True])
    assert traverse.query_loop(wb, d_rand, True, False) == ("occluders", occluders.STRIDE[False])
    assert traverse.query_loop(wb, d_rand, True, False, occluders=False) == ("persistent", 1)
    assert traverse.query_loop(wb, d_cam, False, False)[0] == "packets"  # closest hit


def test_replayed_loops_follow_each_call(monkeypatch):
    """Evaluated queries on wide trees replay a recorded loop (``dr.freeze``); a replay
    answers as a traced call does for other trees, ray counts, options and
    inputs of one value, and repeated calls replay instead of recording again. (The
    same input arrays serve every call of a case: a recording also keys on the order
    of its inputs' variable indices, so fresh arrays may record anew.)"""
    # (persistent, packets, any_order): the plain loop in both orders, persistent lanes,
    # and two rays per lane (random rays: many strays, traced apart in padded sets).
    loops = (("0", "0", "leaves"), ("0", "0", "near"), ("1", "0", "leaves"), ("0", "2", "leaves"))
    rng = np.random.default_rng(21)
    trees = [wide.collapse(median_split_bvh(*soup(rng, n)), 4) for n in (300, 900)]
    cases = []
    for j, n in ((0, 500), (0, 37), (1, 500)):
        rays, active = _persistent_case(rng, n)
        o = Array3f(*(Float(rays[:, k]) for k in range(3)))
        d = Array3f(*(Float(rays[:, 3 + k]) for k in range(3)))
        cases.append((trees[j], o, d, Float(rays[:, 6]), Float(rays[:, 7]), Bool(active)))

    def run(freeze: str) -> list:
        out = []
        for wb, o, d, t0, t1, act in cases:
            for lanes, k, order in loops:
                _opts(monkeypatch, freeze=freeze, persistent=lanes, packets=k, any_order=order)
                h = traverse.intersect(wb, o, d, t0, t1, active=act)
                occ = traverse.occluded(wb, o, d, t0, t1, active=act)
                _, nodes, _ = traverse.occluded(wb, o, d, Float(0.0), Float(np.inf), counters=True)
                out.append([h.t, h.prim, h.u, h.v, occ, nodes])  # one-value tmin, tmax
        return [[x.numpy() for x in row] for row in out]

    traced = run("0")
    run("1")
    run("1")  # the second call of a recording may record it again (Dr.Jit's own rule)
    frozen = traverse._frozen(traverse._wide_replayed)
    recordings = frozen.n_recordings
    replayed = run("1")
    assert frozen.n_recordings == recordings  # replayed, not recorded
    for a, b in zip(traced, replayed, strict=True):
        assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True))


def _kernel_made(rays: np.ndarray, active: np.ndarray) -> tuple:
    """(o, d, tmin, tmax, active) that a kernel wrote (gathers from one upload), as a
    renderer's rays are. Arrays made from numpy buffers are mapped, not copied, and a
    ``dr.freeze`` recording keys on whether each input is 64-byte aligned, so fresh
    numpy-made rays may record again (docs/platform-findings.md)."""
    table = np.concatenate([rays, active[:, None]], 1).astype(np.float32)
    flat, i = Float(table.ravel()), dr.arange(UInt32, len(rays)) * 9
    f = [dr.gather(Float, flat, i + k) for k in range(9)]
    out = (Array3f(*f[:3]), Array3f(*f[3:6]), f[6], f[7], f[8] > 0.5)
    dr.eval(out)
    return out


def test_full_batches_replay_at_new_ray_counts(monkeypatch):
    """A renderer's next bounce has another ray count: full batches of persistent lanes
    (``persistent.full_lanes()`` rays or more) replay one recording per power-of-two size
    class, and the plain loop one for every count (``traverse._batch_key``), answering as
    a traced call does. Batches below a full set of lanes still record per count."""
    rng = np.random.default_rng(23)
    wb = wide.collapse(median_split_bvh(*soup(rng, 600)), 4)
    lanes = persistent.full_lanes()
    counts = [lanes + 1000, lanes + 3000, lanes + 2000]  # one class: below 2 * lanes
    frozen = traverse._frozen(traverse._wide_replayed)

    def answers(n: int, freeze: str) -> list:
        *args, act = _kernel_made(*_persistent_case(np.random.default_rng(n), n))
        _opts(monkeypatch, freeze=freeze)
        h = traverse.intersect(wb, *args, active=act)
        occ = traverse.occluded(wb, *args, active=act)
        return [x.numpy() for x in (h.t, h.prim, h.u, h.v, occ)]

    for lane_mode in ("1", "0"):  # persistent lanes, the plain loop
        _opts(monkeypatch, persistent=lane_mode, packets="0")
        answers(counts[0], "1")
        answers(counts[0], "1")  # a recording's second call may record once more
        before = frozen.n_recordings
        for n in counts[1:]:
            replayed = answers(n, "1")
            traced = answers(n, "0")
            assert len(replayed[0]) == n
            for x, y in zip(traced, replayed, strict=True):
                assert np.array_equal(x, y, equal_nan=True)
        assert frozen.n_recordings == before, lane_mode  # replayed at the new counts
    _opts(monkeypatch, persistent="1")
    before = frozen.n_recordings
    answers(lanes // 2, "1")
    answers(lanes // 2 + 7, "1")
    assert frozen.n_recordings > before  # small batches: keyed on their count


@pytest.mark.parametrize("freeze", ["0", "1"])
def test_queries_without_rays_answer_empty(monkeypatch, freeze):
    """A batch without rays (a renderer's pass that ran dry) answers arrays of no
    element, on binary and wide trees, in every loop, with and without counters; a frozen
    replay of a loop on no rays used to abort the process."""
    rng = np.random.default_rng(29)
    binary = median_split_bvh(*soup(rng, 300))
    e = Float([])
    empty_o = (Array3f(e, e, e), Array3f(e, e, e))
    for bvh in (binary, wide.collapse(binary, 4), wide.collapse(binary, 8)):
        for lanes in ("1", "0"):
            _opts(monkeypatch, freeze=freeze, persistent=lanes, packets="0")
            for o, d, t0, t1 in ((*empty_o, e, e), (*empty_o, Float(0.0), Float(np.inf))):
                h = traverse.intersect(bvh, o, d, t0, t1)
                assert [dr.width(x) for x in (h.t, h.prim, h.u, h.v, h.valid)] == [0] * 5
                assert dr.width(traverse.occluded(bvh, o, d, t0, t1)) == 0
                hit, nodes, tris = traverse.occluded(bvh, o, d, t0, t1, counters=True)
                assert (dr.width(hit), dr.width(nodes), dr.width(tris)) == (0, 0, 0)
                assert isinstance(hit, Bool)
                assert dr.width(traverse.intersect(bvh, o, d, t0, t1, counters=True).nodes) == 0
