"""The binary tree the builder works on, before collapse into the flat layout.

One index space for all nodes (see ``radix_tree``): internal nodes ``0 .. n-2``, leaf of
sorted primitive ``j`` at ``(n-1) + j``. Per node one 32-byte record in ``node`` (8
floats: box ``lo`` xyz, ``hi`` xyz, reference count as UInt32 bits, SAH cost), read and
written as two 4-float packets (``read_nodes`` / ``scatter_records``); per internal node its
two children, interleaved in ``child`` (``child[2i]`` left, ``child[2i+1]`` right).

Why records and not one array per field: the builder's kernels visit nodes scattered
over the whole tree (a treelet's 13 nodes, a node's two children), and with eight
separate arrays every node visit touched eight cache lines instead of one. Dr.Jit turns
a gather of a 4-float array into packet loads: 13 dependent reads of 8-float nodes over
a 22 MB table ran in 86-106 ns per lane against 343-452 as 8 field gathers (measured on
this machine, docs/platform-findings.md). The count travels as float bits: it is only
ever moved (gathers, selects, scatters), never computed on as a float.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import drjit as dr

from .backend import fmax, module_of, scatter_group


@dataclass
class CostModel:
    """SAH constants: ``ci`` per internal node, ``ct`` per triangle; leaves hold at
    most ``max_leaf`` references (the leaf option is infinite beyond that)."""

    ci: float = 1.2
    ct: float = 1.0
    max_leaf: int = 8


NODE_FLOATS = 8  # floats per node record: lo xyz, hi xyz, count (UInt32 bits), cost
_COUNT, _COST = 6, 7


def read_nodes(m: ModuleType, node: Any, idx: Any, active: Any = True) -> tuple:
    """(lo, hi, count, cost) of the nodes ``idx`` of a record array ``node``: two
    4-float packet gathers."""
    a = dr.gather(m.Array4f, node, 2 * idx, active)
    b = dr.gather(m.Array4f, node, 2 * idx + 1, active)
    return [a[0], a[1], a[2]], [a[3], b[0], b[1]], dr.reinterpret_array(m.UInt32, b[2]), b[3]


def pack_nodes(m: ModuleType, lo: list, hi: list, count: Any, cost: Any) -> tuple:
    """The two 4-float halves of the records (lo, hi, count, cost), for
    ``scatter_records`` (at ``2 * idx`` and ``2 * idx + 1``)."""
    bits = dr.reinterpret_array(m.Float, m.UInt32(count))
    return m.Array4f(lo[0], lo[1], lo[2], hi[0]), m.Array4f(hi[1], hi[2], bits, cost)


def scatter_records(node: Any, halves: tuple, idx: Any) -> None:
    """Write the records ``halves`` (``pack_nodes``) of nodes ``idx``: both halves in
    one kernel (two plain scatters into one array are two launches)."""
    a, b = halves
    writes = [(node, a, 2 * idx), (node, b, 2 * idx + 1)]
    scatter_group(writes, idx != 0xFFFFFFFF, label="trbvh_node_records")


def cost_index(idx: Any) -> Any:
    """Float index of the cost of nodes ``idx`` in a record array."""
    return NODE_FLOATS * idx + _COST


def count_of(m: ModuleType, node: Any, idx: Any, active: Any = True) -> Any:
    return dr.reinterpret_array(
        m.UInt32, dr.gather(m.Float, node, NODE_FLOATS * idx + _COUNT, active)
    )


@dataclass
class WorkTree:
    m: ModuleType
    n: int  # number of leaves (references)
    child: Any  # UInt32, 2*(n-1)
    node: Any  # Float, NODE_FLOATS*(2n-1): the node records (module docstring)
    area_scale: Any  # Float, 1 entry: the unit of every area and cost (see ``area``)
    _opaque: dict = field(default_factory=dict, repr=False, compare=False)

    def read(self, idx: Any, active: Any = True) -> tuple:
        """(lo, hi, count, cost) of nodes ``idx``."""
        return read_nodes(self.m, self.node, idx, active)

    def cost(self, idx: Any, active: Any = True) -> Any:
        return dr.gather(self.m.Float, self.node, cost_index(idx), active)

    def count(self, idx: Any, active: Any = True) -> Any:
        return count_of(self.m, self.node, idx, active)

    def fields(self) -> tuple:
        """(lo, hi, count, cost) of every node, as separate arrays (copies; for tests
        and reports, not for kernels: see the module docstring)."""
        return self.read(dr.arange(self.m.UInt32, 2 * self.n - 1))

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
        dr.eval(self.child, self.node)


def leaf_cost(a: Any, count: Any, ct: float, max_leaf: int) -> Any:
    """Ct*A*N: the cost of a node of area ``a`` with ``count`` references as one leaf;
    infinite above ``max_leaf`` so that option is never taken. The one definition shared
    by fit, both DP mappings and collapse."""
    return dr.select(count <= max_leaf, ct * a * type(a)(count), dr.inf)


def area(lo: list, hi: list, scale: Any, nonempty: bool = False) -> Any:
    """Surface area of boxes given as component lists (zero for an empty/point box), with
    every extent multiplied by ``scale`` first: the power of two that maps the scene's
    extent to ~2^50 (``area_scale_for``), so that areas and costs are neither denormal
    (flushed to zero by Dr.Jit's worker threads) nor infinite for scenes of any size.
    Scaling every extent by a power of two scales every area and SAH cost exactly by its
    square, so no decision of the builder depends on it where nothing under- or
    overflows. ``nonempty``: the caller's boxes are never empty, so the clamp of negative
    extents to zero is left out (the lane DP's ~120 subset areas per treelet)."""
    ext = ((hi[k] - lo[k]) * scale for k in range(3))
    dx, dy, dz = ext if nonempty else (fmax(e, 0.0) for e in ext)
    return 2.0 * (dx * dy + dy * dz + dz * dx)


def area_scale_for(extent: float) -> float:
    """The power of two that brings ``extent`` (the scene's size) to [2^49, 2^50), within
    2^-100 .. 2^100 (a float32 scale must itself be normal); 1 for a flat, empty or
    non-finite extent. High in the float range, not near 1: the scene's area is then
    ~2^100 and its SAH cost below 2^115, while the area of a part 2^-106 of its size is
    still a normal float (a soup on a +-2^100 ground plane keeps its own SAH)."""
    if not (extent > 0 and math.isfinite(extent)):
        return 1.0
    return 2.0 ** min(max(50 - math.frexp(extent)[1], -100), 100)


def children_of(child: Any, nodes: Any, k: Any = None) -> Any:
    """Both children of each internal node, interleaved: ``[l0, r0, l1, r1, ...]``, from a
    tree's ``child`` array. ``k``: ``arange(2 * len(nodes))``, to pass in from outside a
    frozen function (made inside, its width would be the recorded one)."""
    m = module_of(nodes)
    if k is None:
        k = dr.arange(m.UInt32, 2 * dr.width(nodes))
    return dr.gather(m.UInt32, child, 2 * dr.gather(m.UInt32, nodes, k >> 1) + (k & 1))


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
    # The root as an evaluated array, not a literal: frozen kernels given a literal record
    # a configuration of their own with the value baked in (a new kernel to compile).
    frontier = dr.opaque(m.UInt32, 0, 1)
    levels = []
    while len(frontier) > 0:
        levels.append(frontier)
        kids = children_of(tree.child, frontier)
        go = kids < tree.opaque(ni)
        if min_count > 0:
            go &= tree.count(kids) >= tree.opaque(min_count)
        keep = dr.compress(go)
        if len(keep) == 0:
            break
        frontier = dr.gather(m.UInt32, kids, keep)
    return levels
