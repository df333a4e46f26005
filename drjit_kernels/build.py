"""``build(positions, indices) -> Bvh``: the TRBVH pipeline and its report.

    validate -> triangle boxes -> Morton codes -> sort -> radix tree -> fit
             -> treelet rounds (gamma = n, 2n, 4n, ...) -> collapse -> flat layout

Every stage is Dr.Jit kernels on the backend chosen by ``BuildConfig.backend``; numpy
appears only where the caller's arrays come in. Stage times are taken after
``dr.sync_thread()`` so they measure the kernels, not their launch.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import drjit as dr
import numpy as np

from .backend import fmax, fmin, module_named
from .collapse import collapse
from .fit import fit, recost_nodes
from .layout import Bvh, flush_denormals, scene_extent
from .morton import morton_codes
from .radix_tree import build_radix_tree
from .split import (
    AUTO_THRESHOLD,
    MAX_SPLITS_PER_TRIANGLE,
    presplit,
    split_statistic,
    weighted_excess,
)
from .treelet import MAX_LEAVES, restructure
from .treelet_lane import restructure_lane
from .work_tree import (
    NODE_FLOATS,
    CostModel,
    WorkTree,
    area,
    area_scale_for,
    depth_levels,
    pack_nodes,
    scatter_records,
)

# split='auto' keeps the pre-split tree only where its layout SAH is at least this much
# lower than the unsplit tree's: splitting adds ~30% references (memory, build time), and
# a gain within this band does not carry over to rays (teapot-in-stadium: SAH -0.7%, nodes +
# triangles per primary ray +20%; every scene that splitting helped gained >= 4% SAH).
AUTO_MIN_SAH_GAIN = 0.01


class InvalidGeometryError(ValueError):
    """Input triangles that cannot be built: the message names the first bad index."""


@dataclass
class BuildConfig:
    """Builder parameters.

    ``treelet``: leaves per treelet (paper: 7); ``rounds``: optimisation rounds (paper:
    3), gamma = treelet size in round one, doubled every round; ``min_gain``: stop the
    rounds early when one improves the SAH by less than this fraction; ``morton_bits``:
    bits per axis (20 -> 60-bit codes); ``dp``: how the treelet DP maps onto lanes,
    ``'warp'`` (32 lanes per treelet, as a warp in the paper; see ``treelet``),
    ``'lane'`` (one lane per treelet, tables in registers; see ``treelet_lane``) or
    ``'auto'`` (warp on CUDA, lane on LLVM); both give bit-identical trees.
    ``freeze``: replay the per-level kernels with ``dr.freeze`` instead of re-tracing.
    ``split``: triangle pre-splitting (``split.py``): ``'on'``, ``'off'`` (default) or
    ``'auto'``: off where ``split.split_statistic`` is below ``AUTO_THRESHOLD`` (scanned
    meshes, no second tree), otherwise both trees are grown through treelet round one
    and only the kept one is finished (``_choose_by_sah``; ~1.6x the build time on the
    scenes past the statistic); ``split_beta``: the budget, extra references per
    triangle; ``split_max``: splits per triangle at most (not in the paper, see
    split.py). The default is ``'off'`` because ``'auto'``'s second tree costs 1.2-2.3x
    Mitsuba's build instead of 0.6-1.4x for ray-count gains on a third of the corpus; pass
    ``'auto'`` when a render traces many rays per build.
    """

    treelet: int = 7
    rounds: int = 3
    max_leaf: int = 8
    ci: float = 1.2
    ct: float = 1.0
    min_gain: float = 1e-3
    morton_bits: int = 20
    backend: str = "llvm"
    dp: str = "auto"
    freeze: bool = True
    split: str = "off"
    split_beta: float = 0.3
    split_max: int = MAX_SPLITS_PER_TRIANGLE

    def cost_model(self) -> CostModel:
        return CostModel(self.ci, self.ct, self.max_leaf)

    def check(self) -> None:
        if not 3 <= self.treelet <= MAX_LEAVES:
            raise ValueError(f"treelet size must be in 3..{MAX_LEAVES}, got {self.treelet}")
        if self.rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {self.rounds}")
        if not 1 <= self.max_leaf <= 64:
            raise ValueError(f"max_leaf must be in 1..64, got {self.max_leaf}")
        if self.split not in ("auto", "on", "off"):
            raise ValueError(f"split must be 'auto', 'on' or 'off', got {self.split!r}")
        if self.split_beta < 0:
            raise ValueError(f"split_beta must be >= 0, got {self.split_beta}")
        if self.split_max < 1:
            raise ValueError(f"split_max must be >= 1, got {self.split_max}")
        if self.dp not in ("auto", "warp", "lane"):
            raise ValueError(f"dp must be 'auto', 'warp' or 'lane', got {self.dp!r}")
        if not 1 <= self.morton_bits <= 20:
            raise ValueError(f"morton_bits must be in 1..20, got {self.morton_bits}")

    def dp_mode(self) -> str:
        """'auto': 32-lane groups on CUDA (real warps), one lane per treelet on LLVM."""
        if self.dp != "auto":
            return self.dp
        return "warp" if self.backend == "cuda" else "lane"


@dataclass
class _Timer:
    stages: dict = field(default_factory=dict)
    t0: float = field(default_factory=time.perf_counter)

    def lap(self, name: str) -> None:
        dr.sync_thread()
        t = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + 1e3 * (t - self.t0)
        self.t0 = t


def _as_arrays(m: Any, positions: Any, indices: Any) -> tuple[Any, Any, int, int]:
    """Flat Float (3V) / UInt32 (3F) device arrays from numpy-like or Dr.Jit input."""
    if indices is None:  # triangle soup: consecutive vertex triples
        pos = np.asarray(positions, dtype=np.float32)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] % 3 != 0:
            raise InvalidGeometryError(f"triangle soup must have shape (3F, 3), got {pos.shape}")
        indices = np.arange(pos.shape[0], dtype=np.uint32).reshape(-1, 3)
    pos = np.asarray(positions, dtype=np.float32)
    idx = np.asarray(indices)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise InvalidGeometryError(f"positions must have shape (V, 3), got {pos.shape}")
    if idx.ndim != 2 or idx.shape[1] != 3:
        raise InvalidGeometryError(f"indices must have shape (F, 3), got {idx.shape}")
    if idx.shape[0] == 0:
        raise InvalidGeometryError("no triangles: indices is empty")
    if idx.dtype.kind not in "iu":
        raise InvalidGeometryError(f"indices must be integers, got {idx.dtype}")
    if idx.dtype.kind == "i" and idx.size and int(idx.min()) < 0:
        f = int(np.argmax((idx < 0).any(axis=1)))
        raise InvalidGeometryError(f"triangle {f} has a negative vertex index {idx[f].tolist()}")
    pos = flush_denormals(pos)
    return m.Float(pos.ravel()), m.UInt32(idx.astype(np.uint32).ravel()), len(pos), len(idx)


def _first(m: Any, bad: Any) -> int | None:
    hits = dr.compress(bad)
    return int(hits[0]) if len(hits) else None


def validate(m: Any, pos: Any, idx: Any, nv: int, nf: int) -> None:
    """Raise InvalidGeometryError naming the first out-of-range index or non-finite vertex."""
    bad = _first(m, idx >= dr.opaque(m.UInt32, nv))
    if bad is not None:
        raise InvalidGeometryError(
            f"triangle {bad // 3} references vertex {int(idx[bad])}, but there are only {nv} "
            "vertices"
        )
    v = dr.arange(m.UInt32, nv)
    finite = dr.full(m.Bool, True, nv)
    for k in range(3):
        finite &= dr.isfinite(dr.gather(m.Float, pos, 3 * v + k))
    bad = _first(m, ~finite)
    if bad is not None:
        tri = _first(m, (idx == bad))
        raise InvalidGeometryError(
            f"vertex {bad} has a non-finite coordinate {np.asarray(pos)[3 * bad : 3 * bad + 3]}"
            + (f" (used by triangle {tri // 3})" if tri is not None else " (unused)")
        )


def triangle_boxes(m: Any, pos: Any, idx: Any, nf: int) -> tuple[list, list]:
    f = dr.arange(m.UInt32, nf)
    lo = [dr.full(m.Float, dr.inf, nf) for _ in range(3)]
    hi = [dr.full(m.Float, -dr.inf, nf) for _ in range(3)]
    for v in range(3):
        vi = dr.gather(m.UInt32, idx, 3 * f + v)
        for k in range(3):
            x = dr.gather(m.Float, pos, 3 * vi + k)
            lo[k], hi[k] = fmin(lo[k], x), fmax(hi[k], x)
    dr.eval(*lo, *hi)
    return lo, hi


def box_bounds(lo: list, hi: list) -> tuple:
    """((lo xyz), (hi xyz)) as Python floats: the box of all triangle boxes."""
    return tuple(float(dr.min(a)[0]) for a in lo), tuple(float(dr.max(a)[0]) for a in hi)


def _initial_tree(
    m: Any, lo: list, hi: list, cfg: BuildConfig, timer: _Timer, extent: float
) -> tuple:
    """Morton order, radix tree and leaf records of the references' boxes ``lo``/``hi``;
    ``extent``: the scene's size (``layout.scene_extent``), which sets the unit of areas."""
    nf = dr.width(lo[0])
    # Halves first: lo + hi overflows for coordinates past 2^127 (the same value elsewhere).
    cen = [0.5 * lo[k] + 0.5 * hi[k] for k in range(3)]
    clo, chi = box_bounds(cen, cen)
    codes = morton_codes(cen, clo, chi, cfg.morton_bits)
    dr.eval(codes)
    timer.lap("morton")
    perm = m.UInt32(dr.argsort(codes))
    codes = dr.gather(m.UInt64, codes, perm)
    dr.eval(perm, codes)
    timer.lap("sort")
    left, right = build_radix_tree(codes)
    ni = nf - 1
    child = m.UInt32()
    if ni:
        child = dr.empty(m.UInt32, 2 * ni)  # both halves scattered below
        i = dr.arange(m.UInt32, ni)
        dr.scatter(child, left, 2 * i)
        dr.scatter(child, right, 2 * i + 1)
    timer.lap("radix_tree")

    # Leaf nodes (ni + j) start as the sorted triangle boxes; internal nodes get refit.
    node = dr.arange(m.UInt32, 2 * nf - 1)
    is_leaf = node >= dr.opaque(m.UInt32, ni)
    sorted_tri = dr.gather(m.UInt32, perm, node - dr.opaque(m.UInt32, ni), is_leaf)

    def node_array(per_tri: Any, fill: Any) -> Any:
        return dr.select(is_leaf, dr.gather(type(per_tri), per_tri, sorted_tri, is_leaf), fill)

    nlo = [node_array(lo[k], 0.0) for k in range(3)]
    nhi = [node_array(hi[k], 0.0) for k in range(3)]
    count = node_array(dr.full(m.UInt32, 1, nf), 0)
    scale = dr.opaque(m.Float, area_scale_for(extent))  # the unit of areas (work_tree.area)
    cost = cfg.ct * area(nlo, nhi, scale)
    records = dr.empty(m.Float, NODE_FLOATS * (2 * nf - 1))  # every record written here
    scatter_records(records, pack_nodes(m, nlo, nhi, count, cost), node)
    tree = WorkTree(m, nf, child, records, scale)
    tree.evaluate()
    return tree, perm


def _round_plan(tree: WorkTree, gamma: int) -> list:
    """The treelet roots (nodes with at least ``gamma`` leaves) of each tree level for
    one round, root level first.

    They are found in one top-down pass before the bottom-up loop, not level by level
    inside it: a node's leaf count cannot change in a round before its own level is
    processed (restructuring only rewires its descendants), and ``dr.compress`` waits for
    all queued kernels, so picking the roots in the bottom-up loop stalled it once per
    level. The pass descends only through nodes with ``gamma`` leaves or more (one
    compress per level instead of two: a full level, then its roots)."""
    return depth_levels(tree, gamma)


def optimise_rounds(
    tree: WorkTree,
    cfg: BuildConfig,
    timer: _Timer,
    report: dict,
    first: int = 0,
    last: int | None = None,
) -> bool:
    """Treelet rounds ``first .. last - 1`` (default: all); each visits nodes deepest
    level first so descendants come first. Returns True when the rounds ended for good
    (gamma past the triangle count, or a round below ``min_gain``)."""
    cm = cfg.cost_model()
    decisions = report["decisions"]
    n_total = tree.n
    gamma = cfg.treelet << first
    rounds_run = report.get("rounds_run", 0)
    prev = root_sah(tree)
    widest = 0
    for r in range(first, cfg.rounds if last is None else min(last, cfg.rounds)):
        if gamma > n_total:
            decisions.append(f"round {r + 1} skipped: gamma={gamma} exceeds {n_total} triangles")
            report["rounds_run"] = rounds_run
            return True
        rewritten = dr.zeros(tree.m.UInt32, 1)
        plan = _round_plan(tree, gamma)
        # The widest level so far, not this round's: later rounds have fewer roots, and
        # one size for all rounds lets them replay the lane DP's first recording.
        widest = max([widest, *(len(roots) for roots in plan)])
        for roots in reversed(plan):
            # Only the roots need their cost refreshed: any other node has fewer than gamma
            # leaves, so no treelet root below it, and its subtree has not changed since
            # the fit or its last rewrite (as an internal node of a treelet above). The
            # lane DP refreshes them in its own kernel.
            if len(roots):
                if cfg.dp_mode() == "lane":
                    model = (cm.ci, cm.ct, cm.max_leaf)
                    restructure_lane(tree, roots, cfg.treelet, model, rewritten, cfg.freeze, widest)
                else:
                    recost_nodes(tree, roots, cm, cfg.freeze)
                    restructure(tree, roots, cfg.treelet, cm, rewritten)
        rounds_run += 1
        timer.lap(f"round{r + 1}")
        sah = root_sah(tree)
        gain = (prev - sah) / prev if prev > 0 else 0.0
        decisions.append(
            f"round {r + 1}: gamma={gamma}, {int(rewritten[0])} treelets rewritten, SAH "
            f"{prev:.4g} -> {sah:.4g} ({100 * gain:.2f}%)"
        )
        prev = sah
        if gain < cfg.min_gain and r + 1 < cfg.rounds:
            decisions.append(f"rounds stopped: gain {gain:.2e} below min_gain {cfg.min_gain}")
            report["rounds_run"] = rounds_run
            return True
        gamma *= 2
    report["rounds_run"] = rounds_run
    return False


def root_sah(tree: WorkTree) -> float:
    """C(root) / A(root): the SAH of the tree as collapse will lay it out."""
    m = tree.m
    lo, hi, _, cost = tree.read(m.UInt32(0))
    a = float(area(lo, hi, tree.area_scale)[0])
    c = float(cost[0])
    return c / a if a > 0 else c


def _leaf_rank(m: Any, key: Any, start: Any, count: Any, first_only: Any = None) -> tuple:
    """Per slot ``j`` of a leaf's slot range [start, start + count): how many slots of
    the range hold a smaller ``key`` (only those in ``first_only`` if given), and whether
    an earlier slot holds the same key. A leaf has at most ``max_leaf`` (<= 64) slots."""
    j = dr.arange(m.UInt32, dr.width(key))
    t = dr.zeros(m.UInt32, dr.width(key))
    rank = dr.zeros(m.UInt32, dr.width(key))
    dup = dr.full(m.Bool, False, dr.width(key))

    def body(t: Any, rank: Any, dup: Any) -> tuple:
        i = start + t
        ki = dr.gather(m.UInt32, key, i)
        smaller = ki < key
        if first_only is not None:
            smaller &= dr.gather(m.Bool, first_only, i)
        return t + 1, rank + m.UInt32(smaller), dup | ((ki == key) & (i < j))

    t, rank, dup = dr.while_loop((t, rank, dup), lambda t, *_: t < count, body)
    return rank, dup


def _refs(m: Any, pos: Any, idx: Any, tri_of: Any, out: dict, dedup: bool) -> tuple:
    """References in leaf order from ``collapse``'s leaf slots (``out``). ``tri_of``:
    triangle of each sorted tree leaf. Inside a leaf: sorted-primitive (Morton) order;
    with pre-splitting (``dedup``), pieces of one triangle that ended in one leaf are
    merged (the triangle is tested once) and a leaf lists its triangles by id. The same
    order as a stable sort by (leaf, key), without the sort: ranks inside the <= max_leaf
    slots of each leaf (a 64-bit argsort was 13% of a pre-split conference build)."""
    n, num_leaves = dr.width(tri_of), dr.width(out["leaf_count"])
    grouped = dr.empty(m.UInt32, n)  # the sorted primitive in each slot (a permutation)
    dr.scatter(grouped, dr.arange(m.UInt32, n), out["slot_of_prim"])
    leaf = dr.gather(m.UInt32, out["leaf_of_prim"], grouped)
    start = dr.gather(m.UInt32, out["leaf_first"], leaf)
    count = dr.gather(m.UInt32, out["leaf_count"], leaf)
    tri = dr.gather(m.UInt32, tri_of, grouped)
    if dedup:
        _, dup = _leaf_rank(m, tri, start, count)
        keep = ~dup
        dr.eval(keep)
        rank, _ = _leaf_rank(m, tri, start, count, keep)
        count = dr.zeros(m.UInt32, num_leaves)
        dr.scatter_reduce(dr.ReduceOp.Add, count, 1, leaf, keep)
        first = dr.prefix_sum(count)
        total = int(dr.sum(count)[0])
    else:
        rank, _ = _leaf_rank(m, grouped, start, count)
        keep, total = True, n
        count, first = out["leaf_count"], out["leaf_first"]
    ref_tri = dr.empty(m.UInt32, total)  # one kept slot per reference
    dr.scatter(ref_tri, tri, dr.gather(m.UInt32, first, leaf) + rank, keep)
    j = dr.arange(m.UInt32, 9 * total)
    tri = dr.gather(m.UInt32, ref_tri, j // 9)
    vert = dr.gather(m.UInt32, idx, 3 * tri + (j % 9) // 3)
    verts = dr.gather(m.Float, pos, 3 * vert + j % 3)
    dr.eval(ref_tri, count, first, verts)
    return ref_tri, first, count, verts


def _split_refs(
    pos: Any, idx: Any, lo: list, hi: list, bounds: tuple, cfg: BuildConfig, excess: Any
) -> tuple:
    """The pre-split references (boxes, triangle ids) and the split stats; ``excess``:
    the triangles' ``split.weighted_excess``, computed once for the statistic too."""
    res = presplit(
        pos, idx, lo, hi, bounds[0], bounds[1], beta=cfg.split_beta,
        max_splits=cfg.split_max, excess=excess, freeze=cfg.freeze,
    )  # fmt: skip
    return (res.lo, res.hi, res.tri), res


def _tree_bvh(
    m: Any, pos: Any, idx: Any, refs: tuple, ctx: tuple, report: dict, split: bool
) -> Bvh:
    """Radix tree, fit, treelet rounds and collapse over the references ``refs`` = (lo,
    hi, triangle id); ``ctx`` = (cfg, timer, bounds, nf). Writes the tree's SAH, depth,
    rounds and decisions into ``report``. ``split``: pieces of one triangle that end in
    one leaf are merged."""
    tree, perm, _ = _grow(m, refs, ctx, report)
    return _finish(m, pos, idx, tree, perm, refs, ctx, report, split)


def _grow(m: Any, refs: tuple, ctx: tuple, report: dict, last: int | None = None) -> tuple:
    """Radix tree, fit and treelet rounds up to ``last`` over ``refs``: (tree, the
    references' sorted order, whether the rounds ended for good)."""
    cfg, timer, bounds, _ = ctx
    tree, perm = _initial_tree(m, refs[0], refs[1], cfg, timer, scene_extent(*bounds))
    levels = fit(tree, cfg.cost_model(), cfg.freeze)
    timer.lap("fit")
    report["sah_initial"] = root_sah(tree)
    report["dp"] = cfg.dp_mode()
    report["depth_initial"] = len(levels)
    done = optimise_rounds(tree, cfg, timer, report, last=last)
    return tree, perm, done


def _finish(
    m: Any, pos: Any, idx: Any, tree: WorkTree, perm: Any, refs: tuple, ctx: tuple,
    report: dict, split: bool,
) -> Bvh:  # fmt: skip
    """Collapse and flat layout of an optimised ``tree`` (see ``_tree_bvh``)."""
    cfg, timer, bounds, nf = ctx
    ref_of = refs[2]
    report["sah"] = root_sah(tree)
    out = collapse(tree, cfg.cost_model(), cfg.freeze)
    tri_of = dr.gather(m.UInt32, ref_of, perm)
    ref_tri, first, count, verts = _refs(m, pos, idx, tri_of, out, split)
    timer.lap("collapse")
    bvh = Bvh(
        node_bounds=out["node_bounds"],
        node_child=out["node_child"],
        leaf_first=first,
        leaf_count=count,
        ref_tri=ref_tri,
        ref_verts=verts,
        root=out["root"],
        num_triangles=nf,
        bounds_lo=bounds[0],
        bounds_hi=bounds[1],
    )
    report["tree_references"] = tree.n
    report["depth"] = out["depth"] + 1
    return bvh


def _choose_by_sah(
    m: Any, pos: Any, idx: Any, lo: list, hi: list, ctx: tuple, report: dict, excess: Any
):
    """``split='auto'`` past the statistic: grow the tree without and with splitting
    through the first treelet round, keep the pre-split one only where its SAH is then
    lower by more than ``AUTO_MIN_SAH_GAIN``, and finish only the kept one.

    Why two trees: on ../shared/scenes no statistic of the triangles separates the
    scenes that splitting helps from those it hurts (README): splitting axis-aligned
    triangles (walls, floors made of quads) raises the SAH, the pieces of both triangles
    of a quad still span the quad, while the same splits pay off in other rooms. Why after
    one round: the LBVH's SAH does not predict the outcome (classroom: 8.3 split vs 18.9
    unsplit before the rounds, 5.3 vs 3.4 after), while the SAH after round one made the
    same choice as the finished trees' layout SAH on all 15 corpus scenes past the
    statistic (measured), at ~60% of a second build instead of 100%.
    """
    cfg, timer, bounds, nf = ctx
    tri = dr.arange(m.UInt32, nf)
    refs_off = (lo, hi, tri)
    rep_off = {"decisions": []}
    grown_off = _grow(m, refs_off, ctx, rep_off, last=1)
    refs_on, res = _split_refs(pos, idx, lo, hi, bounds, cfg, excess)
    timer.lap("split")
    rep_on = {"decisions": []}
    grown_on = _grow(m, refs_on, ctx, rep_on, last=1)
    sah_off, sah_on = root_sah(grown_off[0]), root_sah(grown_on[0])
    on = sah_on < (1.0 - AUTO_MIN_SAH_GAIN) * sah_off
    stat = report["split_statistic"]
    reason = (
        f"auto: importance-weighted excess box area {stat:.3f} >= {AUTO_THRESHOLD}; "
        f"SAH after treelet round 1 {sah_on:.4g} with splitting vs {sah_off:.4g} without "
        f"(splitting kept where > {100 * AUTO_MIN_SAH_GAIN:g}% lower)"
    )
    report.update(split="on" if on else "off", split_reason=reason)
    report["split_candidates"] = {"off": sah_off, "on": sah_on, "on_added": res.added}
    if on:
        report.update(split_added=res.added, split_stats=res.stats)
    (tree, perm, done), refs, chosen = (
        (grown_on, refs_on, rep_on) if on else (grown_off, refs_off, rep_off)
    )
    if not done:
        optimise_rounds(tree, cfg, timer, chosen, first=1)
    report["decisions"].extend(chosen.pop("decisions"))
    report.update(chosen)
    return _finish(m, pos, idx, tree, perm, refs, ctx, report, on)


def _split_and_build(
    m: Any, pos: Any, idx: Any, lo: list, hi: list, ctx: tuple, report: dict
) -> Bvh:
    """Pre-splitting as ``cfg.split`` says, then the tree (see ``_tree_bvh``).
    ``bounds`` (in ``ctx``) = scene box, also the grid of the split planes."""
    cfg, timer, bounds, nf = ctx
    tri = dr.arange(m.UInt32, nf)
    if cfg.split == "off":
        report.update(split="off", split_reason="split='off'")
        timer.lap("split")
        return _tree_bvh(m, pos, idx, (lo, hi, tri), ctx, report, False)
    excess = weighted_excess(pos, idx, lo, hi, bounds[0], bounds[1])
    stat = split_statistic(pos, idx, lo, hi, bounds[0], bounds[1], excess=excess)
    report["split_statistic"] = stat
    if cfg.split == "auto" and stat < AUTO_THRESHOLD:
        report.update(
            split="off",
            split_reason=(
                f"auto: importance-weighted excess box area {stat:.3f} < {AUTO_THRESHOLD}"
            ),
        )
        timer.lap("split")
        return _tree_bvh(m, pos, idx, (lo, hi, tri), ctx, report, False)
    if cfg.split == "auto":
        return _choose_by_sah(m, pos, idx, lo, hi, ctx, report, excess)
    refs, res = _split_refs(pos, idx, lo, hi, bounds, cfg, excess)
    report.update(split="on", split_reason="split='on'", split_added=res.added)
    report["split_stats"] = res.stats
    timer.lap("split")
    return _tree_bvh(m, pos, idx, refs, ctx, report, True)


def build(positions: Any, indices: Any = None, config: BuildConfig | None = None) -> Bvh:
    """Build a TRBVH over triangles ``positions[indices]`` (or a soup when indices is None).

    ``positions``: (V, 3) float32; ``indices``: (F, 3) unsigned. Raises
    ``InvalidGeometryError`` (a ValueError) naming the first bad triangle or vertex.
    Degenerate (zero-area) and duplicate triangles are valid and kept.
    """
    cfg = config or BuildConfig()
    cfg.check()
    m = module_named(cfg.backend)
    timer = _Timer()
    report: dict[str, Any] = {"decisions": [], "config": asdict(cfg)}
    pos, idx, nv, nf = _as_arrays(m, positions, indices)
    validate(m, pos, idx, nv, nf)
    lo, hi = triangle_boxes(m, pos, idx, nf)
    timer.lap("input")
    bounds = box_bounds(lo, hi)
    bvh = _split_and_build(m, pos, idx, lo, hi, (cfg, timer, bounds, nf), report)
    counts = np.asarray(bvh.leaf_count)
    report.update(
        triangles=nf,
        references=bvh.num_refs,
        nodes=bvh.num_nodes,
        leaves=bvh.num_leaves,
        leaf_size_avg=float(counts.mean()),
        leaf_size_max=int(counts.max()),
        stages_ms=timer.stages,
        build_ms=sum(timer.stages.values()),
        backend=cfg.backend,
        threads=dr.thread_count(),
    )
    bvh.report = report
    return bvh
