"""Triangle pre-splitting (drjit_kernels/split.py) against a numpy clipping oracle."""

from __future__ import annotations

import math

import drjit as dr
import drjit.llvm as m
import numpy as np
import pytest
import trbvh.drjit_kernels  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from trbvh.drjit_kernels.build import triangle_boxes
from trbvh.drjit_kernels.split import (
    AUTO_THRESHOLD,
    SplitResult,
    _best_plane,
    _grid,
    clip_box,
    presplit,
    split_statistic,
)

# --- numpy oracle ----------------------------------------------------------------------


def _clip_poly(poly: list, k: int, c: float, keep_above: bool) -> list:
    """Sutherland-Hodgman: the part of a convex polygon with p[k] >= c (or <= c)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        da, db = (a[k] - c, b[k] - c) if keep_above else (c - a[k], c - b[k])
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            t = da / (da - db)
            p = a + t * (b - a)
            p[k] = c
            out.append(p)
    return out


def oracle_box(tri: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple | None:
    """Box of (triangle tri, 3x3) ∩ [lo, hi] in float64, or None when empty."""
    poly = [np.asarray(v, dtype=np.float64) for v in tri]
    for k in range(3):
        poly = _clip_poly(poly, k, float(lo[k]), True)
        if not poly:
            return None
        poly = _clip_poly(poly, k, float(hi[k]), False)
        if not poly:
            return None
    p = np.array(poly)
    return p.min(axis=0), p.max(axis=0)


# --- helpers ---------------------------------------------------------------------------


def _inputs(tris: np.ndarray) -> tuple:
    """A (F, 3, 3) soup as split.py takes it: (pos, idx, box lo, box hi, grid lo, grid hi),
    the grid being the bounds of the triangle boxes."""
    tris = np.asarray(tris, dtype=np.float32)
    nf = len(tris)
    pos = m.Float(tris.ravel())
    idx = m.UInt32(np.arange(3 * nf, dtype=np.uint32))
    lo, hi = triangle_boxes(m, pos, idx, nf)
    glo = tuple(float(dr.min(c)[0]) for c in lo)
    ghi = tuple(float(dr.max(c)[0]) for c in hi)
    return pos, idx, lo, hi, glo, ghi


def _run(tris: np.ndarray, **kw) -> tuple[SplitResult, np.ndarray, np.ndarray, tuple, tuple, int]:
    """presplit on a (F, 3, 3) float32 soup; returns result, numpy boxes, grid, s_max."""
    nf = len(tris)
    pos, idx, lo, hi, glo, ghi = _inputs(tris)
    r = presplit(pos, idx, lo, hi, glo, ghi, **kw)
    s_max = math.floor(kw.get("beta", 0.3) * nf)
    return (
        r,
        np.stack([np.asarray(c) for c in lo], 1),
        np.stack([np.asarray(c) for c in hi], 1),
        glo,
        ghi,
        s_max,
    )


def _refs(r: SplitResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo = np.stack([np.asarray(c) for c in r.lo], 1)
    hi = np.stack([np.asarray(c) for c in r.hi], 1)
    return lo, hi, np.asarray(r.tri)


def _soup(n: int, seed: int, long_frac: float = 0.1) -> np.ndarray:
    """Small random triangles in the unit cube plus some long diagonal ones."""
    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3))
    t = c + 0.03 * (rng.random((n, 3, 3)) - 0.5)
    nl = int(n * long_frac)
    a = rng.random((nl, 3))
    b = 1.0 - a + 0.1 * (rng.random((nl, 3)) - 0.5)
    t[:nl, 0], t[:nl, 1] = a, b
    t[:nl, 2] = a + 0.02 * rng.random((nl, 3))
    return t.astype(np.float32)


def _check_pieces(tris: np.ndarray, r: SplitResult, tlo: np.ndarray, thi: np.ndarray) -> None:
    """Containment in the triangle box, tightness, and coverage of every triangle."""
    lo, hi, tri = _refs(r)
    nf = len(tris)
    assert lo.dtype == np.float32 and tri.dtype == np.uint32
    assert np.all(tri < nf)
    assert np.array_equal(np.bincount(tri, minlength=nf) >= 1, np.ones(nf, bool))
    assert np.all(lo <= hi)
    assert np.all(lo >= tlo[tri]) and np.all(hi <= thi[tri])
    t64 = tris.astype(np.float64)
    scale = np.abs(t64).max() + (t64.max() - t64.min())
    # Tight: each piece box is the box of the triangle clipped to it (within 2 ulps).
    for j in np.flatnonzero(np.bincount(tri, minlength=nf)[tri] > 1)[:400]:
        ob = oracle_box(t64[tri[j]], lo[j], hi[j])
        assert ob is not None
        slack = 4 * np.spacing(np.float32(scale))
        assert np.all(ob[0] <= lo[j] + slack) and np.all(ob[1] >= hi[j] - slack)
    # Coverage: barycentric samples of each split triangle lie in one of its pieces.
    g = np.linspace(0.0, 1.0, 9)
    uu, vv = np.meshgrid(g, g)
    keep = uu + vv <= 1.0
    bary = np.stack([1 - uu[keep] - vv[keep], uu[keep], vv[keep]], 1)
    for t in np.unique(tri[np.bincount(tri, minlength=nf)[tri] > 1])[:200]:
        pts = bary @ t64[t]
        mine = tri == t
        eps = 1e-12 * float(scale)  # float64 round-off of the samples themselves
        plo = lo[mine].astype(np.float64)[None] - eps
        phi = hi[mine].astype(np.float64)[None] + eps
        inside = np.all((pts[:, None, :] >= plo) & (pts[:, None, :] <= phi), axis=2)
        assert inside.any(axis=1).all(), f"triangle {t} not covered by its pieces"


# --- clip_box --------------------------------------------------------------------------


def test_clip_box_matches_oracle() -> None:
    rng = np.random.default_rng(1)
    n = 3000
    tris = rng.random((n, 3, 3))
    # Flat triangles on a face plane of the box, and large ones covering the box.
    tris[:300, :, 2] = 0.25
    tris[300:600] = tris[300:600] * 4.0 - 1.5
    tris = tris.astype(np.float32)
    c = rng.random((n, 3))
    e = 0.5 * rng.random((n, 3))
    blo = (c - e).astype(np.float32)
    bhi = (c + e).astype(np.float32)
    blo[:300, 2] = bhi[:300, 2] = 0.25
    v = [[m.Float(tris[:, a, k]) for k in range(3)] for a in range(3)]
    lo, hi = clip_box(
        m, v, [m.Float(blo[:, k]) for k in range(3)], [m.Float(bhi[:, k]) for k in range(3)]
    )
    lo = np.stack([np.asarray(x) for x in lo], 1)
    hi = np.stack([np.asarray(x) for x in hi], 1)
    ulp = 2 * np.spacing(np.float32(8.0))
    empty = 0
    for i in range(n):
        ob = oracle_box(tris[i].astype(np.float64), blo[i], bhi[i])
        if ob is None:
            empty += 1
            # Touching by round-off may leave a sliver; a real gap must give empty.
            assert np.any(lo[i] > hi[i]) or np.all(hi[i] - lo[i] <= ulp)
            continue
        assert np.all(lo[i] <= ob[0]) and np.all(hi[i] >= ob[1]), i  # contains T ∩ B
        assert np.all(lo[i] >= ob[0] - ulp) and np.all(hi[i] <= ob[1] + ulp), i  # tight
        assert np.all(lo[i] >= blo[i]) and np.all(hi[i] <= bhi[i])
    assert 0 < empty < n


# --- planes ----------------------------------------------------------------------------


def _oracle_level(lo: float, hi: float, g0: float, ext: float, levels: int) -> int | None:
    """Lowest level l with a plane float32(g0 + ext * j / 2^l), j odd, in (lo, hi)."""
    for lv in range(1, levels + 1):
        n = 1 << lv
        j0 = max(1, math.floor((lo - g0) / ext * n) - 2)
        for j in range(j0, min(n - 1, j0 + 6) + 1):
            p = float(np.float32(g0 + j * (ext / n)))
            if j % 2 == 1 and lo < p < hi:
                return lv
    return None


def test_best_plane_is_most_important_crossed_plane() -> None:
    rng = np.random.default_rng(2)
    n = 400
    glo, ghi = (-3.0, 1.0e6, 0.0), (5.0, 1.0e6 + 2.0, 1.0)
    grid = _grid(glo, ghi)
    assert grid.levels[0] == 20 and grid.levels[1] < 20  # 1e6 offset: fewer levels on y
    c = rng.random((n, 3))
    w = 10.0 ** rng.uniform(-7, 0, (n, 3))
    lo = np.empty((n, 3), np.float32)
    hi = np.empty((n, 3), np.float32)
    for k in range(3):
        e = ghi[k] - glo[k]
        lo[:, k] = glo[k] + e * np.clip(c[:, k] - w[:, k], 0, 1)
        hi[:, k] = glo[k] + e * np.clip(c[:, k] + w[:, k], 0, 1)
    # Boxes that start exactly on a plane must not count that plane.
    lo[:20, 0] = np.float32(1.0)
    valid, axis, level, pos = _best_plane(
        m, [m.Float(lo[:, k]) for k in range(3)], [m.Float(hi[:, k]) for k in range(3)], grid
    )
    valid, axis, level, pos = (np.asarray(a) for a in (valid, axis, level, pos))
    for i in range(n):
        lv = [
            _oracle_level(float(lo[i, k]), float(hi[i, k]), glo[k], ghi[k] - glo[k], grid.levels[k])
            for k in range(3)
        ]
        best = min((x for x in lv if x is not None), default=None)
        assert bool(valid[i]) == (best is not None), i
        if best is not None:
            assert level[i] == best, (i, lv, level[i])
            assert lv[axis[i]] == best and lv.index(best) == axis[i]  # ties: x, y, z
            assert lo[i, axis[i]] < pos[i] < hi[i, axis[i]]


# --- presplit --------------------------------------------------------------------------


def test_presplit_pieces_valid_and_budget() -> None:
    tris = _soup(3000, seed=3)
    r, tlo, thi, _, _, s_max = _run(tris)
    _check_pieces(tris, r, tlo, thi)
    n = len(r.tri)
    assert r.added == n - len(tris)
    assert len(tris) <= n <= len(tris) + s_max
    assert r.added >= 0.98 * s_max, r.stats
    assert r.stats["s_max"] == s_max and r.stats["s_sum"] <= s_max


def test_splits_past_the_last_grid_plane_are_dropped() -> None:
    """Far from the origin the grid keeps few levels (planes 8 float32 ulps apart at
    least): a unit soup at 2^19 has one plane per axis, so a triangle granted more splits
    than the planes its pieces cross keeps pieces that cross none. Their remaining splits
    are dropped and counted, and the references still cover every triangle exactly once
    per piece (the output buffers are trimmed to what was written)."""
    tris = _soup(400, seed=11, long_frac=0.3).astype(np.float64) + 2.0**19
    tris = tris.astype(np.float32)
    r, tlo, thi, _, _, _ = _run(tris)
    assert r.stats["splits_dropped"] > 0, r.stats
    assert len(r.tri) == len(tris) + r.stats["s_sum"] - r.stats["splits_dropped"]
    _check_pieces(tris, r, tlo, thi)


def test_beta_zero_gives_no_splits() -> None:
    tris = _soup(500, seed=4)
    r, tlo, thi, _, _, _ = _run(tris, beta=0.0)
    lo, hi, tri = _refs(r)
    assert r.added == 0 and np.array_equal(tri, np.arange(len(tris)))
    assert np.array_equal(lo, tlo) and np.array_equal(hi, thi)


def _areas(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = (hi - lo).astype(np.float64)
    return 2 * (d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0])


def test_long_diagonal_triangles_lose_box_area() -> None:
    tris = _soup(2000, seed=5, long_frac=0.05)
    r, tlo, thi, _, _, _ = _run(tris)
    lo, hi, tri = _refs(r)
    long_ids = np.arange(100)
    before = _areas(tlo[long_ids], thi[long_ids]).sum()
    mine = np.isin(tri, long_ids)
    after = _areas(lo[mine], hi[mine]).sum()
    assert np.bincount(tri, minlength=len(tris))[long_ids].min() > 1  # all long ones split
    assert after < 0.5 * before
    assert _areas(lo, hi).sum() < _areas(tlo, thi).sum()


def test_deterministic() -> None:
    tris = _soup(1500, seed=6)
    a, *_ = _run(tris)
    b, *_ = _run(tris)
    for x, y in zip(_refs(a), _refs(b), strict=True):
        assert np.array_equal(x, y)
    assert a.stats == b.stats


def test_frozen_split_step_follows_the_grid_of_each_scene() -> None:
    """The split step is replayed with ``dr.freeze``: a recording made on one scene must
    not carry that scene's grid planes into the next (the grid is a kernel input)."""
    first = _soup(800, seed=8)
    second = _soup(800, seed=9) * np.float32(37.0) + np.float32(-1.0e3)  # other grid
    third = second.copy()
    third[:, :, 2] = 0.0  # a flat axis: no planes on z
    for tris in (first, second, third):
        frozen, *_ = _run(tris, freeze=True)
        traced, *_ = _run(tris, freeze=False)
        assert frozen.added > 0
        for x, y in zip(_refs(frozen), _refs(traced), strict=True):
            assert np.array_equal(x, y)
        assert frozen.stats == traced.stats


@pytest.mark.parametrize("case", ["flat", "tiny", "huge", "offset", "degenerate"])
def test_stiff_inputs(case: str) -> None:
    tris = _soup(600, seed=7).astype(np.float64)
    if case == "flat":
        tris[..., 1] = 0.5  # zero extent on y: no planes on that axis
    elif case == "tiny":
        tris *= 1e-30
    elif case == "huge":
        tris *= 1e30
    elif case == "offset":
        tris = tris * 10.0 + 1e5  # ulp 0.008: 7 grid levels
    elif case == "degenerate":
        tris[:300, 2] = tris[:300, 1]  # zero area (repeated vertex), still long
    tris = tris.astype(np.float32)
    r, tlo, thi, _, _, s_max = _run(tris)
    assert r.added > 0
    assert len(r.tri) <= len(tris) + s_max
    _check_pieces(tris, r, tlo, thi)
    if case == "degenerate":  # a zero-area triangle is never hit: never split
        counts = np.bincount(np.asarray(r.tri), minlength=len(tris))
        assert np.all(counts[:300] == 1)


def test_single_and_unsplittable() -> None:
    # One triangle: budget floor(0.3) = 0. Many copies of one triangle: equal priorities.
    r, *_ = _run(np.array([[[0, 0, 0], [1, 1, 1], [1, 0, 0]]], np.float32))
    assert r.added == 0 and len(r.tri) == 1
    same = np.tile(np.array([[[0, 0, 0], [1, 1, 0], [1, 0, 1]]], np.float32), (10, 1, 1))
    r, tlo, thi, _, _, s_max = _run(same)
    assert len(r.tri) <= 10 + s_max
    _check_pieces(same, r, tlo, thi)


def test_split_statistic_separates() -> None:
    rng = np.random.default_rng(8)
    # Uniform: many small, similar triangles.
    small = (rng.random((4000, 1, 3)) + 0.01 * rng.random((4000, 3, 3))).astype(np.float32)
    # Stiff: the same plus a few large triangles spanning the scene (floor, walls).
    big = np.array(
        [[[0, 0, 0], [1, 0, 0], [1, 0, 1]], [[0, 0, 0], [1, 1, 1], [0, 1, 0]]], np.float32
    )
    stiff = np.concatenate([small, big])

    def stat(t: np.ndarray) -> float:
        return split_statistic(*_inputs(t))

    assert stat(small) < AUTO_THRESHOLD < stat(stiff)


# --- split='auto': the SAH of the two trees decides -------------------------------------


def _indexed(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, np.float32)
    return t.reshape(-1, 3), np.arange(3 * len(t), dtype=np.uint32).reshape(-1, 3)


def _room(n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """A floor and a wall, each one axis-aligned quad (2 triangles), and small clutter."""
    rng = np.random.default_rng(5)
    s = 4.0
    quads = [
        [[0, 0, 0], [s, 0, 0], [s, 0, s]],
        [[0, 0, 0], [s, 0, s], [0, 0, s]],
        [[0, 0, 0], [s, 0, 0], [s, s, 0]],
        [[0, 0, 0], [s, s, 0], [0, s, 0]],
    ]
    small = 1.0 + 2 * rng.random((n, 1, 3)) + 0.05 * rng.random((n, 3, 3))
    return _indexed(np.concatenate([np.array(quads, float), small]))


def test_splitting_axis_aligned_quads_raises_sah_and_auto_keeps_it_off() -> None:
    # The regression behind classroom (SAH 3.42 -> 5.30) and extreme-plane (5.37 -> 7.10):
    # each triangle of a quad loses box area when split, but the pieces of the two
    # triangles still span the quad in every half, so the tree gains nodes and no
    # smaller boxes (measured: floor split once at x = 0, leaf cost 2A -> 1.2A + 2A).
    from trbvh.drjit_kernels.build import BuildConfig, build
    from trbvh.drjit_kernels.sah import sah_cost

    pos, idx = _room()
    off = sah_cost(build(pos, idx, BuildConfig(split="off")))
    on = sah_cost(build(pos, idx, BuildConfig(split="on")))
    assert on > 1.1 * off
    auto = build(pos, idx, BuildConfig(split="auto"))
    r = auto.report
    assert r["split_statistic"] >= AUTO_THRESHOLD  # the statistic alone would split
    assert r["split"] == "off" and "after treelet round 1" in r["split_reason"]
    assert sah_cost(auto) == pytest.approx(off, rel=1e-6)  # the finished 'off' tree
    on_r1 = build(pos, idx, BuildConfig(split="on", rounds=1)).report["sah"]
    assert r["split_candidates"]["on"] == pytest.approx(on_r1, rel=1e-6)


def test_auto_keeps_splitting_where_it_lowers_sah() -> None:
    from trbvh.drjit_kernels.build import AUTO_MIN_SAH_GAIN, BuildConfig, build
    from trbvh.drjit_kernels.sah import sah_cost
    from trbvh.drjit_kernels.validate import validate_bvh

    rng = np.random.default_rng(4)
    a = rng.random((200, 3))
    # Long thin triangles across the cube: boxes far larger than the triangles.
    pos, idx = _indexed(np.stack([a, 1 - a + 0.02 * rng.random((200, 3)), a + 0.01], 1))
    off = sah_cost(build(pos, idx, BuildConfig(split="off")))
    auto = build(pos, idx, BuildConfig(split="auto"))
    validate_bvh(auto, pos, idx, split=True)
    r = auto.report
    assert r["split"] == "on" and r["split_added"] > 0
    assert sah_cost(auto) < (1 - AUTO_MIN_SAH_GAIN) * off
    on = build(pos, idx, BuildConfig(split="on"))
    assert sah_cost(auto) == pytest.approx(sah_cost(on), rel=1e-6)  # the finished 'on' tree
    assert auto.report["rounds_run"] == on.report["rounds_run"]
    off_r1 = build(pos, idx, BuildConfig(split="off", rounds=1)).report["sah"]
    assert r["split_candidates"]["off"] == pytest.approx(off_r1, rel=1e-6)


def test_split_max_caps_pieces_per_triangle() -> None:
    from trbvh.drjit_kernels.build import BuildConfig, build

    tris = _soup(300, 13, long_frac=0.5)
    r1, *_ = _run(tris, max_splits=1)
    r4, *_ = _run(tris, max_splits=4)
    per1 = np.bincount(np.asarray(r1.tri), minlength=len(tris))
    assert per1.max() <= 2 and r4.added >= r1.added  # one split: at most two pieces
    pos, idx = tris.reshape(-1, 3), np.arange(3 * len(tris), dtype=np.uint32).reshape(-1, 3)
    rep = build(pos, idx, BuildConfig(split="on", split_max=1)).report
    assert rep["split_added"] == r1.added
    with pytest.raises(ValueError, match="split_max"):
        BuildConfig(split_max=0).check()


def test_shared_excess_gives_the_same_split() -> None:
    """The build computes ``weighted_excess`` once for the statistic and the split: same
    statistic, same pieces as computing it inside each; one made with another X is
    recomputed, not reused."""
    from trbvh.drjit_kernels.split import weighted_excess

    rng = np.random.default_rng(12)
    tris = rng.random((600, 3, 3)).astype(np.float32)
    args = _inputs(tris)
    ex = weighted_excess(*args)
    assert split_statistic(*args, excess=ex) == split_statistic(*args)
    for shared in (ex, weighted_excess(*args, x=3.0)):
        a, b = presplit(*args), presplit(*args, excess=shared)
        assert a.added == b.added > 0
        for x, y in zip([*a.lo, *a.hi, a.tri], [*b.lo, *b.hi, b.tri], strict=True):
            assert np.array_equal(np.asarray(x), np.asarray(y))
