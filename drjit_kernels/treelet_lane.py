"""Treelet restructuring with one SIMD lane per treelet (``BuildConfig.dp = 'lane'``).

The warp mapping of ``treelet.py`` is the paper's and the right one for CUDA. On a CPU,
a "warp" of 32 Dr.Jit lanes is two SIMD packets that can only talk through memory, so
every barrier of the DP is a kernel launch and every table a round trip through
gigabytes of scratch. Here each lane forms its treelet, runs the same DP with the
2^n-entry tables in registers, and writes the result back, all in one kernel:

* subsets in increasing numeric order are already smaller-first (every partition of S
  is numerically below S), so no barrier is needed;
* the recurrence, the partitions (same bit trick, ``treelet.partitions``) and the
  tie-breaking (first minimum) are those of the warp version: both give the same cost;
* the kernel is large (~9,100 operations for n = 7) and is launched once per tree level,
  so tracing it in Python would dominate; it is wrapped in ``dr.freeze``, which records
  the launch once and replays it for every level (all widths follow ``roots``);
* the DP keeps only the minimum cost of each subset, not the partition reaching it; the
  write-back (the optimal topology, top-down) runs only for improved treelets, in a
  symbolic ``if``: it reads the costs from a local array, finds the best partition of
  each subset it visits again, and writes its ~60 values into the treelet's row of one
  buffer, which a small kernel outside the frozen function scatters into the tree.
"""

from __future__ import annotations

from typing import Any

import drjit as dr

from .backend import fmax, fmin, frozen, module_of, scratch
from .fit import recost_expr
from .treelet import partitions
from .work_tree import NODE_FLOATS, area, cost_index, leaf_cost, read_nodes


def _form(m: Any, arrays: tuple, roots: Any, n: int, ni: Any) -> tuple[list, list]:
    """Expand the largest-area treelet leaf until there are n leaves (as treelet.py)."""
    child, rec, scale = arrays

    def node_area(x: Any) -> Any:
        lo, hi, _, _ = read_nodes(m, rec, x)
        return dr.select(x < ni, area(lo, hi, scale), -1.0)

    def children(x: Any) -> tuple[Any, Any]:
        ok = x < ni
        return (dr.gather(m.UInt32, child, 2 * x, ok), dr.gather(m.UInt32, child, 2 * x + 1, ok))

    internal = [roots]
    leaves = list(children(roots))
    areas = [node_area(x) for x in leaves]
    zero = roots & 0
    for _ in range(n - 2):
        best_a, best_j = areas[0], zero
        for j in range(1, len(leaves)):
            better = areas[j] > best_a
            best_a, best_j = dr.select(better, areas[j], best_a), dr.select(better, j, best_j)
        node = leaves[0]
        for j in range(1, len(leaves)):
            node = dr.select(best_j == j, leaves[j], node)
        internal.append(node)
        c0, c1 = children(node)
        a0 = node_area(c0)
        for j in range(len(leaves)):
            pick = best_j == j
            leaves[j], areas[j] = dr.select(pick, c0, leaves[j]), dr.select(pick, a0, areas[j])
        leaves.append(c1)
        areas.append(node_area(c1))
    return leaves, internal


def _dp(leaf_data: list, n: int, model: tuple, scale: Any) -> tuple[list, Any]:
    """c_opt of every subset, in registers. Only the minimum over the partitions is kept
    here (add + min per partition): tracking the arg-min too (a compare and a select per
    partition, and 120 more live registers to the write-back) made the DP kernel
    measurably slower; the write-back finds the partitions of the <= n - 1 subsets it
    visits again (``_best_partition``), with the same sums and tie-breaking. The one
    exception is the root subset, which every write-back visits and which has the most
    partitions (63 for n = 7): its arg-min is tracked here (+2% operations), and the
    DP kernel got 5-10% faster (kernel history, conference and kitchen, alternating runs
    of a one-off script). Returns (c_opt per subset, the root subset's best partition).
    ``leaf_data``: (lo, hi, count, cost) of each treelet leaf; ``scale``: the tree's
    area scale."""
    ci, ct, max_leaf = model
    size = 1 << n
    lo, hi, count, copt = [None] * size, [None] * size, [None] * size, [None] * size
    # Reference counts as floats (exact far beyond max_leaf): the leaf cost of each subset
    # then needs no conversion.
    for j, (llo, lhi, lcount, lcost) in enumerate(leaf_data):
        s = 1 << j
        lo[s], hi[s], count[s], copt[s] = llo, lhi, type(lcost)(lcount), lcost
    for s in range(1, size):
        if s & (s - 1) == 0:
            continue
        rest, low = s & (s - 1), s & -s
        lo[s] = [fmin(lo[rest][k], lo[low][k]) for k in range(3)]
        hi[s] = [fmax(hi[rest][k], hi[low][k]) for k in range(3)]
        count[s] = count[rest] + count[low]
        best, arg = None, None
        for p in partitions(s):
            c = copt[p] + copt[s ^ p]
            if best is None:
                best, arg = c, (leaf_data[0][2] & 0) + p if s == size - 1 else None
            elif s == size - 1:
                better = c < best
                best, arg = dr.select(better, c, best), dr.select(better, p, arg)
            else:
                best = fmin(c, best)
        # a union of non-empty boxes is never empty: no clamp (3 of ~15 operations)
        a = area(lo[s], hi[s], scale, nonempty=True)
        copt[s] = fmin(ci * a + best, leaf_cost(a, count[s], ct, max_leaf))
    return copt, arg


def _best_partition(m: Any, copt_at: Any, s: Any) -> Any:
    """The first partition P of subset ``s`` (per lane) with the lowest
    c_opt(P) + c_opt(S \\ P), in ``treelet.partitions`` order: the one the DP's minimum
    came from (the same float sums; the first minimum, as the warp mapping picks)."""
    d = (s - 1) & s
    p = (0 - d) & s

    def body(p: Any, best: Any, arg: Any) -> tuple:
        c = copt_at[p] + copt_at[s ^ p]
        better = c < best
        return (p - d) & s, dr.select(better, c, best), dr.select(better, p, arg)

    best = dr.full(m.Float, dr.inf, dr.width(s))
    _, _, arg = dr.while_loop(
        (p, best, p), lambda p, *_: p != 0, body, label="trbvh_treelet_partition"
    )
    return arg


def _as_local(values: list, like: Any) -> Any:
    """``values`` (one register per subset, ``None`` where unused) as a per-lane local
    array, so the write-back reads entry ``s`` with one indexed load. A select chain over
    all 2^n subsets per read (12 reads for n = 7) kept every table entry live to the end
    of the kernel and cost 2.2x the DP itself (conference, measured)."""
    t = type(next(v for v in values if v is not None))
    out = dr.alloc_local(t, len(values), dr.zeros(t, dr.width(like)))
    for s, v in enumerate(values):
        if v is not None:
            out[s] = v
    return out


def _chain(values: list, s: Any) -> Any:
    """values[s] for a per-lane s (registers cannot be indexed dynamically); values[0]
    where s is out of range."""
    out = values[0]
    for c in range(1, len(values)):
        out = dr.select(s == c, values[c], out)
    return out


def _union(leaf_data: list, s: Any) -> tuple[list, list, Any]:
    lo, hi, count = None, None, None
    for j, (llo, lhi, lcount, _) in enumerate(leaf_data):
        inside = (s & (1 << j)) != 0
        if lo is None:
            lo = [dr.select(inside, v, dr.inf) for v in llo]
            hi = [dr.select(inside, v, -dr.inf) for v in lhi]
            count = dr.select(inside, lcount, 0)
            continue
        lo = [dr.select(inside, fmin(a, v), a) for a, v in zip(lo, llo, strict=True)]
        hi = [dr.select(inside, fmax(a, v), a) for a, v in zip(hi, lhi, strict=True)]
        count = dr.select(inside, count + lcount, count)
    return lo, hi, count


def _rebuild(roots: Any, n: int, leaves: list, internal: list, dp: tuple) -> tuple:
    """The optimal topology, top-down from the root subset, in the order of a row of the
    write-back buffer (``_slots``): the 2(n - 1) children of internal nodes 0 .. n - 2
    (``2j + side``), and the records of internal nodes 1 .. n - 2 (the root keeps its box
    and count; ``_scatter`` writes its refreshed cost for every treelet). ``dp`` =
    (c_opt per subset, the root subset's best partition, the leaves' records)."""
    copt, root_split, leaf_data = dp
    size = 1 << n
    m = module_of(roots)
    copt_at = _as_local(copt, roots)
    slot_set = [(roots & 0) + (size - 1)] + [roots & 0 for _ in range(n - 2)]
    nxt = (roots & 0) + 1
    children, records = [], []
    for j in range(n - 1):
        s = slot_set[j]
        # the root subset's partition comes from the DP (tracked there for it alone)
        p = root_split if j == 0 else _best_partition(m, copt_at, s)
        for sub in (p, s ^ p):
            single = dr.popcnt(sub) == 1
            as_leaf = _chain(leaves, dr.tzcnt(sub))
            as_node = _chain(internal, nxt)  # nxt is in 1 .. n-2 wherever it is used
            for k in range(1, n - 1):
                slot_set[k] = dr.select(~single & (nxt == k), sub, slot_set[k])
            children.append(dr.select(single, as_leaf, as_node))
            nxt = dr.select(single, nxt, nxt + 1)
        if j > 0:
            lo, hi, count = _union(leaf_data, s)
            box = [dr.reinterpret_array(m.UInt32, x) for x in (*lo, *hi)]
            records += [*box, count, dr.reinterpret_array(m.UInt32, copt_at[s])]
    return children, records


def _slots(n: int) -> tuple[int, int, int]:
    """The layout of a treelet's row in the write-back buffer: the n - 1 internal node
    ids, then the 2(n - 1) child values (2j + side), then the records of internal nodes
    1 .. n - 2 (NODE_FLOATS words each, float bits). Returns (first child slot, first
    record slot, row stride: a power of two, so the scatter kernel finds a slot's row
    and place with a shift and a mask)."""
    first_child = n - 1
    first_record = first_child + 2 * (n - 1)
    used = first_record + NODE_FLOATS * (n - 2)
    return first_child, first_record, 1 << (used - 1).bit_length()


def _lane_restructure(arrays: tuple, roots: Any, n: int, ni: Any, model: tuple, out: Any) -> tuple:
    m = module_of(roots)
    leaves, internal = _form(m, arrays, roots, n, ni)
    leaf_data = [read_nodes(m, arrays[1], x) for x in leaves]
    dp = (*_dp(leaf_data, n, model, arrays[2]), leaf_data)  # (c_opt, root split, leaves)
    # The root's cost, refreshed here from its children (a descendant treelet may have
    # been rewritten at a deeper level): the refit of the roots, in the DP's kernel.
    fresh = recost_expr(arrays, roots, model)
    best = dp[0][(1 << n) - 1]
    rewrite = best < fresh
    root_cost = dr.select(rewrite, best, fresh)
    row = dr.arange(m.UInt32, dr.width(roots)) * _slots(n)[2]

    # The write-back runs in a symbolic ``if`` on ``rewrite``: packets with no improved
    # treelet skip it (most of them in later rounds), and its local arrays are real
    # per-lane memory only in a symbolic region (outside one, Dr.Jit emulates them with
    # evaluated arrays). It fills the treelet's row of ``out`` (``_slots``).
    def rebuild(row):
        children, records = _rebuild(roots, n, leaves, internal, dp)
        for f, word in enumerate([*internal, *children, *records]):  # the row, in order
            dr.scatter(out, word, row + f)
        return ()

    dr.if_stmt((row,), rewrite, rebuild, lambda row: (), label="trbvh_treelet_write")
    dr.eval(out, rewrite, root_cost)
    return out, rewrite, root_cost


# Scatters stay outside the frozen function: inside it, the recording holds references
# to the tree arrays, so scattering into them would copy all of them at every level
# (measured: freezing the scatters too makes the conference build 1.8x slower).
def _scatter(arrays: list, roots: Any, done: tuple, tally: Any, n: int, padded: bool) -> None:
    """The rows of the rewritten treelets into the tree, every root's refreshed cost and
    the count of rewritten treelets, as one kernel (a dr.count per level was two more
    launches). A lane per treelet loops over its row's writes; the others write their
    root's cost and stop. ``padded``: a single treelet on two lanes (``restructure_lane``),
    whose second lane writes nothing.

    Why a row buffer and a loop rather than one value array per write: the ~60 scatters
    of those arrays were traced again at every level, 0.22 ms each time (21 of
    teapot-in-stadium's 84 ms pre-split build); the loop body is ~20 operations, traced
    in 0.07 ms. A lane per slot traced in 0.05 ms but ran 64 lanes per treelet, most of
    them masked off: its kernels took 33 ms per pre-split conference build against 20
    for the per-write arrays and 13 for the loop (kernel history)."""
    out, rewrite, root_cost = done
    m = module_of(roots)
    q = dr.zeros(m.UInt32, dr.width(roots))  # the loop's counter; past the end: done
    if padded:  # (only then: a mask with the width in it would compile a kernel per width)
        second = dr.arange(m.UInt32, 2) == 1
        rewrite &= ~second
    first_child, first_record, stride = _slots(n)
    shift = stride.bit_length() - 1
    n_child = 2 * (n - 1)
    writes = n_child + NODE_FLOATS * (n - 2)
    per_record = NODE_FLOATS.bit_length() - 1
    row = dr.arange(m.UInt32, dr.width(roots)) << shift
    child, rec = arrays[0], arrays[1]

    def body(q):
        first = q == 0
        is_child = rewrite & (q < n_child)
        is_record = rewrite & (q >= n_child)
        word = dr.gather(m.UInt32, out, row + first_child + q, rewrite)
        j = dr.select(is_child, q >> 1, 1 + ((q - n_child) >> per_record))
        node = dr.gather(m.UInt32, out, row + j, rewrite)
        dr.scatter(child, word, 2 * node + (q & 1), is_child)
        value = dr.select(first, root_cost, dr.reinterpret_array(m.Float, word))
        word_at = NODE_FLOATS * node + ((q - n_child) & (NODE_FLOATS - 1))
        dr.scatter(rec, value, dr.select(first, cost_index(roots), word_at), is_record | first)
        return (dr.select(rewrite, q + 1, writes),)

    if padded:
        q = dr.select(second, writes, q)
    dr.while_loop((q,), lambda q: q < writes, body, label="trbvh_treelet_scatter")
    dr.scatter_reduce(dr.ReduceOp.Add, tally, 1, 0, rewrite, mode=dr.ReduceMode.Local)
    dr.eval(arrays, tally)


_frozen = frozen(_lane_restructure)


def restructure_lane(
    tree: Any,
    roots: Any,
    n: int,
    model: tuple,
    tally: Any,
    freeze: bool = True,
    widest: int = 0,
) -> None:
    """Restructure the treelets of ``roots`` (one lane each), adding how many were
    rewritten to ``tally`` (a 1-element UInt32). ``model`` = (ci, ct, max_leaf). The
    roots' costs are refreshed from their children first, in the same kernel (the
    rounds' only refit: no other node's subtree changes). ``widest``: the most roots of
    any level so far; the write-back buffer is sized for it, so that every level of
    every round replays one recording (``backend.scratch``)."""
    arrays = [tree.child, tree.node, tree.area_scale]
    fn = _frozen if freeze else _lane_restructure
    padded = dr.width(roots) == 1
    if padded:
        # dr.freeze records a width-1 input as a configuration of its own (one more
        # ~9 ms trace of this kernel per process): a single treelet runs on two lanes
        # instead, and only the first one's results are written.
        roots = dr.gather(tree.m.UInt32, roots, dr.arange(tree.m.UInt32, 2) & 0)
    # every slot the scatter reads is written first (rows of rewritten treelets)
    out = scratch(tree.m.UInt32, _slots(n)[2] * max(widest, dr.width(roots)))
    done = fn(tuple(arrays), roots, n, tree.opaque(tree.n_internal), model, out)
    del out  # the frozen function's buffer is the one in ``done``
    _scatter(arrays, roots, done, tally, n, padded)


def lane_root_costs(leaves: Any, cm: Any) -> Any:
    """Test hook: the lane DP's optimal cost for synthetic treelets (``TreeletLeaves``
    laid out ``g*8 + j``), read through the same ``_dp`` the builder runs."""
    m, n = leaves.m, leaves.n
    g = dr.arange(m.UInt32, leaves.groups)
    data = []
    for j in range(n):
        x = g * 8 + j
        data.append(
            (
                [dr.gather(m.Float, a, x) for a in leaves.lo],
                [dr.gather(m.Float, a, x) for a in leaves.hi],
                dr.gather(m.UInt32, leaves.count, x),
                dr.gather(m.Float, leaves.cost, x),
            )
        )
    copt, _ = _dp(data, n, (cm.ci, cm.ct, cm.max_leaf), 1.0)
    return copt[(1 << n) - 1]
