"""SAH cost of a BVH in the flat layout, as Dr.Jit gathers and one reduction.

Cost, normalised by the root box area (so it is scale-free and comparable across
builders)::

    ( sum_internal ci * A(node box) + sum_leaves ct * A(leaf box) * count ) / A(root box)

A node's box is the one its parent stores for it; the root box is the union of the root's
two child boxes, so the root itself contributes exactly ``ci``. A single-leaf root costs
``ct * count``. Every child slot of ``node_child`` is one non-root node, so the sum runs
over slots without a traversal (valid for a tree, which ``validate_bvh`` checks).

Areas are computed and summed in double precision: millions of float32 terms would
otherwise lose digits that builder comparisons care about.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import drjit as dr

from .backend import fmax
from .layout import LEAF_BIT, Bvh

_INDEX_MASK = ~LEAF_BIT & 0xFFFFFFFF  # a Python int; ~LEAF_BIT alone is negative


def _backend_module(x: Any) -> ModuleType:
    """``drjit.cuda`` or ``drjit.llvm``, following the input; numpy input goes to LLVM."""
    if dr.is_array_v(x) and dr.backend_v(x) == dr.JitBackend.CUDA:
        return dr.cuda
    return dr.llvm


def _slot_areas(m: ModuleType, bounds: Any, slot: Any) -> Any:
    """Surface area (Float64) of the boxes stored in the given child slots."""
    c = [m.Float64(dr.gather(m.Float, bounds, 6 * slot + k)) for k in range(6)]
    # An inverted (empty) box has no area rather than a negative one.
    dx, dy, dz = (fmax(c[k + 3] - c[k], 0.0) for k in range(3))
    return 2.0 * (dx * dy + dy * dz + dz * dx)


def _root_area(m: ModuleType, bounds: Any, root: int) -> float:
    """Area of the union of the root node's two child boxes."""
    b = [dr.gather(m.Float, bounds, m.UInt32(12 * root + k, 12 * root + 6 + k)) for k in range(6)]
    ext = [
        max(dr.max(b[k + 3]).numpy().item() - dr.min(b[k]).numpy().item(), 0.0) for k in range(3)
    ]
    return 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[2] * ext[0])


def sah_cost(bvh: Bvh, ci: float = 1.2, ct: float = 1.0) -> float:
    """SAH cost of ``bvh`` normalised by its root box area (see the module docstring).

    If the root box has zero area (all geometry on a line or a point) the ratio is 0/0;
    we then take the limit in which every node is as likely to be hit as the root:
    ``ci * internal_nodes + ct * references``.
    """
    m = _backend_module(bvh.node_child)
    count = m.UInt32(bvh.leaf_count)
    if int(bvh.root) & LEAF_BIT:
        return ct * float(dr.gather(m.UInt32, count, int(bvh.root) & _INDEX_MASK)[0])
    bounds = m.Float(bvh.node_bounds)
    child = m.UInt32(bvh.node_child)
    slot = dr.arange(m.UInt32, dr.width(child))
    is_leaf = (child & LEAF_BIT) != 0
    n = m.Float64(dr.gather(m.UInt32, count, child & _INDEX_MASK, is_leaf))
    weight = dr.select(is_leaf, ct * n, m.Float64(ci))
    a_root = _root_area(m, bounds, int(bvh.root))
    if a_root <= 0.0:
        return ci * (dr.width(child) // 2) + ct * float(dr.sum(n)[0])
    return ci + float(dr.sum(weight * _slot_areas(m, bounds, slot))[0]) / a_root
