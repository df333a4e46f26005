"""SAH leaf collapse and the final flat layout (see ``layout``).

A subtree becomes one leaf where C(n) chose the leaf option (Ct*A*N <= Ci*A + C(l) +
C(r), N <= max_leaf) and no ancestor did. Nodes are numbered breadth first in one
top-down pass. The references of each leaf get contiguous slots without a sort: leaf
``j`` owns ``count(j)`` slots from the prefix sum of the counts, and the descent through
its collapsed subtree hands the right child the slots after the left child's
(``slot_of_prim``); ``build._refs`` then orders each leaf's few slots.
"""

from __future__ import annotations

from typing import Any

import drjit as dr

from .backend import buffer, frozen, module_of, scatter_group
from .layout import LEAF_BIT
from .work_tree import CostModel, WorkTree, area, children_of, leaf_cost, read_nodes


def leaf_choice(tree: WorkTree, cm: CostModel) -> Any:
    """Per internal node: True where C(n) takes the leaf option."""
    m, ni = tree.m, tree.n_internal
    i = dr.arange(m.UInt32, ni)
    lo, hi, count, _ = tree.read(i)
    a = area(lo, hi, tree.area_scale)
    c0 = dr.gather(m.UInt32, tree.child, 2 * i)
    c1 = dr.gather(m.UInt32, tree.child, 2 * i + 1)
    inner = cm.ci * a + tree.cost(c0) + tree.cost(c1)
    leaf = leaf_cost(a, count, cm.ct, cm.max_leaf) <= inner
    dr.eval(leaf)
    return leaf


def _level(arrays: tuple, frontier: Any, k: Any, consts: Any, boxes: Any) -> tuple:
    """One breadth-first level of the collapsed tree: for child ``k`` of frontier node
    ``k // 2``, its reference (the next level's node id, or a leaf id with ``LEAF_BIT``),
    its tree node, its box (6 floats at ``6k`` of ``boxes``) and whether it stays an
    internal node. ``arrays`` = (child, node records, leaf choice) of the tree;
    ``consts`` = (internal node count, first id of the next level, leaves so far).

    Traced once and replayed (``_level_frozen``); ``collapse`` copies its outputs into
    the flat arrays with three plain scatters. Traced at every level, its ~40 operations
    and 14 grouped scatters into the flat arrays took ~0.25 ms per level, most of a small
    scene's collapse (teapot-in-stadium: ~8 of 10 ms over 32 levels; now 5.5-6.6 ms
    against 6.9-9.3, and conference 16-19 against 21, main-thread time of alternating
    one-off runs)."""
    child, rec, is_leaf_node = arrays
    m = module_of(frontier)
    ni, next_id, leaves = (dr.gather(m.UInt32, consts, m.UInt32(i)) for i in range(3))
    kids = children_of(child, frontier, k)
    internal = kids < ni
    final_int = internal & ~dr.gather(m.Bool, is_leaf_node, kids, internal)
    int_rank = dr.prefix_sum(m.UInt32(final_int))
    ref = dr.select(final_int, next_id + int_rank, LEAF_BIT | (leaves + k - int_rank))
    lo, hi, _, _ = read_nodes(m, rec, kids)
    writes = [(boxes, v, 6 * k + c) for c, v in enumerate([*lo, *hi])]
    # An always-true per-lane mask (no node id is 0xFFFFFFFF), as in scatter_records: with
    # a literal True the group would run in evaluated mode, a kernel per scatter.
    scatter_group(writes, kids != 0xFFFFFFFF, label="trbvh_collapse_boxes")
    dr.eval(ref, kids, boxes, final_int)
    return ref, kids, boxes, final_int


_level_frozen = frozen(_level)


def collapse(tree: WorkTree, cm: CostModel, freeze: bool = True) -> dict:
    """Flat nodes, leaves and per-primitive leaf ids of the collapsed tree.

    Returns ``node_bounds``, ``node_child``, ``root``, ``leaf_of_prim`` (leaf id of each
    sorted primitive), ``slot_of_prim`` (its slot in its leaf's range), ``leaf_first`` /
    ``leaf_count`` (each leaf's slot range, duplicates of pre-split pieces included),
    ``num_leaves`` and ``depth`` (levels of internal nodes). ``freeze``: replay the
    per-level kernel with ``dr.freeze`` (``_level``).
    """
    m, n, ni = tree.m, tree.n, tree.n_internal
    is_leaf_node = leaf_choice(tree, cm) if ni else None
    if ni == 0 or dr.gather(m.Bool, is_leaf_node, m.UInt32(0))[0]:
        return dict(
            node_bounds=m.Float(),
            node_child=m.UInt32(),
            root=LEAF_BIT,
            leaf_of_prim=dr.zeros(m.UInt32, n),
            slot_of_prim=dr.arange(m.UInt32, n),
            leaf_first=m.UInt32([0]),
            leaf_count=m.UInt32([n]),
            num_leaves=1,
            depth=0,
        )
    # Sized for the nodes that did not choose the leaf option, an upper bound of the
    # collapsed tree's internal nodes (~45% of the binary tree's: sizing for all of them
    # made this the build's memory peak). Uninitialised (a memset of these was ~4% of a
    # kitchen build): the levels write every slot of the 2 * base children and 12 * base
    # bounds that are read back.
    cap = int(dr.count(~is_leaf_node)[0])
    node_bounds = dr.empty(m.Float, 12 * cap)
    node_child = dr.empty(m.UInt32, 2 * cap)
    # The tree node behind each child slot: for the leaf slots, the collapsed subtree to
    # descend afterwards (its leaf id is in node_child), gathered once after the loop.
    slot_node = dr.empty(m.UInt32, 2 * cap)
    # the root as an evaluated array, not a literal (see work_tree.depth_levels)
    frontier, base, leaves, depth = dr.opaque(m.UInt32, 0, 1), 0, 0, 0
    level = _level_frozen if freeze else _level
    while len(frontier) > 0:
        f = len(frontier)
        # The level's scalars as one small array (opaque values: one kernel for all
        # levels), and its widths through inputs (a frozen function replays its own
        # allocations at their recorded sizes, docs/platform-findings.md).
        consts = m.UInt32([ni, base + f, leaves])
        k = dr.arange(m.UInt32, 2 * f)
        boxes = buffer(m.Float, 12 * f)  # every float written by the level
        ref, kids, boxes, final_int = level(
            (tree.child, tree.node, is_leaf_node), frontier, k, consts, boxes
        )
        # Contiguous plain scatters, one per target: child k of the level goes to slot
        # 2 * base + k and its box to floats 12 * base + 6k .. +5.
        first = tree.opaque(base)
        dr.scatter(node_child, ref, 2 * first + k)
        dr.scatter(slot_node, kids, 2 * first + k)
        dr.scatter(node_bounds, boxes, 12 * first + dr.arange(m.UInt32, 12 * f))
        dr.eval(node_child, slot_node, node_bounds)
        keep = dr.compress(final_int)
        n_int = len(keep)  # one read-back per level: the compress sizes say it all
        leaves += 2 * f - n_int
        base += f
        depth += 1
        if n_int == 0:
            break
        frontier = dr.gather(m.UInt32, kids, keep)
    refs = dr.gather(m.UInt32, node_child, dr.arange(m.UInt32, 2 * base))
    leaf_slot = dr.compress((refs & LEAF_BIT) != 0)
    # Leaf ids follow slot order (both are breadth first), so owners[j] is leaf j's.
    owners = dr.gather(m.UInt32, slot_node, leaf_slot)
    leaf_count = tree.count(owners)
    leaf_first = dr.prefix_sum(leaf_count)
    leaf_of_prim = dr.empty(m.UInt32, n)  # _descend writes every primitive's
    slot_of_prim = dr.empty(m.UInt32, n)
    _descend(tree, owners, leaf_first, leaf_of_prim, slot_of_prim)
    if base < cap:
        node_bounds = dr.gather(m.Float, node_bounds, dr.arange(m.UInt32, 12 * base))
    return dict(
        node_bounds=node_bounds,
        node_child=refs,
        root=0,
        leaf_of_prim=leaf_of_prim,
        slot_of_prim=slot_of_prim,
        leaf_first=leaf_first,
        leaf_count=leaf_count,
        num_leaves=leaves,
        depth=depth,
    )


def _descend(tree: WorkTree, nodes: Any, first: Any, leaf_of_prim: Any, slot_of_prim: Any) -> None:
    """Give every primitive the id of the leaf whose collapsed subtree holds it and a slot
    of that leaf's range: ``nodes[j]`` = the subtree root (tree node) of leaf ``j``,
    ``first`` = each leaf's first slot. Slots follow the subtree's left-to-right order:
    one lane per slot descends from its leaf's root to the slot's primitive by the
    subtree counts (left where the rank is below the left child's count), so the whole
    mapping is one kernel, where a top-down pass over the subtrees' levels took a
    compress (a sync) per level."""
    m, n, ni = tree.m, tree.n, tree.opaque(tree.n_internal)
    # The leaf of each slot: a 1 at each leaf's first slot, summed (every leaf has >= 1).
    starts = dr.zeros(m.UInt32, n)
    dr.scatter(starts, 1, first)
    leaf = dr.cumsum(starts) - 1
    del starts  # the loop below holds three slot-sized arrays; this would be a fourth
    slot = dr.arange(m.UInt32, n)
    node = dr.gather(m.UInt32, nodes, leaf)
    rank = slot - dr.gather(m.UInt32, first, leaf)

    def body(node: Any, rank: Any) -> tuple:
        left = dr.gather(m.UInt32, tree.child, 2 * node)
        right = dr.gather(m.UInt32, tree.child, 2 * node + 1)
        n_left = tree.count(left)
        on_left = rank < n_left
        return dr.select(on_left, left, right), dr.select(on_left, rank, rank - n_left)

    node, _ = dr.while_loop((node, rank), lambda node, rank: node < ni, body)
    dr.scatter(leaf_of_prim, leaf, node - ni)
    dr.scatter(slot_of_prim, slot, node - ni)
    dr.eval(leaf_of_prim, slot_of_prim)
