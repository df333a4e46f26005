"""The TRBVH builder: validity, SAH, determinism, stiff cases, bad input."""

from __future__ import annotations

import drjit as dr
import numpy as np
import pytest
import trbvh.drjit_kernels  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from conftest import random_soup, shared_scenes_dir
from oracles import sah_cost_numpy
from trbvh.drjit_kernels.build import BuildConfig, InvalidGeometryError, build
from trbvh.drjit_kernels.sah import sah_cost
from trbvh.drjit_kernels.validate import validate_bvh
from trbvh.eval.stiff import CASES


def _check(pos: np.ndarray, idx: np.ndarray, **cfg) -> dict:
    bvh = build(pos, idx, BuildConfig(**cfg))
    r = bvh.report
    validate_bvh(bvh, pos, idx, split=r["split"] == "on")
    # The SAH the builder tracks (C(root)/A(root)) is the SAH of the layout it wrote.
    # (A zero-area root, all geometry on a line, has no normalised SAH: sah.py then
    # counts nodes instead, so only the sign is comparable.)
    # Merging split pieces of one triangle in a leaf can only lower the layout's SAH.
    if np.ptp(pos[idx.ravel()], axis=0).tolist().count(0.0) < 2:
        if r["split"] == "off":
            assert sah_cost(bvh) == pytest.approx(r["sah"], rel=1e-4)
        else:
            assert sah_cost(bvh) <= r["sah"] * (1 + 1e-4)
        assert sah_cost_numpy(bvh) == pytest.approx(sah_cost(bvh), rel=1e-4)
    assert r["sah"] <= r["sah_initial"] * (1 + 1e-6)
    assert r["leaf_size_max"] <= bvh.report["config"]["max_leaf"]
    return r


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 8, 9, 31, 32, 33, 255, 256, 257, 1000])
def test_sizes_build_valid(n: int) -> None:
    _check(*random_soup(n, seed=n))


@pytest.mark.parametrize("case", sorted(k for k in CASES if k not in ("random_4M",)))
def test_stiff_cases_build_valid(case: str) -> None:
    pos, idx = CASES[case](True)
    _check(pos, idx)


@pytest.mark.parametrize("treelet", [3, 4, 5, 6, 7, 8])
def test_treelet_sizes(treelet: int) -> None:
    pos, idx = random_soup(3000, seed=1)
    r = _check(pos, idx, treelet=treelet)
    if treelet >= 5:
        assert r["sah"] < 0.97 * r["sah_initial"]


def test_rounds_improve_and_report() -> None:
    pos, idx = random_soup(5000, seed=2)
    lbvh = _check(pos, idx, rounds=0, split="off")
    tr = _check(pos, idx, split="off", min_gain=0.0)
    assert lbvh["sah"] == pytest.approx(lbvh["sah_initial"])
    assert tr["sah_initial"] == pytest.approx(lbvh["sah"])
    assert tr["sah"] < 0.97 * lbvh["sah"]
    assert tr["rounds_run"] == 3 and len(tr["decisions"]) == 3
    for key in ("triangles", "sah", "sah_initial", "nodes", "leaves", "build_ms", "stages_ms"):
        assert key in tr


def test_round_skipped_when_gamma_exceeds_triangles() -> None:
    pos, idx = random_soup(20, seed=3)
    r = _check(pos, idx, split="off", min_gain=0.0)  # gamma 7, 14, 28 > 20
    assert r["rounds_run"] == 2
    assert any("skipped" in d for d in r["decisions"])


def test_max_leaf_respected() -> None:
    pos, idx = CASES["shared_centroid"](True)
    for max_leaf in (1, 2, 4):
        assert _check(pos, idx, max_leaf=max_leaf)["leaf_size_max"] <= max_leaf


def test_duplicates_and_degenerates_are_kept() -> None:
    pos, idx = random_soup(200, seed=4)
    idx = np.concatenate([idx, idx[:50], np.array([[0, 0, 0], [1, 1, 2]], np.uint32)])
    bvh = build(pos, idx, BuildConfig(split="off"))
    refs = np.sort(np.asarray(bvh.ref_tri))
    assert np.array_equal(refs, np.arange(len(idx)))


def _arrays(bvh) -> list[np.ndarray]:
    return [
        np.asarray(a)
        for a in (
            bvh.node_bounds,
            bvh.node_child,
            bvh.leaf_first,
            bvh.leaf_count,
            bvh.ref_tri,
            bvh.ref_verts,
        )
    ]


@pytest.mark.parametrize("case", ["random", "shared_centroid", "half_duplicated", "needles"])
def test_warp_and_lane_dp_build_identical_trees(case: str) -> None:
    pos, idx = random_soup(3000, seed=7) if case == "random" else CASES[case](True)
    bvhs = [
        build(pos, idx, BuildConfig(dp=dp, freeze=f))
        for dp, f in (("warp", False), ("lane", False), ("lane", True))
    ]
    trees = [_arrays(b) for b in bvhs]
    for arrays in trees[1:]:
        for x, y in zip(trees[0], arrays, strict=True):
            assert np.array_equal(x, y)
    # the per-round tallies of rewritten treelets (counted inside the scatter kernels)
    decisions = [b.report["decisions"] for b in bvhs]
    assert decisions[0] == decisions[1] == decisions[2]
    assert any(" 0 treelets" not in d and "treelets rewritten" in d for d in decisions[0])


def test_frozen_kernels_replay_at_new_widths() -> None:
    """Each tree level calls the frozen kernels at a new width; they must replay, not
    re-trace. An exact-size ``dr.empty`` buffer per level made them re-record at every
    level (16+ recordings per build here; a first build of a scene 3-7x slower),
    invisible in timings that repeat one scene."""
    from trbvh.drjit_kernels import collapse, fit, split, treelet_lane

    frozen = [
        treelet_lane._frozen,
        collapse._level_frozen,
        fit._refit_frozen,
        split._split_step_frozen,
    ]
    build(*random_soup(3000, seed=1), BuildConfig(split="on"))
    before = [f.n_recordings for f in frozen]
    for n in (5000, 9000):  # new sizes: every level has a width not seen before
        build(*random_soup(n, seed=n), BuildConfig(split="on"))
    # Legitimate new recordings: the lane DP's buffer comes in power-of-two sizes, one
    # per round (backend.scratch), and a level width may coincide with another input's
    # size, which changes how inputs group by size: at most a couple per build.
    grown = [f.n_recordings - b for f, b in zip(frozen, before, strict=True)]
    assert max(grown) <= 4, grown


def test_frozen_calls_tell_repeated_values_apart() -> None:
    """Calls whose Python values differ only where each repeats an earlier value (keys
    ``(0, 1, 1)`` and ``(0, 1, 0)``) record separately through ``backend.frozen``. Plain
    ``dr.freeze`` in Dr.Jit 1.5 replays the first one's recording for the second (checked
    here too, so the test notices when Dr.Jit fixes it and the workaround can go)."""
    from drjit.llvm import Float
    from trbvh.drjit_kernels.backend import frozen

    def add(key, x):
        return x + (1.0 if key[2] == key[1] else 2.0)

    x = Float(1.0, 2.0)
    ours, plain = frozen(add), dr.freeze(add)
    for f in (ours, plain):
        assert f((0, 1, 1), x).numpy().tolist() == [2.0, 3.0]
    assert ours((0, 1, 0), x).numpy().tolist() == [3.0, 4.0]
    assert ours(("0", "1", "0"), x).numpy().tolist() == [3.0, 4.0]  # switch-like strings
    assert plain((0, 1, 0), x).numpy().tolist() == [2.0, 3.0]  # Dr.Jit 1.5's replay


def test_key_text_tells_plain_values_apart() -> None:
    """``backend.key_text`` (the first argument of every frozen call) differs wherever a
    plain value differs, at any depth, ``True`` / ``1`` / ``1.0`` included, in its fast
    form (tuples of plain values written by ``repr``) and its element form alike, and
    writes arrays by their type only (Dr.Jit keys their layout)."""
    from drjit.llvm import Float
    from trbvh.drjit_kernels.backend import key_text

    switches = [(("quantised", q), ("pop", "early")) for q in "10"]
    plain = [(0, 1, 1), (0, 1, 0), (0, True, 1), (0, 1.0, 1), (0, "1", 1), (0, None, 1)]
    keys = [*plain, ((0, 1), 1), *switches, (Float(1.0), 1), (Float(2.0, 3.0), 0)]
    texts = [key_text(k) for k in keys]
    assert len(set(texts)) == len(texts), texts
    assert key_text((Float(1.0), 1)) == key_text((Float(5.0, 6.0), 1))  # the type only
    assert key_text(((0, 1, 1), 2)) == key_text(((0, 1, 1), 2))


def test_deterministic_across_runs_and_threads() -> None:
    pos, idx = random_soup(4000, seed=5)
    old = dr.thread_count()
    try:
        dr.set_thread_count(1)
        a = _arrays(build(pos, idx))
        dr.set_thread_count(2)
        b = _arrays(build(pos, idx))
        c = _arrays(build(pos, idx))
    finally:
        dr.set_thread_count(old)
    for x, y, z in zip(a, b, c, strict=True):
        assert np.array_equal(x, y) and np.array_equal(y, z)


@pytest.mark.parametrize(
    "pos, idx, match",
    [
        (np.zeros((3, 3), np.float32), np.zeros((0, 3), np.uint32), "no triangles"),
        (np.zeros((3, 3), np.float32), np.array([[0, 1, 2], [0, 1, 3]]), "triangle 1"),
        (
            np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], np.float32),
            np.array([[0, 1, 2]]),
            "vertex 2",
        ),
        (
            np.array([[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]], np.float32),
            np.array([[0, 1, 2]]),
            "vertex 1",
        ),
        (np.zeros((3, 2), np.float32), np.array([[0, 1, 2]]), r"shape \(V, 3\)"),
        (np.zeros((3, 3), np.float32), np.array([[0, -1, 2]]), "negative"),
    ],
)
def test_bad_input_is_named(pos, idx, match) -> None:
    with pytest.raises(InvalidGeometryError, match=match):
        build(pos, idx)


@pytest.mark.parametrize(
    "cfg, match",
    [
        (BuildConfig(treelet=9), "treelet"),
        (BuildConfig(max_leaf=0), "max_leaf"),
        (BuildConfig(split="maybe"), "split"),
        (BuildConfig(dp="thread"), "dp"),
        # This check sat after a return and never ran (61-bit codes were accepted).
        (BuildConfig(morton_bits=21), "morton_bits"),
        (BuildConfig(morton_bits=0), "morton_bits"),
    ],
)
def test_bad_config(cfg: BuildConfig, match: str) -> None:
    pos, idx = random_soup(10)
    with pytest.raises(ValueError, match=match):
        build(pos, idx, cfg)


def test_soup_input() -> None:
    pos, idx = random_soup(50, seed=6)
    soup = pos[idx.ravel()]
    a, b = build(soup, None, BuildConfig(split="off")), build(pos, idx, BuildConfig(split="off"))
    assert a.report["sah"] == pytest.approx(b.report["sah"])


@pytest.mark.parametrize("scene", ["bunny", "teapot-in-stadium"])
def test_shared_scene_quality(scene: str) -> None:
    from trbvh.plugin.triangles import load_triangles

    path = shared_scenes_dir() / scene / "mesh.ply"
    tris = load_triangles(path)
    r = _check(tris.positions, tris.indices)
    assert r["sah"] < 0.95 * r["sah_initial"]


def test_split_on_adds_references_within_budget_and_merges_pieces() -> None:
    pos, idx = CASES["needles"](True)
    off = _check(pos, idx, split="off")
    bvh = build(pos, idx, BuildConfig(split="on"))
    r = bvh.report
    validate_bvh(bvh, pos, idx, split=True)
    assert r["split"] == "on" and r["split_reason"] == "split='on'"
    assert len(idx) < r["tree_references"] <= len(idx) + int(0.3 * len(idx)) + 1
    assert r["sah"] < off["sah"]
    first, count = np.asarray(bvh.leaf_first), np.asarray(bvh.leaf_count)
    tri = np.asarray(bvh.ref_tri)
    for f, c in zip(first, count, strict=True):
        assert len(set(tri[f : f + c])) == c  # no triangle twice in one leaf


def test_split_off_and_beta_zero() -> None:
    pos, idx = CASES["needles"](True)
    assert build(pos, idx, BuildConfig(split="off")).report["references"] == len(idx)
    r = build(pos, idx, BuildConfig(split="on", split_beta=0.0)).report
    assert r["tree_references"] == len(idx)


def test_min_gain_stops_rounds_early() -> None:
    pos, idx = random_soup(3000, seed=8)
    r = build(pos, idx, BuildConfig(split="off", min_gain=0.5)).report
    assert r["rounds_run"] == 1 and any("stopped" in d for d in r["decisions"])


@pytest.mark.parametrize("scene, expect", [("conference", "on"), ("bunny", "off")])
def test_split_auto_decision_on_shared_scenes(scene: str, expect: str) -> None:
    from trbvh.plugin.triangles import load_triangles

    tris = load_triangles(shared_scenes_dir() / scene / "mesh.ply")
    r = _check(tris.positions, tris.indices, split="auto")
    assert r["split"] == expect and "auto" in r["split_reason"]


def test_scatter_group_is_one_kernel_with_the_same_result() -> None:
    """Six scatters into one array (and a counted reduction) as one kernel, with the
    result of scattering them one by one; masked lanes write nothing."""
    from drjit.llvm import Float, UInt32
    from trbvh.drjit_kernels.backend import scatter_group

    w = 1000
    i = dr.arange(UInt32, w)
    mask = (i % 3) != 0
    want, got, tally = dr.zeros(Float, 6 * w), dr.zeros(Float, 6 * w), dr.zeros(UInt32, 1)
    dr.eval(i, mask, want, got, tally)
    for k in range(6):
        dr.scatter(want, Float(i) * 10 + k, 6 * i + k, mask)
    dr.eval(want)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        writes = [(got, Float(i) * 10 + k, 6 * i + k) for k in range(6)]
        scatter_group(writes + [(tally, 1, 0, dr.ReduceOp.Add)], mask)
        dr.eval(got, tally)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert np.array_equal(want.numpy(), got.numpy())
    assert int(tally[0]) == int(dr.count(mask)[0])
    assert len(kernels) == 1


@pytest.mark.parametrize("dp", ["lane", "warp"])
def test_costs_stay_consistent_through_the_rounds(dp: str) -> None:
    """The rounds refresh only the treelet roots' costs (any other node has fewer than
    gamma leaves, so nothing below it changed): after them every node's cost still equals
    a full bottom-up refit, up to float rounding. (A root whose cost went stale would
    also be healed by its own DP, which rewrites it whenever the optimum is below the
    stored cost; what this catches is a write-back or refresh that leaves a cost out.)"""
    import drjit.llvm as m
    from drjit.llvm import UInt32
    from trbvh.drjit_kernels import build as B
    from trbvh.drjit_kernels.fit import fit

    pos, idx = random_soup(3000, seed=11)
    cfg = BuildConfig(dp=dp)
    p, i, _, nf = B._as_arrays(m, pos, idx)
    lo, hi = B.triangle_boxes(m, p, i, nf)
    ctx = (cfg, B._Timer(), B.box_bounds(lo, hi), nf)
    report = {"decisions": []}
    tree, _, _ = B._grow(m, (lo, hi, dr.arange(UInt32, nf)), ctx, report)
    kept = np.asarray(tree.fields()[3]).copy()
    fit(tree, cfg.cost_model())
    np.testing.assert_allclose(kept, np.asarray(tree.fields()[3]), rtol=1e-5)
    assert report["rounds_run"] == 3


@pytest.mark.parametrize("mesh", ["soup", "shared_centroid"])
@pytest.mark.parametrize("exponent", [-100, -66, 66, 100, 126])
def test_scaling_by_a_power_of_two_gives_the_same_tree(exponent: int, mesh: str) -> None:
    """Bug fixed: areas and SAH costs were float32 in world units, so at 2^66 (~7e19) every
    area overflowed (SAH NaN, the whole mesh in one leaf of 3000 triangles, past
    max_leaf) and at 2^-66 every area underflowed (SAH 0, a degenerate tree). Areas are
    now taken in a power-of-two unit that maps the scene's size to ~2^50
    (``work_tree.area``), so a mesh scaled by any power of two builds the same tree, its
    boxes scaled exactly. At 2^126 (coordinates ~1e38) the centroids' lo + hi overflowed
    too, and the scale itself was a denormal (2^-127), flushed to zero: centroids are
    now halves summed, the scale is clamped to 2^-100 .. 2^100. The unit comes from the
    scene's box, not its centroids: the centroids of ``shared_centroid`` nearly
    coincide."""
    from trbvh.eval.stiff import CASES

    pos, idx = random_soup(3000, seed=13) if mesh == "soup" else CASES[mesh](True)
    pos = np.asarray(pos, np.float32)
    k = np.float32(2.0**exponent)
    with np.errstate(over="ignore"):  # the overflow is what this check looks for
        finite = np.isfinite(pos * k).all()
    if not finite:
        pytest.skip(f"{mesh} scaled by 2^{exponent} is not finite in float32")
    ref = build(pos, idx)
    got = build(pos * k, idx)
    for f in ("node_child", "leaf_first", "leaf_count", "ref_tri"):
        assert np.array_equal(np.asarray(getattr(got, f)), np.asarray(getattr(ref, f))), f
    assert np.array_equal(np.asarray(got.node_bounds), np.asarray(ref.node_bounds) * k)
    assert got.report["sah"] == pytest.approx(ref.report["sah"], rel=1e-6)
    assert int(np.asarray(got.leaf_count).max()) <= BuildConfig().max_leaf
    # The 4-wide collapse's greedy largest-area choices too (numpy float32 areas).
    from trbvh.drjit_kernels.wide import collapse as wide_collapse

    w_ref, w_got = wide_collapse(ref, 4), wide_collapse(got, 4)
    assert np.array_equal(np.asarray(w_got.node_child), np.asarray(w_ref.node_child))


def test_fmin_fmax_match_numpy_and_drjit() -> None:
    """``backend.fmin``/``fmax`` (compare + select, the builder's min/max) give numpy's
    minimum/maximum on non-NaN floats, infinities and signed zeros included (a +-0 tie may
    return either zero), and Dr.Jit's ``minimum``/``maximum`` also on denormals: kernels
    of more than a few packets run on Dr.Jit's worker threads, which flush denormals (x + x
    of 1e-45 is 0 there, 3e-45 in a 7-lane kernel), both forms alike."""
    import drjit as dr
    from drjit.llvm import Float
    from trbvh.drjit_kernels.backend import fmax, fmin

    rng = np.random.default_rng(9)
    special = np.array([0.0, -0.0, np.inf, -np.inf, 1e-30, -1e38, 3.0], np.float32)
    a = np.concatenate([special, rng.normal(size=500).astype(np.float32)])
    b = np.concatenate([special[::-1], rng.normal(size=500).astype(np.float32)])
    assert np.array_equal(np.asarray(fmin(Float(a), Float(b))), np.minimum(a, b))
    assert np.array_equal(np.asarray(fmax(Float(a), Float(b))), np.maximum(a, b))
    tiny = np.tile(np.array([1e-45, -1e-45, 1e-40, 0.0, np.inf, -np.inf], np.float32), 100)
    other = np.roll(tiny, 1)
    x, y = Float(tiny), Float(other)
    assert np.array_equal(np.asarray(fmin(x, y)), np.asarray(dr.minimum(x, y)))
    assert np.array_equal(np.asarray(fmax(x, y)), np.asarray(dr.maximum(x, y)))


def test_node_records_round_trip_every_field() -> None:
    """A record written with ``pack_nodes``/``scatter_records`` reads back bit for bit,
    counts included: they travel as float bits, and small counts are denormal patterns
    (1 = the smallest denormal), large ones NaN patterns, neither of which may be
    flushed or canonicalised on the way."""
    import drjit.llvm as m
    from trbvh.drjit_kernels.work_tree import (
        NODE_FLOATS,
        pack_nodes,
        read_nodes,
        scatter_records,
    )

    rng = np.random.default_rng(5)
    n = 1000
    lo = rng.normal(size=(3, n)).astype(np.float32)
    hi = (lo + rng.random((3, n))).astype(np.float32)
    count = np.concatenate([[0, 1, 2, 7, 0x7FC00000, 0xFFFFFFFF], rng.integers(0, 2**32, n - 6)])
    count = count.astype(np.uint32)
    cost = rng.random(n).astype(np.float32)
    order = rng.permutation(n).astype(np.uint32)  # scattered, not in slot order
    rec = dr.zeros(m.Float, NODE_FLOATS * n)
    halves = pack_nodes(m, [m.Float(x) for x in lo], [m.Float(x) for x in hi], m.UInt32(count),
                        m.Float(cost))  # fmt: skip
    scatter_records(rec, halves, m.UInt32(order))
    got_lo, got_hi, got_count, got_cost = read_nodes(m, rec, m.UInt32(order))
    for k in range(3):
        assert np.array_equal(np.asarray(got_lo[k]), lo[k])
        assert np.array_equal(np.asarray(got_hi[k]), hi[k])
    assert np.array_equal(np.asarray(got_count), count)
    assert np.array_equal(np.asarray(got_cost), cost)


def test_round_plan_is_each_level_filtered_by_leaf_count() -> None:
    """The round plan descends only through nodes with >= gamma leaves: its lists must be
    the full depth levels filtered by that count, level for level and in order."""
    import drjit.llvm as m
    from drjit.llvm import UInt32
    from trbvh.drjit_kernels import build as B
    from trbvh.drjit_kernels.work_tree import depth_levels

    pos, idx = random_soup(3000, seed=12)
    p, i, _, nf = B._as_arrays(m, pos, idx)
    lo, hi = B.triangle_boxes(m, p, i, nf)
    ctx = (BuildConfig(), B._Timer(), B.box_bounds(lo, hi), nf)
    tree, _, _ = B._grow(m, (lo, hi, dr.arange(UInt32, nf)), ctx, {"decisions": []}, last=1)
    count = np.asarray(tree.fields()[2])
    full = [np.asarray(level) for level in depth_levels(tree)]
    for gamma in (7, 14, 28, 3000, 3001):
        want = [lv[count[lv] >= gamma] for lv in full]
        want = [lv for lv in want if len(lv)]
        got = [np.asarray(lv) for lv in B._round_plan(tree, gamma)]
        assert len(got) == len(want) and all(map(np.array_equal, got, want))


def test_build_cli_counts_kernel_launches(tmp_path, capsys) -> None:
    """``trbvh build --kernels``: the launches of one warm build by kind, in the report."""
    import json

    from test_cli_errors import write_ply
    from trbvh.eval.cli import main

    pos, idx = random_soup(2000, seed=3)
    ply = write_ply(tmp_path / "soup.ply", pos.tolist(), idx.tolist())
    assert main(["build", str(ply), "--kernels", "--json"]) == 0
    launches = json.loads(capsys.readouterr().out)["launches"]
    assert launches["JIT"] > 0 and launches["Compress"] > 0
    assert launches["total"] == sum(n for k, n in launches.items() if k != "total")
    assert not dr.flag(dr.JitFlag.KernelHistory)  # switched off again
    assert main(["build", str(ply), "--kernels"]) == 0
    assert "kernel launches" in capsys.readouterr().out


@pytest.mark.parametrize("dedup", [False, True])
def test_leaf_refs_match_a_stable_sort(dedup: bool) -> None:
    """``_refs`` orders each leaf's slots by rank instead of sorting all references: the
    result must be that of a stable sort by (leaf, Morton position) or, with pre-split
    pieces, by (leaf, triangle) with repeated triangles of one leaf merged."""
    import drjit.llvm as m
    from trbvh.drjit_kernels.build import _refs

    rng = np.random.default_rng(11)
    counts = rng.integers(1, 9, 300).astype(np.uint32)  # max_leaf = 8
    n = int(counts.sum())
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.uint32)
    leaf_of = rng.permutation(np.repeat(np.arange(300, dtype=np.uint32), counts))
    slot_of = np.zeros(n, np.uint32)  # any order of a leaf's primitives in its slots
    for leaf in range(300):
        prims = np.flatnonzero(leaf_of == leaf)
        slot_of[prims] = first[leaf] + rng.permutation(counts[leaf])
    tri_of = rng.integers(0, 40 if dedup else 10**6, n).astype(np.uint32)
    nf = int(tri_of.max()) + 1
    pos = rng.random(9 * nf).astype(np.float32)
    idx = np.arange(3 * nf, dtype=np.uint32)
    out = {
        "slot_of_prim": m.UInt32(slot_of), "leaf_of_prim": m.UInt32(leaf_of),
        "leaf_first": m.UInt32(first), "leaf_count": m.UInt32(counts),
    }  # fmt: skip
    ref_tri, got_first, got_count, verts = _refs(
        m, m.Float(pos), m.UInt32(idx), m.UInt32(tri_of), out, dedup
    )
    want, want_count = [], []
    for leaf in range(300):
        prims = np.flatnonzero(leaf_of == leaf)  # ascending = Morton order
        tris = sorted(set(tri_of[prims].tolist())) if dedup else tri_of[prims].tolist()
        want += tris
        want_count.append(len(tris))
    np.testing.assert_array_equal(np.asarray(ref_tri), want)
    np.testing.assert_array_equal(np.asarray(got_count), want_count)
    np.testing.assert_array_equal(np.asarray(got_first), np.cumsum([0] + want_count[:-1]))
    np.testing.assert_array_equal(
        np.asarray(verts).reshape(-1, 9), pos.reshape(-1, 9)[np.asarray(want)]
    )
