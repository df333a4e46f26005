"""Wide (4- or 8-ary) BVH: an SAH-driven collapse of the binary ``layout.Bvh``.

Built once per BVH at build time **in numpy** (one vectorised step per tree level; the
collapse is O(nodes) and takes well under a second for 1.6M triangles, against seconds
for the TRBVH build itself), then uploaded as Dr.Jit arrays for ``traverse``.

Why wide: the traversal is bound by gathers and by loop trips of 16-lane packets. One
wide node fetch tests ``W`` child boxes, so a ray needs about ``log2(W)`` times fewer
loop iterations and packets diverge less.

Collapse (Wald et al. 2008 / Embree style, greedy SAH): a wide node starts with the two
children of a binary node and repeatedly replaces its internal child of *largest surface
area* by that child's two children until it has ``W`` children or only leaves. Under the
SAH the expected number of visits of a child is proportional to its area, so opening the
largest one removes the most expected (binary) node visits per slot spent.

Layout (``N`` wide nodes, breadth first, root = node 0; ``W`` even):
  ``node_box``   UInt64, ``3*W`` per node: the child boxes as six planes
                 ``[lo.x, lo.y, lo.z, hi.x, hi.y, hi.z]``, each plane ``W`` float32 (one per
                 child slot), two floats packed per UInt64. One 64-bit gather fetches two
                 floats: on this CPU a gather costs about one load per lane, whatever the
                 width, so 64-bit gathers halve the cost of a node fetch.
  ``node_child`` UInt32, ``W`` per node: a child reference per slot: an internal node
                 index; or a leaf ``LEAF_BIT | (count-1) << COUNT_SHIFT | first`` (its
                 reference range, so no leaf table is read in the loop); or ``EMPTY``.
  ``tri``        UInt64, ``5`` per reference: v0, v1, v2 (xyz, float32) and 4 bytes of
                 padding, packed in pairs: five gathers per triangle instead of nine.
  ``ref_tri``    UInt32 per reference: the original triangle index (as in ``Bvh``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import numpy as np

from .backend import scatter_group
from .layout import LEAF_BIT, Bvh, scene_extent
from .work_tree import area_scale_for

EMPTY = 0xFFFFFFFF  # an unused child slot
COUNT_SHIFT = 27  # leaf refs: 4 bits of (count - 1) above 27 bits of first reference
MAX_LEAF = 16
MAX_REFS = (1 << COUNT_SHIFT) - 1


def quantisable(width: int) -> bool:
    """Whether ``width``-wide nodes have 8-bit records (``quantise_dr``): their planes'
    bytes fill whole 32-bit words of four slots, which the traversal's box test reads."""
    return width % 4 == 0


def q_words(width: int) -> int:
    """UInt64 words of one 8-bit record of a ``width``-wide node (``quantise_dr``): a
    2-word header and ``6 * width / 8`` words of planes."""
    return 2 + 6 * width // 8


@dataclass
class WideBvh:
    """A ``width``-ary BVH in the layout of this module's docstring."""

    width: int
    node_box: Any
    node_child: Any
    tri: Any
    ref_tri: Any
    num_triangles: int
    stack_bound: int  # most stack entries any traversal can hold (see ``collapse``)
    node_q: Any = None  # UInt64, quantised node records (see ``quantise``), or None
    child64: Any = None  # UInt64: node_child packed in pairs (half the gathers)
    bounds_lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bounds_hi: tuple[float, float, float] = (0.0, 0.0, 0.0)
    report: dict = field(default_factory=dict)
    # Node 0's words as width-1 arrays (``top_words``): (8-bit record, float planes,
    # child references), read by a root visit (``traverse._root_visit``).
    root: tuple = ((), (), ())
    # The root's inner children's words (``top_words``), read by a depth-1 visit
    # (``traverse._level1_visit``): ((index, (record, planes, references)), ...).
    level1: tuple = ()

    @property
    def num_nodes(self) -> int:
        return len(self.node_child) // self.width

    @property
    def num_refs(self) -> int:
        return len(self.ref_tri)

    def boxes_numpy(self) -> np.ndarray:
        """Child boxes as (N, W, 6) float32 ``[lo xyz, hi xyz]`` (tests, statistics)."""
        b = np.asarray(self.node_box, dtype=np.uint64).view(np.float32)
        return b.reshape(-1, 6, self.width).transpose(0, 2, 1)


def _area(boxes: np.ndarray, scale: np.float32) -> np.ndarray:
    """Half the surface area of float32 boxes, extents multiplied by ``scale`` (a power of
    two, ``work_tree.area_scale_for``): exact, so the greedy choices are those of the
    unscaled areas, which overflow (all inf, ties) for scenes of ~1e19 and beyond."""
    e = np.maximum(boxes[..., 3:] - boxes[..., :3], 0) * scale
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def collapse(bvh: Bvh, width: int = 4, quantised: bool = False) -> WideBvh:
    """The ``width``-ary BVH of binary ``bvh`` (greedy largest-area collapse, see above)."""
    if width < 2 or width % 2 or width > 16:
        raise ValueError(f"width must be an even number in 2..16, got {width}")
    if quantised and not quantisable(width):
        raise ValueError(f"8-bit nodes need a width that is a multiple of 4, got {width}")
    a = bvh.to_numpy()
    nb, nc = a["node_bounds"], a["node_child"]  # (I, 2, 6), (I, 2)
    lfirst, lcount = a["leaf_first"].astype(np.int64), a["leaf_count"].astype(np.int64)
    if bvh.num_refs > MAX_REFS:
        raise ValueError(f"{bvh.num_refs} references exceed the wide layout's {MAX_REFS}")
    if len(lcount) and lcount.max() > MAX_LEAF:
        raise ValueError(f"a leaf has {lcount.max()} references; the wide layout allows {MAX_LEAF}")
    levels_ref, levels_box = [], []
    scale = np.float32(area_scale_for(scene_extent(bvh.bounds_lo, bvh.bounds_hi)))
    if bvh.root & LEAF_BIT:  # tiny input: one wide node holding the single leaf
        refs = np.full((1, width), EMPTY, np.uint32)
        boxes = np.empty((1, width, 6), np.float32)
        boxes[..., :3], boxes[..., 3:] = np.inf, -np.inf
        refs[0, 0] = bvh.root
        boxes[0, 0] = np.r_[bvh.bounds_lo, bvh.bounds_hi]
        levels_ref.append(refs)
        levels_box.append(boxes)
    else:
        frontier = np.array([bvh.root], np.int64)
        while len(frontier):
            f = len(frontier)
            rows = np.arange(f)
            refs = np.full((f, width), EMPTY, np.uint32)
            boxes = np.empty((f, width, 6), np.float32)
            boxes[..., :3], boxes[..., 3:] = np.inf, -np.inf
            refs[:, :2], boxes[:, :2] = nc[frontier], nb[frontier]
            for s in range(2, width):
                internal = (refs & LEAF_BIT) == 0  # EMPTY has the bit set
                score = np.where(internal, _area(boxes, scale), -1.0)
                j = np.argmax(score, 1)
                ok = score[rows, j] >= 0
                r, jo = rows[ok], j[ok]
                node = refs[r, jo].astype(np.int64)
                refs[r, jo], boxes[r, jo] = nc[node, 0], nb[node, 0]
                refs[r, s], boxes[r, s] = nc[node, 1], nb[node, 1]
            levels_ref.append(refs)
            levels_box.append(boxes)
            internal = (refs & LEAF_BIT) == 0
            frontier = refs[internal].astype(np.int64)
    # Number breadth first and rewrite references; track the stack bound per level.
    out_child, offset = [], 0
    depth_push = np.zeros(1, np.int64)  # entries pushed on the way to each node of the level
    stack_bound = 0
    for refs in levels_ref:
        f = len(refs)
        internal = (refs & LEAF_BIT) == 0
        leaf = ((refs & LEAF_BIT) != 0) & (refs != EMPTY)
        child = np.full(refs.shape, EMPTY, np.uint32)
        child[internal] = offset + f + np.arange(int(internal.sum()))
        lid = (refs[leaf] & (LEAF_BIT - 1)).astype(np.int64)
        child[leaf] = (LEAF_BIT | ((lcount[lid] - 1) << COUNT_SHIFT) | lfirst[lid]).astype(
            np.uint32
        )
        out_child.append(child)
        pushes = depth_push + np.maximum((refs != EMPTY).sum(1) - 1, 0)
        stack_bound = max(stack_bound, int(pushes.max()))
        depth_push = np.repeat(pushes, internal.sum(1))  # row-major = numbering order
        offset += f
    child = np.concatenate(out_child).reshape(-1)
    boxes = np.concatenate(levels_box)  # (N, W, 6)
    planes = np.ascontiguousarray(boxes.transpose(0, 2, 1))  # (N, 6, W)
    verts = np.zeros((bvh.num_refs, 10), np.float32)
    verts[:, :9] = a["ref_verts"].reshape(-1, 9)
    UInt32 = dr.uint32_array_t(type(bvh.node_bounds))
    UInt64 = dr.uint64_array_t(type(bvh.node_bounds))
    q = quantise_dr(boxes, child.reshape(-1, width) != EMPTY, UInt64) if quantised else None
    root, level1 = top_words(q, planes.reshape(len(planes), -1).view(np.uint64), child, width,
                             UInt64)  # fmt: skip
    return WideBvh(
        root=root,
        level1=level1,
        node_q=q,
        # A copy: made on a view of node_child's buffer (and so, presumably, sharing its
        # memory), a frozen replay rebound node_child to it (test_replays_keep_their_own_tree).
        child64=UInt64(child.view(np.uint64).copy()),
        width=width,
        node_box=UInt64(planes.reshape(-1).view(np.uint64)),
        node_child=UInt32(child),
        tri=UInt64(verts.reshape(-1).view(np.uint64)),
        ref_tri=UInt32(a["ref_tri"]),
        num_triangles=bvh.num_triangles,
        stack_bound=stack_bound,
        bounds_lo=tuple(bvh.bounds_lo),
        bounds_hi=tuple(bvh.bounds_hi),
        report={"depth": len(levels_ref), "nodes": len(child) // width},
    )


def top_words(q: Any, box: np.ndarray, child: np.ndarray, width: int, UInt64: type) -> tuple:
    """(``WideBvh.root``, ``WideBvh.level1``) of a tree: the words of node 0, then
    (index, words) of each inner child of the root, a node's words being its 8-bit
    record (``q_words`` words of ``q``, none without 8-bit nodes), its float planes (row
    of ``box``, ``3 W`` words a node) and its child references (of ``child``, ``W`` a
    node), each word its own width-1 array; the 8-bit records of all of them read back
    in one gather.

    Why (``traverse._root_visit``): a loop reads a width-1 array with one broadcast load
    where a node read is a 16-lane gather per word, and Dr.Jit's own broadcast of a
    gather at a literal address does not happen inside a ``dr.freeze`` recording, where
    every evaluated query runs. Read here once per tree, the words are a recording's
    inputs like the tree's arrays, and values, not literals (``dr.opaque``): one kernel
    and one recording serve every tree. The depth-1 visit (``traverse._level1_visit``)
    picks among its nodes' words by selects: right after the root, the lanes of a
    packet sit at one of at most ``W`` nodes."""
    UInt32 = dr.uint32_array_t(UInt64)
    nodes = [0] + [int(c) for c in child[:width] if c != EMPTY and not c & LEAF_BIT]
    qw = np.zeros((len(nodes), 0), np.uint64)
    if q is not None:
        n = q_words(width)
        idx = (np.array(nodes, np.uint32)[:, None] * n + np.arange(n, dtype=np.uint32)).ravel()
        qw = np.asarray(dr.gather(UInt64, q, UInt32(idx))).reshape(len(nodes), n)

    def words(k: int, node: int) -> tuple:
        return (
            tuple(dr.opaque(UInt64, int(v)) for v in qw[k]),
            tuple(dr.opaque(UInt64, int(v)) for v in box[node]),
            tuple(dr.opaque(UInt32, int(v)) for v in child[node * width : (node + 1) * width]),
        )

    level1 = tuple((dr.opaque(UInt32, c), words(k, c)) for k, c in enumerate(nodes) if k)
    return words(0, 0), level1


def top_words_as(words: tuple, UInt64: type) -> tuple:
    """``top_words``'s (record, planes, references) of one node as ``UInt64`` (and its
    UInt32) arrays: a Mitsuba variant's, or a loop's."""
    UInt32 = dr.uint32_array_t(UInt64)
    return tuple(tuple(map(t, g)) for t, g in zip((UInt64, UInt64, UInt32), words, strict=True))


def quantise_dr(boxes: np.ndarray, valid: np.ndarray, UInt64: type) -> Any:
    """8-bit conservative child boxes (Ylitie et al. 2017 style), as UInt64 words per node:

    ``[ox|oy] [oz|ex,ey,ez]`` then the six planes ``lo.x lo.y lo.z hi.x hi.y hi.z`` of
    ``W`` bytes each, packed into ``6W/8`` words. A child plane is ``o + q * 2^(e-127)``
    evaluated in float32 exactly as the traversal does; ``q`` is rounded down for ``lo``
    and up for ``hi`` and then corrected until that float32 value lies outside the true
    box, so a dequantised box always contains its child (never culls a hit).

    Dr.Jit kernels: ~10 ms where the numpy version (now the tests' reference,
    ``tests/oracles.py::quantise``) took ~0.5 s on a 1M-triangle scene. Exponents come
    from float64 bits (exact ``floor``/``ceil`` of ``log2``, where numpy's rounded
    ``log2`` may be one off next to a power of two)."""
    n, w, _ = boxes.shape
    F32, F64 = dr.float32_array_t(UInt64), dr.float64_array_t(UInt64)
    U32, I32 = dr.uint32_array_t(UInt64), dr.int32_array_t(UInt64)
    # Read through gathers: an array made from numpy keeps numpy's pointer, and a
    # contiguous load from it records that pointer's alignment in the kernel, so the
    # kernel's hash (and the kernel cache) would depend on where numpy put the data.
    flat = F32(np.ascontiguousarray(boxes, dtype=np.float32).reshape(-1))
    flags = U32(np.ascontiguousarray(valid, dtype=np.uint32).reshape(-1))
    node = dr.arange(U32, n)
    ok_slot = [dr.gather(U32, flags, node * w + j) != 0 for j in range(w)]
    col = lambda j, c: F64(dr.gather(F32, flat, node * (6 * w) + (6 * j + c)))  # noqa: E731
    lo = [[col(j, k) for k in range(3)] for j in range(w)]
    hi = [[col(j, 3 + k) for k in range(3)] for j in range(w)]
    words = [dr.zeros(UInt64, n) for _ in range(6 * w // 8)]
    head, bexp, bad = [], U32(0), dr.zeros(dr.mask_t(F32), n)
    for k in range(3):
        o = dr.full(F64, np.inf, n)
        top = dr.full(F64, -np.inf, n)
        for j in range(w):
            o = dr.select(ok_slot[j], dr.minimum(o, lo[j][k]), o)
            top = dr.select(ok_slot[j], dr.maximum(top, hi[j][k]), top)
        ext = dr.maximum(top - o, 0.0)
        e = _log2_ceil(dr.maximum(ext / 254.0, 1e-38), I32, UInt64)
        e_ulp = _log2_floor(dr.maximum(dr.maximum(dr.abs(o), dr.abs(top)), 1e-38), I32, UInt64) - 23
        e = dr.clip(dr.maximum(e, e_ulp), -126, 127)
        sc = dr.reinterpret_array(F64, UInt64(e + 1023) << 52)  # 2^e, exact
        o32 = F32(o)
        down = _next_down32(o32, U32, F32)
        o32 = dr.select(F64(o32) > o, down, o32)
        s32 = F32(sc)
        for j in range(w):
            ql = dr.floor((lo[j][k] - F64(o32)) / sc)
            qh = dr.ceil((hi[j][k] - F64(o32)) / sc)
            for _ in range(3):
                ql = dr.select(F64(o32 + F32(ql) * s32) > lo[j][k], ql - 1, ql)
                qh = dr.select(F64(o32 + F32(qh) * s32) < hi[j][k], qh + 1, qh)
            fits = (ql >= 0) & (qh <= 255)
            fits &= (F64(o32 + F32(ql) * s32) <= lo[j][k]) & (F64(o32 + F32(qh) * s32) >= hi[j][k])
            bad |= ok_slot[j] & ~fits
            ql = dr.select(ok_slot[j], ql, 255.0)
            qh = dr.select(ok_slot[j], qh, 0.0)
            for p, q in ((k, ql), (3 + k, qh)):
                b = p * w + j  # byte b of the planes: plane p, slot j
                words[b // 8] |= UInt64(U32(dr.clip(q, 0, 255))) << (8 * (b % 8))
        head.append(dr.reinterpret_array(U32, o32))
        bexp = bexp | (U32(e + 127) << (8 * k))
    rec = [UInt64(head[0]) | (UInt64(head[1]) << 32), UInt64(head[2]) | (UInt64(bexp) << 32)]
    rec += words
    out = dr.empty(UInt64, n * len(rec))
    writes = [(out, x, node * len(rec) + i) for i, x in enumerate(rec)]
    scatter_group(writes, node != 0xFFFFFFFF, label="trbvh_quantise")  # per-lane mask
    dr.eval(out, bad)  # the records and the check in one kernel
    if dr.any(bad):
        raise ValueError("quantisation failed to bound a child box (degenerate coordinates?)")
    return out


def _log2_floor(x, I32: type, UInt64: type):
    """floor(log2(x)) of positive normal float64 ``x``, from its exponent bits."""
    return I32((dr.reinterpret_array(UInt64, x) >> 52) & 0x7FF) - 1023


def _log2_ceil(x, I32: type, UInt64: type):
    """ceil(log2(x)) of positive normal float64 ``x``: the floor, + 1 unless a power of 2."""
    frac = dr.reinterpret_array(UInt64, x) & ((1 << 52) - 1)
    return _log2_floor(x, I32, UInt64) + dr.select(frac != 0, 1, 0)


def _next_down32(x, U32: type, F32: type):
    """The float32 just below finite ``x`` (np.nextafter(x, -inf))."""
    bits = dr.reinterpret_array(U32, x)
    step = dr.select(x > 0, bits - 1, bits + 1)  # negative: one ulp larger in magnitude
    return dr.select(x == 0, dr.reinterpret_array(F32, U32(0x80000001)),
                     dr.reinterpret_array(F32, step))  # fmt: skip
