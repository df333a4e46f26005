"""Plain numpy/Python reference implementations that the Dr.Jit kernels are tested against.

Written for clarity, not speed (per-node Python loops where the algorithm is per node),
and sharing no code with the kernels, so an agreement is evidence, not tautology.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from functools import cache
from typing import Any

import numpy as np
import trbvh.drjit_kernels  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from trbvh.drjit_kernels.layout import LEAF_BIT, Bvh

# --------------------------------------------------------------------------- radix tree


def _clz(x: int, bits: int) -> int:
    return bits - x.bit_length()


def _delta(codes: list[int], i: int, j: int) -> int:
    """Common-prefix length of keys i and j; equal codes are told apart by the index."""
    if j < 0 or j >= len(codes):
        return -1
    x = codes[i] ^ codes[j]
    return 64 + _clz(i ^ j, 32) if x == 0 else _clz(x, 64)


def _node_range_end(codes: list[int], i: int) -> tuple[int, int]:
    """(direction d, other end j) of internal node i (Karras 2012, Fig. 4 lines 3-13)."""
    d = 1 if _delta(codes, i, i + 1) - _delta(codes, i, i - 1) > 0 else -1
    delta_min = _delta(codes, i, i - d)
    l_max = 2
    while _delta(codes, i, i + l_max * d) > delta_min:
        l_max *= 2
    length, t = 0, l_max // 2
    while t >= 1:
        if _delta(codes, i, i + (length + t) * d) > delta_min:
            length += t
        t //= 2
    return d, i + length * d


def _split(codes: list[int], i: int, d: int, j: int) -> int:
    """gamma: the last key of the left half (Karras 2012, Fig. 4 lines 14-20)."""
    length = abs(j - i)
    delta_node = _delta(codes, i, j)
    s, div = 0, 2
    while True:
        t = -(-length // div)  # ceil
        if _delta(codes, i, i + (s + t) * d) > delta_node:
            s += t
        if t == 1:
            break
        div *= 2
    return i + s * d + min(d, 0)


def karras_reference(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Karras 2012 radix tree over sorted codes, one Python iteration per internal node.

    Unified index space: internal nodes ``0..n-2`` (root 0), leaf ``j`` is ``(n-1)+j``.
    Returns (left, right) uint32 arrays of length n-1 (empty for n <= 1).
    """
    c = [int(x) for x in np.asarray(codes, dtype=np.uint64)]
    n = len(c)
    left = np.zeros(max(n - 1, 0), dtype=np.uint32)
    right = np.zeros(max(n - 1, 0), dtype=np.uint32)
    for i in range(n - 1):
        d, j = _node_range_end(c, i)
        gamma = _split(c, i, d, j)
        left[i] = gamma + (n - 1 if min(i, j) == gamma else 0)
        right[i] = gamma + 1 + (n - 1 if max(i, j) == gamma + 1 else 0)
    return left, right


def radix_tree_ranges(left: np.ndarray, right: np.ndarray) -> dict[int, tuple[int, int, int]]:
    """Walk the tree from the root: internal node -> (first key, last key, split gamma).

    Raises AssertionError unless it is a binary tree whose leaves are 0..n-1 in order,
    each reached once, every internal node reached once.
    """
    n = len(left) + 1
    seen_int, seen_leaf = np.zeros(n - 1, bool), np.zeros(n, bool)
    out: dict[int, tuple[int, int, int]] = {}

    def walk(node: int) -> tuple[int, int]:
        if node >= n - 1:
            j = node - (n - 1)
            assert 0 <= j < n and not seen_leaf[j], f"leaf {j} out of range or reached twice"
            seen_leaf[j] = True
            return j, j
        assert not seen_int[node], f"internal node {node} reached twice"
        seen_int[node] = True
        a, b = walk(int(left[node]))
        c, e = walk(int(right[node]))
        assert b + 1 == c, f"node {node}: children ranges [{a},{b}] [{c},{e}] not adjacent"
        out[node] = (a, e, b)
        return a, e

    walk(0)  # internal node 0 is the root; for n == 1 the code 0 is leaf 0 itself
    assert seen_int.all() and seen_leaf.all(), "some nodes are unreachable from the root"
    return out


def top_down_splits(codes: np.ndarray) -> set[tuple[int, int, int]]:
    """(first, last, gamma) of every internal node of the radix tree, built top down.

    Independent of Karras's search: the split of a key range is where the adjacent
    common prefix is smallest (unique, because the index tie-break makes keys distinct).
    """
    c = [int(x) for x in np.asarray(codes, dtype=np.uint64)]
    adj = [_delta(c, k, k + 1) for k in range(len(c) - 1)]
    out: set[tuple[int, int, int]] = set()
    stack = [(0, len(c) - 1)] if len(c) > 1 else []
    while stack:
        a, b = stack.pop()
        g = min(range(a, b), key=lambda k: adj[k])
        out.add((a, b, g))
        stack += [r for r in ((a, g), (g + 1, b)) if r[0] < r[1]]
    return out


# --------------------------------------------------------------------------- morton


def _spread3(q: np.ndarray) -> np.ndarray:
    """Bit k of q moves to bit 3k (20 bits in, 60 bits out)."""
    out = np.zeros(q.shape, dtype=np.uint64)
    for k in range(20):
        out |= ((q >> np.uint64(k)) & np.uint64(1)) << np.uint64(3 * k)
    return out


def morton_reference(centroids: np.ndarray, lo: Any, hi: Any) -> np.ndarray:
    """60-bit Morton codes: 20 bits per axis, x at bit 3k+2, y at 3k+1, z at 3k.

    q = floor((c - lo) / (hi - lo) * 2^20) clamped to [0, 2^20 - 1]; an axis with
    hi == lo quantises to 0.
    """
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    lo = np.asarray(lo, dtype=np.float64).reshape(3)
    hi = np.asarray(hi, dtype=np.float64).reshape(3)
    ext = hi - lo
    safe = np.where(ext > 0, ext, 1.0)
    with np.errstate(invalid="ignore"):
        f = np.floor((c - lo) / safe * float(1 << 20))
    f = np.where(ext > 0, np.nan_to_num(f, nan=0.0), 0.0)
    q = np.clip(f, 0, (1 << 20) - 1).astype(np.uint64)
    return (
        (_spread3(q[:, 0]) << np.uint64(2))
        | (_spread3(q[:, 1]) << np.uint64(1))
        | _spread3(q[:, 2])
    )


# --------------------------------------------------------------------------- treelets


def enumerate_topologies(leaves: tuple[int, ...]) -> Iterator[Any]:
    """Every unordered binary tree over ``leaves`` as nested 2-tuples ((2n-3)!! of them).

    Unordered splits: the first leaf always goes left, so each split appears once.
    """
    if len(leaves) == 1:
        yield leaves[0]
        return
    first, rest = leaves[0], leaves[1:]
    for mask in range(1 << len(rest)):
        if mask == (1 << len(rest)) - 1:
            continue  # right side must not be empty
        left = (first,) + tuple(x for b, x in enumerate(rest) if mask >> b & 1)
        right = tuple(x for b, x in enumerate(rest) if not mask >> b & 1)
        for lt in enumerate_topologies(left):
            for rt in enumerate_topologies(right):
                yield (lt, rt)


def double_factorial(k: int) -> int:
    return math.prod(range(k, 0, -2)) if k > 0 else 1


def box_area(lo: np.ndarray, hi: np.ndarray) -> float:
    d = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    return float(2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0]))


class _Treelet:
    """Per-subset area and triangle count of one treelet's leaves."""

    def __init__(self, boxes: np.ndarray, leaf_count: np.ndarray) -> None:
        self.boxes = np.asarray(boxes, np.float64).reshape(-1, 6)
        self.count = np.asarray(leaf_count, np.int64)

    def area(self, members: tuple[int, ...]) -> float:
        b = self.boxes[list(members)]
        return box_area(b[:, :3].min(0), b[:, 3:].max(0))

    def node_cost(
        self, members: tuple[int, ...], split: float, ci: float, ct: float, max_leaf: int
    ) -> float:
        """Karras-Aila node cost: keep the split, or collapse into one leaf if small."""
        a = self.area(members)
        n = int(self.count[list(members)].sum())
        collapse = ct * a * n if n <= max_leaf else math.inf
        return min(ci * a + split, collapse)


def brute_force_treelet_cost(
    boxes: np.ndarray,
    leaf_cost: np.ndarray,
    leaf_count: np.ndarray,
    ci: float = 1.2,
    ct: float = 1.0,
    max_leaf: int = 8,
) -> float:
    """Minimum cost over all binary topologies of a treelet's n leaves (n >= 1).

    cost(leaf i) = leaf_cost[i]; cost(node S) = min(ci*A(S) + cost(L) + cost(R),
    ct*A(S)*N(S) if N(S) <= max_leaf else inf). The cost of a subtree depends only on its
    leaf set and its own topology, so the minimum over all topologies is memoised per
    leaf subset (same answer as :func:`brute_force_treelet_cost_enumerated`, faster).
    """
    t = _Treelet(boxes, leaf_count)
    lc = np.asarray(leaf_cost, np.float64)

    @cache
    def best(members: tuple[int, ...]) -> float:
        if len(members) == 1:
            return float(lc[members[0]])
        split = math.inf
        first, rest = members[0], members[1:]
        for mask in range((1 << len(rest)) - 1):
            left = (first,) + tuple(x for b, x in enumerate(rest) if mask >> b & 1)
            right = tuple(x for b, x in enumerate(rest) if not mask >> b & 1)
            split = min(split, best(left) + best(right))
        return t.node_cost(members, split, ci, ct, max_leaf)

    return best(tuple(range(len(lc))))


def brute_force_treelet_cost_enumerated(
    boxes: np.ndarray,
    leaf_cost: np.ndarray,
    leaf_count: np.ndarray,
    ci: float = 1.2,
    ct: float = 1.0,
    max_leaf: int = 8,
) -> float:
    """Same as :func:`brute_force_treelet_cost` by costing every topology explicitly."""
    t = _Treelet(boxes, leaf_count)
    lc = np.asarray(leaf_cost, np.float64)

    def cost(tree: Any) -> tuple[float, tuple[int, ...]]:
        if isinstance(tree, int):
            return float(lc[tree]), (tree,)
        (cl, ml), (cr, mr) = cost(tree[0]), cost(tree[1])
        members = tuple(sorted(ml + mr))
        return t.node_cost(members, cl + cr, ci, ct, max_leaf), members

    return min(cost(tr)[0] for tr in enumerate_topologies(tuple(range(len(lc)))))


# --------------------------------------------------------------------------- ray casting


def _mt_chunk(
    v0: np.ndarray, e1: np.ndarray, e2: np.ndarray, o: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Möller-Trumbore t for (rays, tris); NaN where the ray misses (float64)."""
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("rtk,tk->rt", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o[:, None, :] - v0[None]
        u = np.einsum("rtk,rtk->rt", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rk,rtk->rt", d, q) * inv
        t = np.einsum("rtk,tk->rt", q, e2) * inv
        # inf - inf where det == 0 gives NaN: those pairs are misses anyway.
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    return np.where(hit, t, np.nan)


def brute_force_closest_hit(
    positions: np.ndarray,
    indices: np.ndarray,
    o: np.ndarray,
    d: np.ndarray,
    tmin: Any = 0.0,
    tmax: Any = np.inf,
    chunk_elems: int = 1 << 22,
) -> tuple[np.ndarray, np.ndarray]:
    """Closest hit of every ray against every triangle, Möller-Trumbore in float64.

    A hit needs tmin <= t <= tmax (scalars or per ray), barycentrics inclusive of the
    edges; degenerate triangles (det == 0) are never hit. Returns (t, prim): t = inf and
    prim = -1 (int64) on a miss; ties go to the lower triangle index.
    """
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    tri = pos[np.asarray(indices, np.int64).reshape(-1, 3)]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    o = np.asarray(o, np.float64).reshape(-1, 3)
    d = np.asarray(d, np.float64).reshape(-1, 3)
    lo = np.broadcast_to(np.asarray(tmin, np.float64), len(o))
    hi = np.broadcast_to(np.asarray(tmax, np.float64), len(o))
    t_out = np.full(len(o), np.inf)
    p_out = np.full(len(o), -1, np.int64)
    step = max(1, chunk_elems // max(len(tri), 1))
    for a in range(0, len(o) if len(tri) else 0, step):
        b = min(a + step, len(o))
        t = _mt_chunk(v0, e1, e2, o[a:b], d[a:b])
        ok = (t >= lo[a:b, None]) & (t <= hi[a:b, None])
        t = np.where(ok, t, np.inf)
        best = np.argmin(t, axis=1)
        t_out[a:b] = t[np.arange(b - a), best]
        p_out[a:b] = np.where(np.isfinite(t_out[a:b]), best, -1)
    return t_out, p_out


# --------------------------------------------------------------------------- SAH / BVH


def _areas(boxes: np.ndarray) -> np.ndarray:
    d = np.maximum(boxes[..., 3:] - boxes[..., :3], 0.0)
    return 2.0 * (d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0])


def sah_cost_numpy(bvh: Bvh, ci: float = 1.2, ct: float = 1.0) -> float:
    """Numpy twin of ``trbvh.drjit_kernels.sah.sah_cost`` (same definition, float64)."""
    nb = bvh.to_numpy()
    count = nb["leaf_count"].astype(np.float64)
    if int(bvh.root) & LEAF_BIT:
        return ct * float(count[int(bvh.root) & ~LEAF_BIT])
    boxes = nb["node_bounds"].astype(np.float64)  # (I, 2, 6)
    child = nb["node_child"]
    is_leaf = (child & LEAF_BIT) != 0
    n = np.where(is_leaf, count[np.where(is_leaf, child & ~np.uint32(LEAF_BIT), 0)], 0.0)
    weight = np.where(is_leaf, ct * n, ci)
    root = boxes[int(bvh.root)]
    a_root = _areas(np.concatenate([root[:, :3].min(0), root[:, 3:].max(0)]))
    if a_root <= 0:
        return ci * len(child) + ct * float(n.sum())
    return ci + float((weight * _areas(boxes)).sum()) / float(a_root)


def _pair_level(level: np.ndarray, lbox: np.ndarray, next_id: int) -> tuple:
    """Pair adjacent entries of one level into new internal nodes (odd one carries up)."""
    m = len(level) // 2
    a, b = level[0 : 2 * m : 2], level[1 : 2 * m : 2]
    ba, bb = lbox[0 : 2 * m : 2], lbox[1 : 2 * m : 2]
    union = np.concatenate([np.minimum(ba[:, :3], bb[:, :3]), np.maximum(ba[:, 3:], bb[:, 3:])], 1)
    ids = np.arange(next_id, next_id + m, dtype=np.int64)
    nodes = (np.stack([a, b], 1), np.stack([ba, bb], 1))
    new_level, new_box = ids, union
    if len(level) % 2:
        new_level = np.append(ids, level[-1])
        new_box = np.concatenate([union, lbox[-1:]])
    return nodes, new_level, new_box


def reference_bvh(
    positions: np.ndarray, indices: np.ndarray, leaf_size: int = 4, backend: Any = None
) -> Bvh:
    """A simple valid BVH (Morton order, leaves of ``leaf_size``, bottom-up pairing).

    Fully vectorised so it also makes multi-million-reference BVHs for checker tests.
    Child references are temporary ids while pairing (leaves negative: -1-j); internal
    nodes are renumbered at the end so that the root (made last) is node 0.
    ``backend``: a Dr.Jit module (``drjit.llvm``/``drjit.cuda``) or None for numpy arrays.
    """
    pos = np.asarray(positions, np.float32).reshape(-1, 3)
    idx = np.asarray(indices, np.int64).reshape(-1, 3)
    tri = pos[idx]
    tb = np.concatenate([tri.min(1), tri.max(1)], 1).astype(np.float64)
    cen = tri.astype(np.float64).mean(1)
    order = np.argsort(morton_reference(cen, cen.min(0), cen.max(0)), kind="stable")
    first = np.arange(0, len(order), leaf_size)
    count = np.minimum(leaf_size, len(order) - first)
    rb = tb[order]
    lbox = np.concatenate(
        [np.minimum.reduceat(rb[:, :3], first), np.maximum.reduceat(rb[:, 3:], first)], 1
    )
    level = -1 - np.arange(len(first), dtype=np.int64)
    kids, boxes = [], []
    while len(level) > 1:
        (k, b), level, lbox = _pair_level(level, lbox, sum(len(x) for x in kids))
        kids.append(k)
        boxes.append(b)
    return _finish_bvh(kids, boxes, level[0], lbox[0], first, count, order, tri, backend)


def _finish_bvh(kids, boxes, root, root_box, first, count, order, tri, backend) -> Bvh:
    n_int = sum(len(x) for x in kids)
    child = np.concatenate(kids) if kids else np.zeros((0, 2), np.int64)
    nb = np.concatenate(boxes) if boxes else np.zeros((0, 2, 6))
    newid = n_int - 1 - np.arange(n_int)  # root was made last -> node 0
    perm = np.argsort(newid)
    child, nb = child[perm], nb[perm]
    ref = np.where(child < 0, (-1 - child) | LEAF_BIT, newid[np.maximum(child, 0)])
    root_ref = LEAF_BIT if n_int == 0 else 0
    arrays = {
        "node_bounds": nb.astype(np.float32).ravel(),
        "node_child": ref.astype(np.uint32).ravel(),
        "leaf_first": first.astype(np.uint32),
        "leaf_count": count.astype(np.uint32),
        "ref_tri": order.astype(np.uint32),
        "ref_verts": tri[order].astype(np.float32).ravel(),
    }
    return make_bvh(arrays, root_ref, len(order), root_box, backend)


def make_bvh(arrays: dict, root: int, num_triangles: int, bounds: Any, backend: Any = None) -> Bvh:
    """Wrap flat numpy arrays into a :class:`Bvh`, optionally as Dr.Jit arrays."""
    arrays = {k: np.ascontiguousarray(np.asarray(v).ravel()) for k, v in arrays.items()}
    if backend is not None:
        kind = {
            "node_child": "UInt32",
            "leaf_first": "UInt32",
            "leaf_count": "UInt32",
            "ref_tri": "UInt32",
        }
        arrays = {k: getattr(backend, kind.get(k, "Float"))(v) for k, v in arrays.items()}
    b = np.asarray(bounds, np.float64).ravel()
    return Bvh(
        **arrays,
        root=int(root),
        num_triangles=int(num_triangles),
        bounds_lo=tuple(map(float, b[:3])),
        bounds_hi=tuple(map(float, b[3:])),
    )


# --------------------------------------------------------------------------- quantised nodes


def _f32_sum(o: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``o + q*s`` as float32 computes it (``q*s`` is exact: q < 256, s a power of two)."""
    return (o.astype(np.float32) + (q.astype(np.float32) * s.astype(np.float32))).astype(np.float32)


def quantise(boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The 8-bit node records of ``wide.quantise_dr`` (its docstring has the layout), in
    float64 numpy: rounded outwards, then corrected until each plane's float32
    dequantisation lies outside the child box."""
    n, w, _ = boxes.shape
    lo, hi = boxes[..., :3].astype(np.float64), boxes[..., 3:].astype(np.float64)
    big = np.where(valid[..., None], 0.0, np.inf)
    o = np.min(lo + big, 1)  # (N, 3) node origin = min over valid children
    top = np.max(hi - big, 1)
    ext = np.maximum(top - o, 0)
    with np.errstate(divide="ignore"):
        e = np.ceil(np.log2(np.maximum(ext / 254.0, 1e-38)))
        # a step of at least one ulp of the node's largest coordinate, so one correction
        # step after rounding always suffices
        mag = np.maximum(np.abs(o), np.abs(top))
        e_ulp = np.floor(np.log2(np.maximum(mag, 1e-38))) - 23
    e = np.clip(np.maximum(e, e_ulp), -126, 127)
    s = np.exp2(e)
    o32 = o.astype(np.float32)
    o32 = np.where(o32.astype(np.float64) > o, np.nextafter(o32, -np.inf), o32)  # o32 <= o
    oo, ss = o32[:, None, :], s[:, None, :]
    ql = np.floor((lo - oo) / ss)
    qh = np.ceil((hi - oo) / ss)
    for _ in range(3):
        ql = np.where(_f32_sum(oo, ql, ss) > lo, ql - 1, ql)
        qh = np.where(_f32_sum(oo, qh, ss) < hi, qh + 1, qh)
    ql = np.where(valid[..., None], ql, 255)
    qh = np.where(valid[..., None], qh, 0)
    ok = ~valid[..., None] | ((ql >= 0) & (qh <= 255))
    ok &= ~valid[..., None] | ((_f32_sum(oo, ql, ss) <= lo) & (_f32_sum(oo, qh, ss) >= hi))
    if not ok.all():
        raise ValueError("quantisation failed to bound a child box (degenerate coordinates?)")
    out = np.zeros((n, 2 + 6 * w // 8), np.uint64)
    head = np.zeros((n, 4), np.uint32)
    head[:, :3] = o32.view(np.uint32)
    bexp = (e + 127).astype(np.uint32)
    head[:, 3] = bexp[:, 0] | (bexp[:, 1] << 8) | (bexp[:, 2] << 16)
    out[:, :2] = head.view(np.uint64)
    planes = np.concatenate([ql, qh], 2).transpose(0, 2, 1).astype(np.uint8)  # (N, 6, W)
    out[:, 2:] = np.ascontiguousarray(planes).reshape(n, -1).view(np.uint64)
    return out
