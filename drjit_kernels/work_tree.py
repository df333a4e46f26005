"""The binary tree the builder works on, before collapse into the flat layout.

One index space for all nodes (see ``radix_tree``): internal nodes ``0 .. n-2``, leaf of
sorted primitive ``j`` at ``(n-1) + j``. Per node: box (``lo``/``hi``, 3 Float arrays
each), reference count ``count`` and SAH cost ``cost``; per internal node its two
children, interleaved in ``child`` (``child[2i]`` left, ``child[2i+1]`` right) so that
both children of a node are one contiguous pair.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import drjit as dr


@dataclass
class CostModel:
    """SAH constants: ``ci`` per internal node, ``ct`` per triangle; leaves hold at
    most ``max_leaf`` references (the leaf option is infinite beyond that)."""

    ci: float = 1.2
    ct: float = 1.0
    max_leaf: int = 8


@dataclass
class WorkTree:
    m: ModuleType
    n: int  # number of leaves (references)
    child: Any  # UInt32, 2*(n-1)
    lo: list  # 3 x Float, 2n-1
    hi: list
    count: Any  # UInt32, 2n-1
    cost: Any  # Float, 2n-1
    _opaque: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_internal(self) -> int:
        return self.n - 1

    def opaque(self, value: int) -> Any:
        """``value`` as an opaque UInt32: per-scene sizes baked into kernels as literals
        would give every scene its own kernels, compiled again (seconds for the big ones).
        Kept per value: each new opaque is a memset launch, and the same few values (the
        internal node count above all) are asked for at every level of every round."""
        if value not in self._opaque:
            self._opaque[value] = dr.opaque(self.m.UInt32, value)
        return self._opaque[value]

    def evaluate(self) -> None:
        dr.eval(self.child, *self.lo, *self.hi, self.count, self.cost)


def leaf_cost(a: Any, count: Any, ct: float, max_leaf: int) -> Any:
    """Ct*A*N: the cost of a node of area ``a`` with ``count`` references as one leaf;
    infinite above ``max_leaf`` so that option is never taken. The one definition shared
    by fit, both DP mappings and collapse."""
    return dr.select(count <= max_leaf, ct * a * type(a)(count), dr.inf)


def area(lo: list, hi: list) -> Any:
    """Surface area of boxes given as component lists (zero for an empty/point box)."""
    dx, dy, dz = (dr.maximum(hi[k] - lo[k], 0.0) for k in range(3))
    return 2.0 * (dx * dy + dy * dz + dz * dx)


def children_of(tree: WorkTree, nodes: Any) -> Any:
    """Both children of each internal node, interleaved: ``[l0, r0, l1, r1, ...]``."""
    k = dr.arange(tree.m.UInt32, 2 * dr.width(nodes))
    return dr.gather(
        tree.m.UInt32, tree.child, 2 * dr.gather(tree.m.UInt32, nodes, k // 2) + (k & 1)
    )


def depth_levels(tree: WorkTree, min_count: int = 0) -> list:
    """Internal node ids grouped by depth, root level first (one small kernel per level);
    only nodes with at least ``min_count`` leaves if given.

    Processing these lists deepest first visits every node after all its descendants:
    the level-wise equivalent of Karras' bottom-up traversal with atomic counters,
    without relying on the ordering of relaxed atomics. The nodes with ``min_count``
    leaves or more are a top part of the tree (a parent has more leaves than its child),
    so the descent stops below them: the same lists as filtering each full level.
    """
    m, ni = tree.m, tree.n_internal
    if ni == 0 or tree.n < min_count:  # the root holds all n leaves
        return []
    frontier = m.UInt32([0])
    levels = []
    while len(frontier) > 0:
        levels.append(frontier)
        kids = children_of(tree, frontier)
        go = kids < tree.opaque(ni)
        if min_count > 0:
            go &= dr.gather(m.UInt32, tree.count, kids) >= tree.opaque(min_count)
        keep = dr.compress(go)
        if len(keep) == 0:
            break
        frontier = dr.gather(m.UInt32, kids, keep)
    return levels
