"""Bottom-up fit: node boxes, reference counts N(n) and SAH cost C(n).

C(n) = min(Ci*A(n) + C(left) + C(right), Ct*A(n)*N(n)), the leaf option only where
N(n) <= max_leaf, so C(root) is the SAH of the tree collapsed the way ``collapse`` will.
"""

from __future__ import annotations

from typing import Any

import drjit as dr

from .work_tree import CostModel, WorkTree, area, depth_levels, leaf_cost


def _refit_values(arrays: tuple, nodes: Any, model: tuple) -> tuple:
    """Boxes, counts and costs of internal ``nodes`` from their children (pure)."""
    child, lo_a, hi_a, count_a, cost_a = arrays[0], arrays[1:4], arrays[4:7], arrays[7], arrays[8]
    ci, ct, max_leaf = model
    m = type(nodes)
    c0 = dr.gather(m, child, 2 * nodes)
    c1 = dr.gather(m, child, 2 * nodes + 1)
    f = type(cost_a)
    lo = [dr.minimum(dr.gather(f, a, c0), dr.gather(f, a, c1)) for a in lo_a]
    hi = [dr.maximum(dr.gather(f, a, c0), dr.gather(f, a, c1)) for a in hi_a]
    count = dr.gather(m, count_a, c0) + dr.gather(m, count_a, c1)
    a = area(lo, hi)
    inner = ci * a + dr.gather(f, cost_a, c0) + dr.gather(f, cost_a, c1)
    cost = dr.minimum(inner, leaf_cost(a, count, ct, max_leaf))
    dr.eval(lo, hi, count, cost)
    return lo, hi, count, cost


# Launched once per tree level and round: freezing skips re-tracing it every time.
_refit_frozen = dr.freeze(_refit_values, warn_after=1000)


def fit_nodes(tree: WorkTree, nodes: Any, cm: CostModel, freeze: bool = True) -> None:
    """Refit the internal ``nodes`` (no two in one ancestor chain) from their children."""
    arrays = (tree.child, *tree.lo, *tree.hi, tree.count, tree.cost)
    fn = _refit_frozen if freeze else _refit_values
    lo, hi, count, cost = fn(arrays, nodes, (cm.ci, cm.ct, cm.max_leaf))
    # Scatter outside the frozen function and after evaluating the values: pending
    # reads of the tree would otherwise force a copy of each target array.
    for k in range(3):
        dr.scatter(tree.lo[k], lo[k], nodes)
        dr.scatter(tree.hi[k], hi[k], nodes)
    dr.scatter(tree.count, count, nodes)
    dr.scatter(tree.cost, cost, nodes)
    tree.evaluate()


def recost_expr(arrays: tuple, nodes: Any, model: tuple) -> Any:
    """C(n) of internal ``nodes`` from their own box and count and their children's costs
    (unevaluated: the treelet DP computes its roots' costs with it in its own kernel).
    ``arrays`` = (child, lo x3, hi x3, count, cost) of the tree."""
    child, lo_a, hi_a, count_a, cost_a = arrays[0], arrays[1:4], arrays[4:7], arrays[7], arrays[8]
    ci, ct, max_leaf = model
    m, f = type(nodes), type(cost_a)
    c0 = dr.gather(m, child, 2 * nodes)
    c1 = dr.gather(m, child, 2 * nodes + 1)
    a = area([dr.gather(f, x, nodes) for x in lo_a], [dr.gather(f, x, nodes) for x in hi_a])
    count = dr.gather(m, count_a, nodes)
    inner = ci * a + dr.gather(f, cost_a, c0) + dr.gather(f, cost_a, c1)
    return dr.minimum(inner, leaf_cost(a, count, ct, max_leaf))


def _recost_values(arrays: tuple, nodes: Any, model: tuple) -> Any:
    cost = recost_expr(arrays, nodes, model)
    dr.eval(cost)
    return cost


_recost_frozen = dr.freeze(_recost_values, warn_after=1000)


def recost_nodes(tree: WorkTree, nodes: Any, cm: CostModel, freeze: bool = True) -> None:
    """Refresh only C(n) of ``nodes``: during treelet rounds a node's box and count never
    change (restructuring below it keeps its set of triangles), its children's costs do."""
    arrays = (tree.child, *tree.lo, *tree.hi, tree.count, tree.cost)
    fn = _recost_frozen if freeze else _recost_values
    cost = fn(arrays, nodes, (cm.ci, cm.ct, cm.max_leaf))
    dr.scatter(tree.cost, cost, nodes)
    dr.eval(tree.cost)


def fit(tree: WorkTree, cm: CostModel, freeze: bool = True) -> list:
    """Fit every internal node, deepest level first; returns the depth levels used."""
    levels = depth_levels(tree)
    for nodes in reversed(levels):
        fit_nodes(tree, nodes, cm, freeze)
    return levels
