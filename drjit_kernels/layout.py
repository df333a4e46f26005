"""The flat BVH layout: the one contract between the builder and the traversal.

All arrays are 1-D Dr.Jit arrays of one backend (``drjit.llvm`` or ``drjit.cuda``).

Nodes (``I`` internal nodes, root first, numbered breadth first):
  ``node_bounds``  Float, 12*I: for node ``i`` the boxes of its two children,
                   ``[lo.x, lo.y, lo.z, hi.x, hi.y, hi.z]`` of child 0 then of child 1,
                   so one node fetch tests both children.
  ``node_child``   UInt32, 2*I: child reference ``c``; ``c & LEAF_BIT`` marks a leaf whose
                   index is ``c & ~LEAF_BIT``, otherwise ``c`` is an internal node index.
Leaves (``L`` leaves):
  ``leaf_first``, ``leaf_count``  UInt32, L: a range into the reference arrays.
References (``R`` >= number of triangles; more with pre-splitting):
  ``ref_tri``      UInt32, R: original triangle index of each reference, in leaf order.
  ``ref_verts``    Float, 9*R: the triangle's three vertices (v0, v1, v2, xyz each) in leaf
                   order, so the leaf loop reads triangles without an indirection.
``root`` is a child reference: an internal node (0) or, for tiny inputs, a single leaf.

Coordinates are the input's, except that denormal ones (0 < |x| < 2^-126) are flushed to
zero (``flush_denormals``): Dr.Jit's worker threads do so in every arithmetic operation,
so the boxes could not contain them, and the builder stores the vertices it bounded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

LEAF_BIT = 0x80000000


def scene_extent(lo: tuple, hi: tuple) -> float:
    """The largest side of the box ``lo``/``hi`` (3 floats each): the scale the builder's
    areas, the wide collapse and the triangle test adapt their float32 range to."""
    return float(max(h - l for l, h in zip(lo, hi, strict=True)))


def flush_denormals(pos: np.ndarray) -> np.ndarray:
    """float32 ``pos`` with every denormal coordinate (0 < |x| < 2^-126) set to zero, a
    copy only where there is one (see the module docstring)."""
    tiny = np.abs(pos) < np.finfo(np.float32).tiny
    return np.where(tiny, np.float32(0.0), pos) if tiny.any() else pos


@dataclass
class Bvh:
    """A binary BVH in the flat layout described in this module's docstring."""

    node_bounds: Any
    node_child: Any
    leaf_first: Any
    leaf_count: Any
    ref_tri: Any
    ref_verts: Any
    root: int
    num_triangles: int
    bounds_lo: tuple[float, float, float]
    bounds_hi: tuple[float, float, float]
    report: dict = field(default_factory=dict)

    @property
    def num_nodes(self) -> int:
        return len(self.node_child) // 2

    @property
    def num_leaves(self) -> int:
        return len(self.leaf_first)

    @property
    def num_refs(self) -> int:
        return len(self.ref_tri)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """All arrays as numpy (for tests, oracles and serialisation)."""
        return {
            "node_bounds": np.asarray(self.node_bounds, dtype=np.float32).reshape(-1, 2, 6),
            "node_child": np.asarray(self.node_child, dtype=np.uint32).reshape(-1, 2),
            "leaf_first": np.asarray(self.leaf_first, dtype=np.uint32),
            "leaf_count": np.asarray(self.leaf_count, dtype=np.uint32),
            "ref_tri": np.asarray(self.ref_tri, dtype=np.uint32),
            "ref_verts": np.asarray(self.ref_verts, dtype=np.float32).reshape(-1, 3, 3),
        }
