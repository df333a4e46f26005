"""Treelet restructuring (Karras & Aila 2013, section 4): form, optimise, reassemble.

A treelet is a node R plus the ``n`` descendants obtained by repeatedly expanding the
treelet leaf of largest surface area. For its ``n`` leaves the optimal topology is found
by dynamic programming over all leaf subsets (bitmasks), smaller subsets first:

    c_opt(S) = min(Ci*A(S) + min_{P subset S} [c_opt(P) + c_opt(S \\ P)],  Ct*A(S)*N(S))

Lane group as warp
------------------
The paper gives each treelet to one 32-thread warp. Here group ``g`` is the 32 lanes
``32g .. 32g+31`` of a kernel and works on treelet ``g``:

* "shared memory" is a scratch array indexed ``g*2^n + subset`` (``area``, ``count``,
  ``leaf_cost``, ``copt``, ``split``) or ``g*8 + leaf`` (the treelet's leaves);
* a warp shuffle is a ``dr.gather`` from such an array;
* a ``__syncthreads()`` between subset sizes is a kernel boundary (``dr.eval``): all
  subsets of size k-1 are final before any lane reads them for size k;
* the work of one subset size is spread over the 32 lanes by ``schedule`` (precomputed
  once per treelet size, partitions enumerated with the paper's bit trick): each lane
  takes one subset and loops over its partitions, or, for sizes with fewer subsets than
  lanes (6 and 7 when n = 7), ``width`` lanes share a subset's partitions and a second
  kernel combines their partial minima, reading them from a scratch row indexed by lane
  (the warp reduction). Minima are taken in a fixed order with a strict ``<``, so no
  atomics are needed and the result does not depend on how lanes are scheduled.

Forming the treelet and writing it back touch only n-1 nodes; they run on one lane per
group (the paper's warp does them with a ballot/argmax over 7 leaves).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from types import ModuleType
from typing import Any

import drjit as dr
import numpy as np

from .backend import fmax, fmin, module_named, scatter_group
from .work_tree import CostModel, WorkTree, area, leaf_cost, pack_nodes

GROUP = 32  # lanes per treelet: one warp
MAX_LEAVES = 8  # stride of the per-treelet leaf tables


@dataclass(frozen=True)
class SizeSchedule:
    """Work of one subset size k for the 32 lanes of a group, in ``passes`` of 32.

    Lane ``l`` of pass ``r`` works on subset ``subset[r*32 + l]`` (0: idle), taking its
    partitions ``share, share+width, ...`` from ``parts`` (row = lane task); ``width``
    lanes share one subset where there are fewer subsets than lanes, as the paper's
    warp does for the largest subsets.
    """

    k: int
    width: int
    passes: int
    subset: np.ndarray  # uint32, passes*32
    share: np.ndarray  # uint32, passes*32
    parts: np.ndarray  # uint32, (passes*32) x per_lane partitions (0 = none)


def partitions(s: int) -> list[int]:
    """The partitions P of subset S, with the paper's bit trick: with d = (S-1) & S
    (S without its lowest bit), P runs over the non-empty subsets of d, so each
    unordered pair {P, S minus P} appears exactly once."""
    d = (s - 1) & s
    p = (-d) & s
    out = []
    while p != 0:
        out.append(p)
        p = (p - d) & s
    return out


@cache
def schedule(n: int) -> tuple[SizeSchedule, ...]:
    """The precomputed lane schedule of the DP for treelets of ``n`` leaves."""
    out = []
    for k in range(2, n + 1):
        subsets = [s for s in range(1, 1 << n) if bin(s).count("1") == k]
        width = 1
        while width * 2 * len(subsets) <= GROUP:
            width *= 2
        nparts = (1 << (k - 1)) - 1
        per_lane = -(-nparts // width)
        tasks = [(s, q) for s in subsets for q in range(width)]
        tasks += [(0, 0)] * (-len(tasks) % GROUP)
        parts = np.zeros((len(tasks), per_lane), np.uint32)
        for t, (s, q) in enumerate(tasks):
            if s:
                mine = partitions(s)[q::width]
                parts[t, : len(mine)] = mine
        arr = np.array(tasks, np.uint32)
        out.append(
            SizeSchedule(k, width, len(tasks) // GROUP, arr[:, 0].copy(), arr[:, 1].copy(), parts)
        )
    return tuple(out)


@dataclass
class TreeletLeaves:
    """Per treelet g and leaf j (index ``g*8 + j``): node id, box, count and cost."""

    m: ModuleType
    groups: int
    n: int
    node: Any
    lo: list
    hi: list
    count: Any
    cost: Any


@dataclass
class SubsetTables:
    """Per treelet g and subset S (index ``g*2^n + S``): the DP's shared tables."""

    area: Any
    count: Any
    leaf_cost: Any  # cost of S as one leaf (Ct*A*N, inf above max_leaf)
    copt: Any  # optimal cost of S (for a single leaf: the node's own cost)
    split: Any  # UInt32: the partition P of S that reaches it


def form_treelets(tree: WorkTree, roots: Any, n: int) -> tuple[TreeletLeaves, list]:
    """Form one treelet per root (one lane each): expand the largest-area treelet leaf
    until there are ``n`` leaves. Returns the leaves and the n-1 internal node ids."""
    m = tree.m
    ni = tree.opaque(tree.n_internal)

    def node_area(x: Any) -> Any:
        lo, hi, _, _ = tree.read(x)
        # tree leaves cannot be expanded
        return dr.select(x < ni, area(lo, hi, tree.area_scale), -1.0)

    def children(x: Any) -> tuple[Any, Any]:
        ok = x < ni
        c0 = dr.gather(m.UInt32, tree.child, 2 * x, ok)
        return c0, dr.gather(m.UInt32, tree.child, 2 * x + 1, ok)

    internal = [roots]
    leaves = list(children(roots))
    areas = [node_area(x) for x in leaves]
    for _ in range(n - 2):
        best_a, best_j = areas[0], dr.zeros(m.UInt32, len(roots))
        for j in range(1, len(leaves)):
            better = areas[j] > best_a
            best_a = dr.select(better, areas[j], best_a)
            best_j = dr.select(better, j, best_j)
        node = leaves[0]
        for j in range(1, len(leaves)):
            node = dr.select(best_j == j, leaves[j], node)
        internal.append(node)
        c0, c1 = children(node)
        a0, a1 = node_area(c0), node_area(c1)
        for j in range(len(leaves)):
            pick = best_j == j
            leaves[j] = dr.select(pick, c0, leaves[j])
            areas[j] = dr.select(pick, a0, areas[j])
        leaves.append(c1)
        areas.append(a1)
    dr.eval(internal)  # scatters into the tree later must not see pending gathers of it
    return _gather_leaves(tree, roots, leaves, n), internal


def _gather_leaves(tree: WorkTree, roots: Any, leaves: list, n: int) -> TreeletLeaves:
    m = tree.m
    t = len(roots)
    g = dr.arange(m.UInt32, t)
    ids = dr.full(m.UInt32, 0, t * MAX_LEAVES)
    writes = [(ids, x, g * MAX_LEAVES + j) for j, x in enumerate(leaves)]
    scatter_group(writes, g < dr.opaque(m.UInt32, t), label="trbvh_treelet_leaf_ids")
    dr.eval(ids)
    valid = (dr.arange(m.UInt32, t * MAX_LEAVES) % MAX_LEAVES) < n
    lo, hi, count, cost = tree.read(ids, valid)
    dr.eval(*lo, *hi, count, cost)
    return TreeletLeaves(m, t, n, ids, lo, hi, count, cost)


def _subset_box(leaves: TreeletLeaves, s: Any, lane_leaves: list) -> tuple:
    """Box and count of the union of the leaves in subset ``s`` (a per-lane bitmask)."""
    m = leaves.m
    lo = [dr.full(m.Float, dr.inf, dr.width(s)) for _ in range(3)]
    hi = [dr.full(m.Float, -dr.inf, dr.width(s)) for _ in range(3)]
    count = dr.zeros(m.UInt32, dr.width(s))
    for j, (llo, lhi, lcount) in enumerate(lane_leaves):
        inside = (s & (1 << j)) != 0
        for k in range(3):
            lo[k] = dr.select(inside, fmin(lo[k], llo[k]), lo[k])
            hi[k] = dr.select(inside, fmax(hi[k], lhi[k]), hi[k])
        count = dr.select(inside, count + lcount, count)
    return lo, hi, count


def _lane_leaves(leaves: TreeletLeaves, g: Any) -> list:
    """Each lane's copy of its treelet's leaf boxes (gathers = shuffles from shared)."""
    m = leaves.m
    out = []
    for j in range(leaves.n):
        idx = g * MAX_LEAVES + j
        lo = [dr.gather(m.Float, a, idx) for a in leaves.lo]
        hi = [dr.gather(m.Float, a, idx) for a in leaves.hi]
        out.append((lo, hi, dr.gather(m.UInt32, leaves.count, idx)))
    return out


def subset_tables(leaves: TreeletLeaves, cm: CostModel, scale: Any) -> SubsetTables:
    """Area (in units of the tree's area ``scale``), count and leaf cost of every subset;
    each of the 32 lanes of a group computes subsets ``l, l+32, ...`` (paper: 4 per
    thread for n = 7)."""
    m, n, t = leaves.m, leaves.n, leaves.groups
    size = 1 << n
    lane = dr.arange(m.UInt32, t * GROUP)
    g, l = lane // GROUP, lane % GROUP
    lane_leaves = _lane_leaves(leaves, g)
    tab_area = dr.zeros(m.Float, t * size)
    tab_count = dr.zeros(m.UInt32, t * size)
    tab_leaf = dr.zeros(m.Float, t * size)
    for r in range((size + GROUP - 1) // GROUP):
        s = l + r * GROUP
        ok = (s < size) & (s != 0)
        lo, hi, count = _subset_box(leaves, s, lane_leaves)
        a = area(lo, hi, scale)
        single = dr.popcnt(s) == 1
        own = dr.gather(m.Float, leaves.cost, g * MAX_LEAVES + dr.tzcnt(s), ok & single)
        lc = dr.select(single, own, leaf_cost(a, count, cm.ct, cm.max_leaf))
        dr.scatter(tab_area, a, g * size + s, ok)
        dr.scatter(tab_count, count, g * size + s, ok)
        dr.scatter(tab_leaf, lc, g * size + s, ok)
    dr.eval(tab_area, tab_count, tab_leaf)
    # c_opt of a single leaf is the node's own cost; larger subsets are filled by the DP.
    copt = dr.select(dr.popcnt(dr.arange(m.UInt32, t * size) % size) == 1, tab_leaf, 0.0)
    split = dr.zeros(m.UInt32, t * size)
    dr.eval(copt, split)
    return SubsetTables(tab_area, tab_count, tab_leaf, copt, split)


def _finish(
    m: ModuleType, tab: SubsetTables, idx: Any, split_cost: Any, cm: CostModel, active: Any
) -> Any:
    """c_opt(S) from its best partition cost: internal node or one leaf, cheaper wins."""
    inner = cm.ci * dr.gather(m.Float, tab.area, idx, active) + split_cost
    return fmin(inner, dr.gather(m.Float, tab.leaf_cost, idx, active))


def _store(tab: SubsetTables, idx: Any, copt: Any, split: Any, active: Any) -> None:
    # Evaluate first: pending gathers from the tables would make the scatter copy them.
    dr.eval(idx, copt, split, active)
    dr.scatter(tab.copt, copt, idx, active)
    dr.scatter(tab.split, split, idx, active)
    dr.eval(tab.copt, tab.split)


def _size_pass(
    m: ModuleType, tab: SubsetTables, sched: SizeSchedule, r: int, g: Any, l: Any, size: int
) -> tuple:
    """One pass of one subset size: each lane's best over its share of partitions."""
    task = l + r * GROUP
    s = dr.gather(m.UInt32, m.UInt32(sched.subset), task)
    parts = m.UInt32(sched.parts.ravel())
    ok = s != 0
    best = dr.full(m.Float, dr.inf, dr.width(g))
    arg = dr.zeros(m.UInt32, dr.width(g))
    per_lane = sched.parts.shape[1]
    for i in range(per_lane):
        p = dr.gather(m.UInt32, parts, task * per_lane + i)
        live = ok & (p != 0)
        c = dr.gather(m.Float, tab.copt, g * size + p, live)
        c += dr.gather(m.Float, tab.copt, g * size + (s ^ p), live)
        better = live & (c < best)
        best, arg = dr.select(better, c, best), dr.select(better, p, arg)
    return s, ok, best, arg


def optimise(leaves: TreeletLeaves, tab: SubsetTables, cm: CostModel) -> None:
    """The subset DP, smaller subsets first; a kernel boundary between sizes is the
    warp's barrier. Lanes sharing a subset combine their partial minima in a second
    kernel (the warp reduction), reading them from a scratch row indexed by lane."""
    m, n, t = leaves.m, leaves.n, leaves.groups
    size = 1 << n
    lane = dr.arange(m.UInt32, t * GROUP)
    g, l = lane // GROUP, lane % GROUP
    for sched in schedule(n):
        for r in range(sched.passes):
            s, ok, best, arg = _size_pass(m, tab, sched, r, g, l, size)
            if sched.width > 1:
                dr.eval(best, arg)
                share = dr.gather(m.UInt32, m.UInt32(sched.share), l + r * GROUP)
                lead = ok & (share == 0)
                for j in range(1, sched.width):
                    cj = dr.gather(m.Float, best, lane + j, lead)
                    better = lead & (cj < best)
                    best = dr.select(better, cj, best)
                    arg = dr.select(better, dr.gather(m.UInt32, arg, lane + j, lead), arg)
                ok = lead
            idx = g * size + s
            _store(tab, idx, _finish(m, tab, idx, best, cm, ok), arg, ok)


def root_costs(leaves: TreeletLeaves, tab: SubsetTables, cm: CostModel) -> Any:
    """c_opt of the full leaf set of every treelet."""
    m, size = leaves.m, 1 << leaves.n
    g = dr.arange(m.UInt32, leaves.groups)
    return dr.gather(m.Float, tab.copt, g * size + (size - 1))


def reassemble(
    tree: WorkTree,
    roots: Any,
    internal: list,
    leaves: TreeletLeaves,
    lookup: Any,
    root_cost: Any,
) -> Any:
    """Rewrite each treelet whose optimal cost is below its current one (one lane per
    treelet): the n-1 internal nodes are reused breadth first for the optimal
    partition tree. ``lookup(s) -> (split, copt)`` reads the DP's tables for a per-lane
    subset. Returns the mask of rewritten treelets."""
    m, n, t = tree.m, leaves.n, leaves.groups
    size = 1 << n
    g = dr.arange(m.UInt32, t)
    rewrite = root_cost < tree.cost(roots)
    lane_leaves = _lane_leaves(leaves, g)
    slot_set = [dr.full(m.UInt32, size - 1, t)] + [dr.zeros(m.UInt32, t) for _ in range(n - 2)]
    nxt = dr.full(m.UInt32, 1, t)
    writes = []  # (target array, value, index)
    for j in range(n - 1):
        s = slot_set[j]
        node = internal[j]
        p, cost = lookup(s)
        for side, sub in enumerate((p, s ^ p)):
            single = dr.popcnt(sub) == 1
            as_leaf = dr.gather(m.UInt32, leaves.node, g * MAX_LEAVES + dr.tzcnt(sub))
            as_node = internal[1]
            for k in range(2, n - 1):
                as_node = dr.select(nxt == k, internal[k], as_node)
            for k in range(1, n - 1):
                slot_set[k] = dr.select(~single & (nxt == k), sub, slot_set[k])
            writes.append((tree.child, dr.select(single, as_leaf, as_node), 2 * node + side))
            nxt = dr.select(single, nxt, nxt + 1)
        lo, hi, count = _subset_box(leaves, s, lane_leaves)
        a, b = pack_nodes(m, lo, hi, count, cost)
        writes += [(tree.node, a, 2 * node), (tree.node, b, 2 * node + 1)]
    dr.eval([w[1] for w in writes], rewrite)
    scatter_group(writes, rewrite, label="trbvh_treelet_reassemble")
    tree.evaluate()
    return rewrite


def _warp_dp(leaves: TreeletLeaves, cm: CostModel, scale: Any) -> tuple[Any, Any]:
    tab = subset_tables(leaves, cm, scale)
    optimise(leaves, tab, cm)
    m, size = leaves.m, 1 << leaves.n
    g = dr.arange(m.UInt32, leaves.groups)

    def lookup(s: Any) -> tuple[Any, Any]:
        idx = g * size + s
        return dr.gather(m.UInt32, tab.split, idx), dr.gather(m.Float, tab.copt, idx)

    return lookup, root_costs(leaves, tab, cm)


def restructure(tree: WorkTree, roots: Any, n: int, cm: CostModel, tally: Any) -> None:
    """Restructure the treelets of ``roots`` (disjoint, 32 lanes each), adding how many
    were rewritten to ``tally`` (a 1-element UInt32)."""
    leaves, internal = form_treelets(tree, roots, n)
    lookup, root_cost = _warp_dp(leaves, cm, tree.area_scale)
    rewritten = reassemble(tree, roots, internal, leaves, lookup, root_cost)
    dr.scatter_reduce(dr.ReduceOp.Add, tally, 1, 0, rewritten, mode=dr.ReduceMode.Local)


def optimal_treelet_costs(
    boxes: np.ndarray,
    leaf_cost: np.ndarray,
    leaf_count: np.ndarray,
    ci: float = 1.2,
    ct: float = 1.0,
    max_leaf: int = 8,
    backend: str = "llvm",
    dp: str = "warp",
) -> np.ndarray:
    """Run the DP kernels on given treelets (T, n leaves): the optimal cost of each.

    Test hook: the same ``subset_tables``/``optimise`` the builder runs, fed with
    synthetic leaves instead of ones formed from a tree.
    """
    m = module_named(backend)
    t, n = leaf_cost.shape
    pad = np.zeros((t, MAX_LEAVES), np.float32)

    def table(x: np.ndarray, dtype: type) -> Any:
        full = pad.astype(dtype)
        full[:, :n] = x
        return full.ravel()

    lo = [m.Float(table(boxes[:, :, k], np.float32)) for k in range(3)]
    hi = [m.Float(table(boxes[:, :, 3 + k], np.float32)) for k in range(3)]
    leaves = TreeletLeaves(
        m,
        t,
        n,
        dr.zeros(m.UInt32, t * MAX_LEAVES),
        lo,
        hi,
        m.UInt32(table(leaf_count, np.uint32)),
        m.Float(table(leaf_cost, np.float32)),
    )
    cm = CostModel(ci, ct, max_leaf)
    if dp == "lane":
        from .treelet_lane import lane_root_costs

        return np.asarray(lane_root_costs(leaves, cm))
    _, root_cost = _warp_dp(leaves, cm, 1.0)
    return np.asarray(root_cost)
