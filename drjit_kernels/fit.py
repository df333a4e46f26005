"""Bottom-up fit: node boxes, reference counts N(n) and SAH cost C(n).

C(n) = min(Ci*A(n) + C(left) + C(right), Ct*A(n)*N(n)), the leaf option only where
N(n) <= max_leaf, so C(root) is the SAH of the tree collapsed the way ``collapse`` will.
"""

from __future__ import annotations

from typing import Any

import drjit as dr

from .backend import fmax, fmin, frozen, module_of
from .work_tree import (
    CostModel,
    WorkTree,
    area,
    cost_index,
    depth_levels,
    leaf_cost,
    pack_nodes,
    read_nodes,
    scatter_records,
)


def _refit_values(arrays: tuple, nodes: Any, model: tuple) -> tuple:
    """The records (two 4-float halves, ``work_tree.pack_nodes``) of internal ``nodes``
    from their children (pure). ``arrays`` = (child, node records, area scale) of the
    tree."""
    child, rec, scale = arrays
    ci, ct, max_leaf = model
    m = module_of(nodes)
    lo0, hi0, n0, cost0 = read_nodes(m, rec, dr.gather(m.UInt32, child, 2 * nodes))
    lo1, hi1, n1, cost1 = read_nodes(m, rec, dr.gather(m.UInt32, child, 2 * nodes + 1))
    lo = [fmin(a, b) for a, b in zip(lo0, lo1, strict=True)]
    hi = [fmax(a, b) for a, b in zip(hi0, hi1, strict=True)]
    count = n0 + n1
    a = area(lo, hi, scale)
    cost = fmin(ci * a + cost0 + cost1, leaf_cost(a, count, ct, max_leaf))
    halves = pack_nodes(m, lo, hi, count, cost)
    dr.eval(halves)
    return halves


# Launched once per tree level and round: freezing skips re-tracing it every time.
_refit_frozen = frozen(_refit_values)


def fit_nodes(tree: WorkTree, nodes: Any, cm: CostModel, freeze: bool = True) -> None:
    """Refit the internal ``nodes`` (no two in one ancestor chain) from their children."""
    fn = _refit_frozen if freeze else _refit_values
    arrays = (tree.child, tree.node, tree.area_scale)
    halves = fn(arrays, nodes, (cm.ci, cm.ct, cm.max_leaf))
    # Scatter outside the frozen function and after evaluating the values: pending
    # reads of the tree would otherwise force a copy of the target array.
    scatter_records(tree.node, halves, nodes)
    tree.evaluate()


def recost_expr(arrays: tuple, nodes: Any, model: tuple) -> Any:
    """C(n) of internal ``nodes`` from their own box and count and their children's costs
    (unevaluated: the treelet DP computes its roots' costs with it in its own kernel).
    ``arrays`` = (child, node records, area scale) of the tree."""
    child, rec, scale = arrays
    ci, ct, max_leaf = model
    m = module_of(nodes)
    lo, hi, count, _ = read_nodes(m, rec, nodes)
    c0 = dr.gather(m.UInt32, child, 2 * nodes)
    c1 = dr.gather(m.UInt32, child, 2 * nodes + 1)
    a = area(lo, hi, scale)
    cost0, cost1 = (dr.gather(m.Float, rec, cost_index(c)) for c in (c0, c1))
    return fmin(ci * a + cost0 + cost1, leaf_cost(a, count, ct, max_leaf))


def _recost_values(arrays: tuple, nodes: Any, model: tuple) -> Any:
    cost = recost_expr(arrays, nodes, model)
    dr.eval(cost)
    return cost


_recost_frozen = frozen(_recost_values)


def recost_nodes(tree: WorkTree, nodes: Any, cm: CostModel, freeze: bool = True) -> None:
    """Refresh only C(n) of ``nodes``: during treelet rounds a node's box and count never
    change (restructuring below it keeps its set of triangles), its children's costs do."""
    fn = _recost_frozen if freeze else _recost_values
    cost = fn((tree.child, tree.node, tree.area_scale), nodes, (cm.ci, cm.ct, cm.max_leaf))
    dr.scatter(tree.node, cost, cost_index(nodes))
    dr.eval(tree.node)


def fit(tree: WorkTree, cm: CostModel, freeze: bool = True) -> list:
    """Fit every internal node, deepest level first; returns the depth levels used."""
    levels = depth_levels(tree)
    for nodes in reversed(levels):
        fit_nodes(tree, nodes, cm, freeze)
    return levels
