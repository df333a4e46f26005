"""Entry lists (``drjit_kernels.entry``): the interval test against a float64 per-ray
reference, and queries started from the lists against queries started at the root."""

from __future__ import annotations

import numpy as np
import pytest
from drjit.llvm import Bool, Float, UInt32, UInt64
from test_traverse import soup, uv_sphere
from test_wide import _camera_rays, _opts, _persistent_case, _query, assert_same_answers, rule_case
from trbvh.drjit_kernels import entry, traverse, wide
from trbvh.drjit_kernels.build import build
from trbvh.drjit_kernels.traverse import _Types
from trbvh.eval.cmd_stress import aimed_rays
from trbvh.eval.stiff import CASES, icosphere
from trbvh.eval.watertight import edge_vertex_rays


def _node_box(boxes: np.ndarray) -> np.ndarray:
    """(N, W, 6) float32 child boxes as ``wide``'s ``node_box`` words (UInt64)."""
    planes = np.ascontiguousarray(boxes.transpose(0, 2, 1), dtype=np.float32)  # (N, 6, W)
    return planes.view(np.uint64).reshape(-1)


def _slab64(o, d, tmin, tmax, box) -> tuple[bool, float]:
    """A ray's float64 slab test of ``box`` [lo xyz, hi xyz]: (hit, entry distance)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (box[:3] - o) * inv, (box[3:] - o) * inv
    tn = max(np.minimum(t0, t1).max(), tmin)
    tf = min(np.maximum(t0, t1).min(), tmax)
    return bool(tn <= tf), float(tn)


@pytest.mark.parametrize("scale", [1.0, 1e-6, 1e6], ids=["unit", "tiny", "huge"])
def test_interval_test_keeps_every_box_a_ray_enters(scale):
    """A group's interval test (``entry.interval_boxes``) keeps every box that some ray
    of the group enters within its [tmin, tmax] (float64 reference), at an entry
    distance no larger than that ray's: thin, grazing and far boxes, at unit, tiny and
    huge coordinates (the margins scale with them)."""
    rng = np.random.default_rng(3)
    n_groups, group, w = 64, 16, 4
    T = _Types(Float)
    T.UInt64 = UInt64
    centre = rng.uniform(-1, 1, (n_groups, 3))
    o = np.repeat(centre, group, 0) + rng.normal(0, 0.02, (n_groups * group, 3))
    axis = rng.normal(size=(n_groups, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    d = np.repeat(axis, group, 0) + rng.normal(0, 0.05, (n_groups * group, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmin = rng.uniform(0, 0.2, len(o))
    tmax = np.where(rng.uniform(size=len(o)) < 0.5, np.inf, rng.uniform(0.5, 4, len(o)))
    # Per group one node of boxes along its rays, at their edge or off it: some thin
    # (a flat wall), some beyond tmax.
    along = centre[:, None, :] + axis[:, None, :] * rng.uniform(0.1, 3.0, (n_groups, w, 1))
    lo = along + rng.uniform(-0.3, 0.05, (n_groups, w, 3))
    ext = rng.uniform(0.01, 0.3, (n_groups, w, 3))
    ext[:, 0, rng.integers(0, 3)] = 0.0  # flat
    boxes = np.concatenate([lo, lo + ext], 2) * scale
    o, tmin, tmax = o * scale, tmin * scale, tmax * scale
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    t0, t1 = tmin.astype(np.float32), tmax.astype(np.float32)
    cols = [[Float(x[:, k]) for k in range(3)] for x in (o32, d32)]
    lo_b, hi_b = entry.group_bounds(T, *cols, Float(t0), Float(t1), Bool(True), len(o), group)
    fr = entry._Frustum(lo_b, hi_b, float(np.abs(boxes).max()))
    assert fr.usable.numpy().mean() > 0.5  # most groups share direction signs
    node = UInt32(np.arange(n_groups))
    hits, tns = entry.interval_boxes(T, UInt64(_node_box(boxes)), fr, node, w, fr.usable)
    hits = np.stack([h.numpy() for h in hits], 1)
    tns = np.stack([t.numpy() for t in tns], 1)
    usable = fr.usable.numpy()
    entered = 0
    for g in np.nonzero(usable)[0]:
        for c in range(w):
            for r in range(g * group, (g + 1) * group):
                box = boxes[g, c].astype(np.float32).astype(np.float64)
                hit, tn = _slab64(o32[r].astype(float), d32[r].astype(float), t0[r], t1[r], box)
                if hit:
                    entered += 1
                    assert hits[g, c], (g, c, r)
                    assert tns[g, c] <= tn, (g, c, r)
    assert entered > 100
    assert not hits.all()  # and it does cull


def test_mixed_signs_start_at_the_root():
    """A group whose rays' direction signs differ on an axis, or with a zero direction
    component, has no sound interval: its list is the root alone."""
    T = _Types(Float)
    d = np.tile([0.3, 0.4, 0.866], (32, 1)).astype(np.float32)
    d[3, 0] = -0.3  # group 0: mixed signs
    d[20, 1] = 0.0  # group 1: a zero component
    o = np.zeros((32, 3), np.float32)
    cols = [[Float(x[:, k]) for k in range(3)] for x in (o, d)]
    lo, hi = entry.group_bounds(T, *cols, Float(0.0), Float(np.inf), Bool(True), 32, 16)
    assert not entry._Frustum(lo, hi, 1.0).usable.numpy().any()


def _entry_opts(monkeypatch, **kw) -> None:
    _opts(monkeypatch, entry="1", persistent="0", occluders="0", **kw)


@pytest.mark.parametrize("packets", ["0", "2"])
@pytest.mark.parametrize("params", [("16", "4", "8"), ("32", "6", "12"), ("16", "1", "2")])
def test_lists_give_the_root_starts_hits(packets, params, monkeypatch):
    """Rays started from their group's entry list (``OPTS["entry"] = "1"``, per ray and
    two per lane) get the closest hit, occlusion and validity of rays started at the
    root: camera-like rays (their groups share signs, except where a row crosses an
    axis) and random ones (mostly unsound groups), invalid, inactive and short rays,
    ray counts that do not fill the last group; lists of a few levels and slots."""
    group, depth, slots = params
    rng = np.random.default_rng(int(group) + int(depth))
    wb = wide.collapse(build(*soup(rng, 1500)), 4, quantised=True)
    for n in (3001, 37):
        cam = _camera_rays(n)
        cam[::5, 7] = rng.uniform(1.0, 4.0, len(cam[::5]))
        rays, active = _persistent_case(rng, n)
        for case in (cam, rays):
            _opts(monkeypatch, entry="0", persistent="0", occluders="0", packets="0")
            want = [*_query(wb, case, active, False), _query(wb, case, active, True)]
            _entry_opts(monkeypatch, packets=packets, entry_group=group, entry_depth=depth,
                        entry_slots=slots)  # fmt: skip
            loop = traverse.query_loop(wb, [Float(case[:, 3])], False, False)[0]
            assert loop == ("entry" if packets == "0" else "entry_packets")
            got = [*_query(wb, case, active, False), _query(wb, case, active, True)]
            assert_same_answers(want, got)


def test_lists_cut_node_visits(monkeypatch):
    """Camera rays from inside a closed sphere, started from entry lists, visit fewer
    wide nodes than from the root (the counters count per-ray visits), same hits."""
    pos, idx = uv_sphere(64, 128)
    wb = wide.collapse(build(pos * 4.0, idx), 4, quantised=True)
    cam = _camera_rays(4096)
    cam[:, 0:3] = 0.0
    o = [Float(cam[:, k]) for k in range(3)]
    d = [Float(cam[:, 3 + k]) for k in range(3)]
    args = (wb, o, d, Float(cam[:, 6]), Float(cam[:, 7]))
    out = {}
    for e in ("0", "1"):
        _opts(monkeypatch, entry=e, packets="0")
        h = traverse.intersect(*args, counters=True)
        out[e] = (h.nodes.numpy().mean(), h.prim.numpy())
    assert (out["0"][1] != 0xFFFFFFFF).all()  # every ray hits the sphere
    assert np.array_equal(out["0"][1], out["1"][1])
    assert out["1"][0] < 0.8 * out["0"][0]


def test_entry_rule(monkeypatch):
    wb, d_cam, d_rand = rule_case()
    assert traverse.OPTS["entry"] == "0"  # measured, not kept (docs/levers.md)
    assert not entry.use_entry(wb, d_cam, False, False)
    _opts(monkeypatch, entry="auto")
    assert not entry.use_entry(wb, d_cam, False, False)  # small tree
    monkeypatch.setattr(entry, "MIN_NODES", 1)
    assert entry.use_entry(wb, d_cam, False, False)
    assert not entry.use_entry(wb, d_rand, False, False)  # incoherent
    assert not entry.use_entry(wb, d_cam, False, True)  # counters
    assert not entry.use_entry(wb, d_cam, True, False)  # any hit
    _opts(monkeypatch, entry="1")
    assert entry.use_entry(wb, d_rand, False, True)


def test_groups_must_hold_whole_packets(monkeypatch):
    rng = np.random.default_rng(5)
    wb = wide.collapse(build(*soup(rng, 500)), 4)
    cam = _camera_rays(300)
    _entry_opts(monkeypatch, packets="3", entry_group="16")
    with pytest.raises(ValueError, match="entry groups of 16 rays split packets of 3"):
        _query(wb, cam, np.ones(300, bool), False)


def _coherent_order(rays: np.ndarray) -> np.ndarray:
    """``rays`` sorted by direction octant, then direction, so groups of consecutive
    rays share signs and neighbour each other (as camera rays do)."""
    d = rays[:, 3:6]
    octant = (d[:, 0] < 0) * 4 + (d[:, 1] < 0) * 2 + (d[:, 2] < 0)
    return rays[np.lexsort((np.round(d[:, 1], 2), np.round(d[:, 0], 2), octant))]


@pytest.mark.parametrize("case", sorted(CASES))
def test_stiff_cases_from_lists(case: str, monkeypatch) -> None:
    """Every stiff case (huge and tiny coordinates, far offsets, flat and degenerate
    triangles, 1-3 triangles): rays aimed at its triangles from outside its bounds, in
    coherent order, hit from entry lists as from the root."""
    pos, idx = CASES[case](True)
    wb = wide.collapse(build(pos, idx), 4, quantised=wide.quantisable(4))
    o, d = aimed_rays(pos, idx, 2000, seed=11)[:2]
    rays = np.concatenate([o, d, np.zeros((len(o), 1)), np.full((len(o), 1), np.inf)], 1)
    rays = _coherent_order(rays.astype(np.float32))
    on = np.ones(len(rays), bool)
    _opts(monkeypatch, entry="0", packets="0", persistent="0", occluders="0")
    want = _query(wb, rays, on, False)
    _entry_opts(monkeypatch, packets="0")
    got = _query(wb, rays, on, False)
    assert want[4].mean() > 0.1
    # Grazing rays at tiny triangles may differ: a float32 hit just outside the
    # triangle's box, which the lists' margins keep and the root start's box test culls
    # (teapot_in_stadium: 13 of 2,000 rays; the binary BVH's traversal agrees with the
    # lists, the float64 brute force with the root start).
    assert (want[4] == got[4]).mean() > 0.99 and (want[0] == got[0]).mean() > 0.99


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_watertight_from_lists(offset: float, monkeypatch) -> None:
    """Rays through a closed sphere's edges and vertices, from inside it, in coherent
    order: none passes through when started from entry lists."""
    pos, idx = icosphere(3)
    pos = (pos.astype(np.float64) + offset).astype(np.float32)
    o, d = edge_vertex_rays(pos, idx, 20_000, np.zeros(3) + offset, 0.5, seed=3)
    rays = np.concatenate([o, d, np.zeros((len(o), 1)), np.full((len(o), 1), np.inf)], 1)
    rays = _coherent_order(rays.astype(np.float32))
    wb = wide.collapse(build(pos, idx), 4, quantised=True)
    _entry_opts(monkeypatch, packets="0")
    t, prim, *_ = _query(wb, rays, np.ones(len(rays), bool), False)
    assert (prim != 0xFFFFFFFF).all()
