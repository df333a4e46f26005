"""Structural checks of a :class:`~trbvh.drjit_kernels.layout.Bvh` (numpy, vectorised).

``validate_bvh`` is an independent checker: it shares no code with the builder and reads
only the flat layout, so a builder bug cannot hide itself. It raises
:class:`BvhInvalidError` on the *first* problem, with the offending index and values.

Everything is whole-array numpy (no Python loop over nodes), so ~2M references check in
seconds. Tree-ness is proven without a traversal: every non-root node must have exactly
one parent, and pointer jumping (O(log depth) vectorised rounds) must lead every node to
the root, which rules out cycles (a cycle never reaches the root) even for chain-shaped
trees whose depth would make a level-by-level BFS slow.

Node ids used inside this module: internal node ``k`` is ``k``, leaf ``j`` is ``I + j``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .layout import LEAF_BIT, Bvh, flush_denormals


class BvhInvalidError(ValueError):
    """The BVH breaks the layout contract; the message names the first problem found."""


def _fail(msg: str) -> None:
    raise BvhInvalidError(msg)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _as_mesh(positions: Any, indices: Any) -> tuple[np.ndarray, np.ndarray]:
    """Accept numpy or Dr.Jit, flat or (n, 3); coordinates as the builder stores them
    (``layout.flush_denormals``)."""
    p = flush_denormals(np.asarray(positions, dtype=np.float32).reshape(-1, 3))
    i = np.asarray(indices).astype(np.int64).reshape(-1, 3)
    return p, i


# --------------------------------------------------------------------------- topology


def _decode_children(nc: np.ndarray, n_int: int, n_leaf: int) -> np.ndarray:
    """Child references (I, 2) -> global node ids, after range checks."""
    is_leaf = (nc & LEAF_BIT) != 0
    idx = (nc & ~np.uint32(LEAF_BIT)).astype(np.int64)
    bad = np.where(is_leaf, idx >= n_leaf, idx >= n_int)
    if bad.any():
        k = _first(bad.ravel())
        node, slot = divmod(k, 2)
        kind = "leaf" if is_leaf.ravel()[k] else "internal node"
        limit = n_leaf if is_leaf.ravel()[k] else n_int
        _fail(f"node {node} slot {slot}: child {kind} {idx.ravel()[k]} out of range (have {limit})")
    return np.where(is_leaf, idx + n_int, idx)


def _decode_root(root: int, n_int: int, n_leaf: int) -> int:
    root = int(root)
    if root & LEAF_BIT:
        j = root & ~LEAF_BIT
        if j >= n_leaf:
            _fail(f"root is leaf {j} but there are only {n_leaf} leaves")
        if n_int != 0:
            _fail(f"root is a leaf but there are {n_int} internal nodes (unreachable)")
        return n_int + j
    if root != 0:
        _fail(f"root must be internal node 0 (nodes are numbered root first), got {root}")
    if n_int == 0:
        _fail("root is internal node 0 but there are no internal nodes")
    return 0


def _parents(child: np.ndarray, root: int, n_total: int) -> np.ndarray:
    """Parent (global id) of every node; root is its own parent. Checks single-parent."""
    flat = child.ravel()
    refs = np.bincount(flat, minlength=n_total)
    if refs[root] != 0:
        k = _first(flat == root)
        _fail(f"the root is referenced as a child by node {k // 2} slot {k % 2} (cycle)")
    expect = np.ones(n_total, dtype=np.int64)
    expect[root] = 0
    bad = refs != expect
    if bad.any():
        g = _first(bad)
        slots = np.flatnonzero(flat == g)[:4]
        by = ", ".join(f"node {s // 2} slot {s % 2}" for s in slots)
        _fail(f"{_name(g, len(child))} has {refs[g]} parents (expected 1){': ' + by if by else ''}")
    parent = np.empty(n_total, dtype=np.int64)
    parent[flat] = np.repeat(np.arange(len(child)), 2)
    parent[root] = root
    return parent


def _name(g: int, n_int: int) -> str:
    return f"internal node {g}" if g < n_int else f"leaf {g - n_int}"


def _depths(parent: np.ndarray, root: int, n_int: int) -> np.ndarray:
    """Edges from the root for every node, by pointer jumping; fails on cycles."""
    anc = parent.copy()
    depth = (np.arange(len(parent)) != root).astype(np.int64)
    # 2^rounds >= number of nodes bounds any root path, so leftovers are cycles.
    for _ in range(max(1, int(len(parent)).bit_length() + 1)):
        if (anc == root).all():
            break
        depth = depth + np.where(anc == root, 0, depth[anc])
        anc = anc[anc]
    if (anc != root).any():
        _fail(f"{_name(_first(anc != root), n_int)} is on a cycle not reachable from the root")
    return depth


def _topology(nb: dict[str, np.ndarray], root: int) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(child ids (I,2), depths, root id, I) with all tree-shape checks done."""
    n_int, n_leaf = len(nb["node_child"]), len(nb["leaf_first"])
    root_id = _decode_root(root, n_int, n_leaf)
    child = _decode_children(nb["node_child"], n_int, n_leaf)
    parent = _parents(child, root_id, n_int + n_leaf)
    return child, _depths(parent, root_id, n_int), root_id, n_int


def bvh_depth(bvh: Bvh) -> int:
    """Edges on the longest root-to-leaf path (a single-leaf root has depth 0).

    Raises :class:`BvhInvalidError` if the nodes do not form a tree.
    """
    nb = bvh.to_numpy()
    _, depth, _, _ = _topology(nb, bvh.root)
    return int(depth.max()) if len(depth) else 0


# --------------------------------------------------------------------------- checks


def _check_sizes(nb: dict[str, np.ndarray]) -> None:
    n_int = len(nb["node_child"])
    if len(nb["node_bounds"]) != n_int:
        _fail(f"node_bounds has {len(nb['node_bounds'])} nodes, node_child has {n_int}")
    if len(nb["leaf_first"]) != len(nb["leaf_count"]):
        _fail(
            f"leaf_first has {len(nb['leaf_first'])} entries, "
            f"leaf_count has {len(nb['leaf_count'])}"
        )
    if len(nb["ref_verts"]) != len(nb["ref_tri"]):
        _fail(f"ref_verts has {len(nb['ref_verts'])} triangles, ref_tri {len(nb['ref_tri'])}")
    if len(nb["leaf_first"]) == 0:
        _fail("the BVH has no leaves")


def _check_leaf_ranges(nb: dict[str, np.ndarray]) -> np.ndarray:
    """Leaves must partition [0, R); returns the leaf of every reference."""
    first = nb["leaf_first"].astype(np.int64)
    count = nb["leaf_count"].astype(np.int64)
    n_ref = len(nb["ref_tri"])
    if (count == 0).any():
        _fail(f"leaf {_first(count == 0)} is empty")
    end = first + count
    if (end > n_ref).any():
        j = _first(end > n_ref)
        _fail(f"leaf {j} range [{first[j]}, {end[j]}) exceeds the {n_ref} references")
    cover = np.zeros(n_ref + 1, dtype=np.int64)
    np.add.at(cover, first, 1)
    np.add.at(cover, end, -1)
    cover = np.cumsum(cover)[:n_ref]
    if (cover != 1).any():
        r = _first(cover != 1)
        _fail(f"reference {r} lies in {cover[r]} leaves (leaf ranges must partition refs)")
    order = np.argsort(first, kind="stable")
    return np.repeat(order, count[order])


def _check_refs(
    nb: dict[str, np.ndarray], pos: np.ndarray, idx: np.ndarray, n_tri: int, split: bool
) -> None:
    tri = nb["ref_tri"].astype(np.int64)
    if (tri >= n_tri).any():
        r = _first(tri >= n_tri)
        _fail(f"reference {r} names triangle {tri[r]} but there are {n_tri}")
    uses = np.bincount(tri, minlength=n_tri)
    if (uses == 0).any():
        _fail(f"triangle {_first(uses == 0)} is not referenced by any leaf")
    if not split and (uses != 1).any():
        t = _first(uses != 1)
        _fail(f"triangle {t} is referenced {uses[t]} times without splitting")
    if len(idx) < n_tri:
        _fail(f"num_triangles is {n_tri} but indices hold only {len(idx)} triangles")
    bad_vertex = ((idx[:n_tri] >= len(pos)) | (idx[:n_tri] < 0)).any(1)
    if bad_vertex.any():
        _fail(f"triangle {_first(bad_vertex)} indexes a missing vertex")
    want = pos[idx[tri]]
    got = nb["ref_verts"]
    same = (got == want) | (np.isnan(got) & np.isnan(want))
    if not same.all():
        r = _first(~same.reshape(len(tri), -1).all(1))
        _fail(
            f"ref_verts of reference {r} (triangle {tri[r]}) are {got[r].tolist()}, "
            f"positions[indices] give {want[r].tolist()}"
        )


def _slot_boxes(nb: dict[str, np.ndarray]) -> np.ndarray:
    return nb["node_bounds"].astype(np.float64).reshape(-1, 6)


def _contains(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """Row-wise: box ``outer`` (lo, hi) contains box ``inner``."""
    return ((outer[:, :3] <= inner[:, :3]) & (inner[:, 3:] <= outer[:, 3:])).all(1)


def _check_boxes(nb: dict[str, np.ndarray], child: np.ndarray, n_int: int) -> None:
    box = _slot_boxes(nb)
    ok = (box[:, :3] <= box[:, 3:]).all(1)  # also rejects NaN
    if not ok.all():
        k = _first(~ok)
        _fail(f"node {k // 2} slot {k % 2}: invalid box {box[k].tolist()} (lo > hi or NaN)")
    slot_int = np.flatnonzero(child.ravel() < n_int)
    sub = child.ravel()[slot_int]
    for c in range(2):
        inner = box[2 * sub + c]
        bad = ~_contains(box[slot_int], inner)
        if bad.any():
            k = slot_int[_first(bad)]
            g = child.ravel()[k]
            _fail(
                f"node {k // 2} slot {k % 2}: box {box[k].tolist()} does not contain "
                f"child {c} box {box[2 * g + c].tolist()} of internal node {g}"
            )


def _leaf_boxes(
    nb: dict[str, np.ndarray], child: np.ndarray, n_int: int, root_box: np.ndarray
) -> np.ndarray:
    """The box each leaf is tested against: the one its parent stores (or the root's)."""
    n_leaf = len(nb["leaf_first"])
    out = np.empty((n_leaf, 6))
    if n_int == 0:
        out[0] = root_box
        return out
    flat = child.ravel()
    slots = np.flatnonzero(flat >= n_int)
    out[flat[slots] - n_int] = _slot_boxes(nb)[slots]
    return out


def _check_leaf_contents(
    nb: dict[str, np.ndarray], leaf_box: np.ndarray, ref_leaf: np.ndarray, split: bool
) -> None:
    v = nb["ref_verts"].astype(np.float64)
    # Explicit pairwise min/max: a strided .min(axis=1) is several times slower here.
    lo = np.minimum(np.minimum(v[:, 0], v[:, 1]), v[:, 2])
    hi = np.maximum(np.maximum(v[:, 0], v[:, 1]), v[:, 2])
    tbox = np.concatenate([lo, hi], axis=1)
    lbox = leaf_box[ref_leaf]
    if split:
        # A clipped reference is a non-empty part of its triangle inside the leaf box,
        # so the leaf box must at least touch the triangle's box.
        ok = ((lbox[:, :3] <= tbox[:, 3:]) & (tbox[:, :3] <= lbox[:, 3:])).all(1)
        what = "does not overlap"
    else:
        ok = _contains(lbox, tbox)
        what = "does not contain"
    if not ok.all():
        r = _first(~ok)
        _fail(
            f"leaf {ref_leaf[r]} box {lbox[r].tolist()} {what} reference {r} "
            f"(triangle {nb['ref_tri'][r]}) with box {tbox[r].tolist()}"
        )


def _root_box(bvh: Bvh, nb: dict[str, np.ndarray], root_is_leaf: bool) -> np.ndarray:
    scene = np.array([*bvh.bounds_lo, *bvh.bounds_hi], dtype=np.float64)
    if root_is_leaf:
        return scene
    b = _slot_boxes(nb)[:2]
    union = np.concatenate([b[:, :3].min(0), b[:, 3:].max(0)])
    if not _contains(scene[None], union[None])[0]:
        _fail(f"scene bounds {scene.tolist()} do not contain the root's boxes {union.tolist()}")
    return union


def validate_bvh(
    bvh: Bvh,
    positions: Any,
    indices: Any,
    num_triangles: int | None = None,
    split: bool = False,
) -> None:
    """Raise :class:`BvhInvalidError` unless ``bvh`` is a valid BVH of the mesh.

    Checks, in order: array sizes; the root; child references in range; every node has
    exactly one parent and reaches the root (a tree, no cycles, nothing unreachable);
    leaf ranges partition the references; reference ids are valid and every triangle in
    ``[0, num_triangles)`` is referenced (exactly once unless ``split``); ``ref_verts``
    equals ``positions[indices[ref_tri]]``; stored boxes are valid and each one contains
    the two boxes stored in the child node; the scene bounds contain the root's boxes;
    each leaf's box contains its triangles (``split=False``) or overlaps them
    (``split=True``, where a reference is only the clipped part of its triangle).
    """
    pos, idx = _as_mesh(positions, indices)
    n_tri = len(idx) if num_triangles is None else int(num_triangles)
    if bvh.num_triangles != n_tri:
        _fail(f"bvh.num_triangles is {bvh.num_triangles}, expected {n_tri}")
    nb = bvh.to_numpy()
    _check_sizes(nb)
    child, _, root_id, n_int = _topology(nb, bvh.root)
    ref_leaf = _check_leaf_ranges(nb)
    _check_refs(nb, pos, idx, n_tri, split)
    _check_boxes(nb, child, n_int)
    root_box = _root_box(bvh, nb, n_int == 0)
    _check_leaf_contents(nb, _leaf_boxes(nb, child, n_int, root_box), ref_leaf, split)
