"""``trbvh bench-trace``: traversal throughput, ours vs Mitsuba's default accel (Embree).

For every scene and each ray set of ``trbvh.eval.rays`` (primary, one diffuse bounce,
random rays from outside), the same rays go through

* closest hit: our ``TrbvhAccel.ray_intersect_preliminary`` vs ``scene.ray_intersect_preliminary``
* any hit: our ``TrbvhAccel.ray_test`` vs ``scene.ray_test``

in the same process, alternating ours and theirs ``--repeat`` times and keeping each
one's best (the machine is shared: ratios are what count, absolute Mrays/s are noisy).
Mitsuba's queries run with both values of their ``coherent`` flag and the faster is the
anchor (``--coherent best``, ``mitsuba_anchor``): its path tracer traces camera rays
with ``coherent=True``, under which Embree's closest hits on them run 1.4-2.8x faster.
``--fresh``: every timed run traces a new draw of each set (``rays.ray_sets``), which
no query has seen, as a renderer's next frame would be, instead of the same rays again
(whose recorded loops, ``traverse._wide_query``, then all replay); each query's rate is
then the median of its runs, not the best: a frame's typical cost, with whatever it
records or compiles, which a best run would hide.
Both calls return Mitsuba types (``PreliminaryIntersection3f`` / ``Bool``), so per-call
overheads of the adapter are part of our time, as they would be in an integrator.

Statistics (from separate counting runs of the plain loop): per closest-hit ray the mean
node fetches (``nodes``), child boxes tested (``boxes``, whatever the node width),
triangle tests and loop trips, SIMD efficiency = mean loop iterations per ray / mean
iterations per 16-lane packet (1.0 when all rays of a packet need the same number of
trips), and which loops the closest-hit and any-hit queries took (``traverse.query_loop``:
plain, "packets of k" rays per lane or persistent lanes);
per any-hit ray the mean node fetches and triangle tests.

A second table (wide BVHs) bounds what any traversal that fetches node data per lane
could reach at these counts: the 64-bit gathers per ray times the cost of one lane gather
from a cache-resident table, measured in the same run (``gather_ns``, ``add_bounds``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .scenes import builtin_scenes, corpus_paths

PACKET = 16  # lanes per LLVM vector on this machine (AVX-512); the CUDA warp is 32

_BVH_CACHE: dict = {}  # scene key -> built BVH, so repeated benchmarks build once


def _loops(bvh, ray) -> str:
    """Which loops evaluated closest-hit and any-hit queries on ``bvh`` take
    (``traverse.query_loop``): "closest / any"; an any-hit query that the shared-occluder
    path's cost model turns down shows the loop it traces with instead."""
    import mitsuba as mi
    from trbvh.drjit_kernels import occluders, traverse

    out = []
    rays = (bvh, ray.o, ray.d, mi.Float(0.0), ray.maxt)
    for any_hit in (False, True):
        loop, k = traverse.sampled_loop(*rays, any_hit)
        if loop == "occluders" and traverse.OPTS["occluders"] == "auto":
            if not occluders.takes_passes(*rays, k):
                loop, k = traverse.sampled_loop(*rays, any_hit, occluders=False)
        out.append({"packets": f"packets of {k}", "occluders": "shared occluders"}.get(loop, loop))
    return " / ".join(out)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-trace", help="traversal Mrays/s vs Mitsuba (Markdown table)")
    p.add_argument(
        "scenes",
        nargs="*",
        help="built-in scene names (cornell-box, terrain-spheres), scene .xml files or folders "
        "(default: the built-in scenes)",
    )
    p.add_argument("--rays", type=int, default=1_000_000, help="rays per set (default 1M)")
    p.add_argument(
        "--repeat", type=int, default=3, help="timed runs each, best kept (--fresh: median; >= 1)"
    )
    p.add_argument("--fresh", action="store_true", help="a new draw of the rays every timed run")
    p.add_argument("--sets", default="primary,diffuse,random", help="comma-separated ray sets")
    p.add_argument(
        "--width",
        type=int,
        default=None,
        help="BVH width traced: 0 = binary TRBVH, 4 or 8 = its wide collapse "
        "(default: the adapter's, trbvh.plugin.accel.DEFAULT_WIDTH)",
    )
    p.add_argument(
        "--split",
        choices=("off", "on", "auto"),
        default="off",
        help="triangle pre-splitting of our build (BuildConfig.split; default off, the "
        "builder's default; Mitsuba's Embree build uses spatial splits)",
    )
    p.add_argument(
        "--coherent",
        choices=tuple(COHERENT_FLAGS),
        default="best",
        help="Mitsuba's coherent flag: best (default: both timed, the faster one is the "
        "anchor; Mitsuba's path tracer passes True for camera rays), off, on",
    )
    p.add_argument(
        "--clock",
        choices=tuple(CLOCKS),
        default="wall",
        help="what a run is timed by: wall (default, what a user waits) or cpu (the "
        "process's CPU time over its thread count: a virtual machine's stolen time, "
        "when the host runs someone else on its cores, is left out)",
    )
    p.add_argument("--json", action="store_true", help="print JSON rows instead of Markdown")
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        help="also write the ratios as a bar chart (PNG) with the 0.5x target and 1.0x stretch",
    )
    p.set_defaults(func=run)


def load_scenes(paths: list[str]) -> list[tuple[str, object]]:
    """(name, mi.Scene) of the built-in scenes or of the given scene files/folders."""
    import mitsuba as mi
    import trbvh.plugin  # noqa: F401  (variant)

    builtin = builtin_scenes()
    if not paths:
        return [(k, mi.load_dict(d)) for k, d in builtin.items()]
    out = []
    files = []
    for p in paths:  # a built-in scene's name, or files/folders for corpus_paths
        if p in builtin:
            out.append((p, mi.load_dict(builtin[p])))
        else:
            files.append(p)
    for p in corpus_paths(files):
        if p.endswith(".xml"):
            out.append((Path(p).parent.name, mi.load_file(p)))
        else:  # a mesh file
            ext = Path(p).suffix[1:].lower()
            out.append(
                (Path(p).stem, mi.load_dict({"type": "scene", "m": {"type": ext, "filename": p}}))
            )
    return out


def cached_bvh(key: str, triangles, width: int = 0, split: str = "off"):
    """The BVH of ``key`` built once per process: binary (``width`` 0) or its ``width``-ary
    collapse (``trbvh.drjit_kernels.wide``); ``split``: the build's triangle pre-splitting
    (``BuildConfig.split``: off, on, auto)."""
    if (key, 0, split) not in _BVH_CACHE:
        from trbvh.drjit_kernels.build import BuildConfig
        from trbvh.plugin.accel import default_builder

        config = None if split == "off" else BuildConfig(split=split)
        _BVH_CACHE[key, 0, split] = default_builder(config)(triangles.positions, triangles.indices)
    if (key, width, split) not in _BVH_CACHE:
        from trbvh.drjit_kernels.wide import collapse, quantisable

        q = traverse_opts()["quantised"] != "0" and quantisable(width)
        _BVH_CACHE[key, width, split] = collapse(_BVH_CACHE[key, 0, split], width, quantised=q)
    return _BVH_CACHE[key, width, split]


def traverse_opts() -> dict:
    """The traversal's lever switches (``trbvh.drjit_kernels.traverse.OPTS``)."""
    from trbvh.drjit_kernels import traverse

    return traverse.OPTS


def _sync():
    import drjit as dr

    dr.sync_thread()


def _cpu_clock() -> float:
    """Seconds of CPU time of this process per Dr.Jit thread: a query that keeps every
    thread busy reads as its wall time, less whatever the host stole from the cores
    (Linux's steal-time accounting keeps it out of a task's CPU time)."""
    import drjit as dr

    return time.process_time() / max(1, dr.thread_count())


CLOCKS = {"wall": time.perf_counter, "cpu": _cpu_clock}


def time_query(fn, clock=time.perf_counter) -> float:
    """Seconds on ``clock`` of ``fn()`` evaluated, between two syncs (the bench commands
    share it)."""
    import drjit as dr

    _sync()
    t0 = clock()
    out = fn()
    dr.eval(out)
    _sync()
    return clock() - t0


def time_kernels(fn, clock=time.perf_counter) -> tuple[float, list[dict]]:
    """``time_query`` of ``fn`` and the kernels it launched (``dr.kernel_history``, which
    the caller switches on): bench-levers' kernel clock and profile-query's launch list."""
    import drjit as dr

    _sync()
    dr.kernel_history()  # drop what earlier launches left
    seconds = time_query(fn, clock)
    return seconds, dr.kernel_history()


def kernel_seconds(history: list[dict]) -> float:
    """The summed execution time of ``history``'s launches (kernel history gives ms)."""
    return 1e-3 * sum(k.get("execution_time", 0.0) for k in history)


def simd_efficiency(iters: np.ndarray, packet: int = PACKET) -> float:
    """Mean iterations per ray / mean iterations per ``packet``-lane packet."""
    n = len(iters)
    pad = (-n) % packet
    it = np.concatenate([iters, np.zeros(pad, iters.dtype)]).reshape(-1, packet)
    per_packet = it.max(1).mean()
    return float(iters.mean() / per_packet) if per_packet > 0 else 1.0


def pick_run(values: list, fresh: bool, best=max) -> float:
    """A query's figure from its timed runs (rates, or times with ``best=min``): the best
    on the same rays (the machine is shared; the best run is the least disturbed), the
    median on fresh draws (each run is a new frame, and its recordings are part of what
    it costs). Both benchmarks' rule."""
    return float(np.median(values)) if fresh else best(values)


COHERENT_FLAGS = {"best": (False, True), "off": (False,), "on": (True,)}


def mitsuba_anchor(row: dict, query: str, flags: tuple) -> None:
    """Mitsuba's rate for ``query`` ("c" or "a") in ``row``: the faster of its timed
    ``coherent`` flags (``mrays_mi_{query}_coh{0,1}``), and which flag that was. Mitsuba's
    path tracer traces its camera rays with ``coherent=True`` (Embree's coherent packet
    mode: 1.4-2.8x faster closest hits on camera rays here, slower on incoherent ones)
    and every later bounce with ``False``; the anchor takes whichever Embree runs faster
    on these rays."""
    timed = {f: row[f"mrays_mi_{query}_coh{int(f)}"] for f in flags}
    flag = max(timed, key=timed.get)
    row[f"mrays_mi_{query}"], row[f"mi_{query}_coherent"] = timed[flag], flag


def bench_set(scene, accel, draws: list, repeat: int, coherent: str = "best",
              clock: str = "wall") -> dict:  # fmt: skip
    """One ray set through both accels: Mrays/s and statistics (see the module docstring).
    ``draws``: arrays of the set's rays, one (the same rays every run) or more (the
    first for the warm-up and the statistics, then a new one every timed run);
    ``coherent``: Mitsuba's ``coherent`` flag, "off", "on" or "best" (both timed, the
    faster kept: ``mitsuba_anchor``); ``clock``: a key of ``CLOCKS``."""
    import drjit as dr
    import mitsuba as mi
    from trbvh.drjit_kernels import traverse

    from .rays import _mi_ray

    counts = [len(r) for r in draws]
    draws = [_mi_ray(r) for r in draws]
    dr.eval(draws)
    ray = draws[0]
    active = mi.Bool(True)

    def ours_c():
        pi = accel.ray_intersect_preliminary(ray, active)
        return pi.t, pi.prim_index, pi.shape_index, pi.prim_uv

    def theirs_c(coherent: bool = False):
        pi = scene.ray_intersect_preliminary(ray, mi.Bool(coherent), active)
        return pi.t, pi.prim_index, pi.shape_index, pi.prim_uv

    def ours_a():
        return accel.ray_test(ray, active)

    def theirs_a(coherent: bool = False):
        return scene.ray_test(ray, mi.Bool(coherent), active)

    rates = {}  # each query's rates of the timed runs, Mrays/s
    flags = COHERENT_FLAGS[coherent]
    fns = {"ours_c": ours_c, "ours_a": ours_a}
    for f in flags:
        fns[f"mi_c_coh{int(f)}"] = lambda f=f: theirs_c(f)
        fns[f"mi_a_coh{int(f)}"] = lambda f=f: theirs_a(f)
    for f in fns.values():  # warm-up: kernel compilation / cache load
        dr.eval(f())
    for i in range(max(1, repeat)):
        j = (i + 1) % len(draws)
        ray = draws[j]  # the queries read it
        for k, f in fns.items():
            rates.setdefault(k, []).append(counts[j] / time_query(f, CLOCKS[clock]) / 1e6)
    best = {k: pick_run(r, len(draws) > 1) for k, r in rates.items()}
    ray = draws[0]  # the statistics' rays
    n = counts[0]
    row = {"rays": n, "clock": clock} | {f"mrays_{k}": r for k, r in best.items()}
    mitsuba_anchor(row, "c", flags)
    mitsuba_anchor(row, "a", flags)
    row["ratio_c"] = row["mrays_ours_c"] / row["mrays_mi_c"]
    row["ratio_a"] = row["mrays_ours_a"] / row["mrays_mi_a"]
    # Agreement of the closest-hit t with Embree (a sanity check, not a test).
    t_o = np.asarray(ours_c()[0])
    t_m = np.asarray(theirs_c()[0])
    row["hit_agree"] = float(np.mean(np.isfinite(t_o) == np.isfinite(t_m)))
    if accel.bvh is not None:
        row["loop"] = _loops(accel.bvh, ray)
        h = traverse.intersect(
            accel.bvh, ray.o, ray.d, mi.Float(0.0), ray.maxt, counters=True, active=active
        )
        nodes, tris, iters = (np.asarray(x) for x in (h.nodes, h.tris, h.iters))
        if traverse.sorts_rays(accel.bvh):  # packets are formed in the sorted order
            iters = iters[np.asarray(traverse.ray_order(accel.bvh, ray.o, ray.d))]
        _, any_nodes, any_tris = traverse.occluded(
            accel.bvh, ray.o, ray.d, mi.Float(0.0), ray.maxt, counters=True, active=active
        )
        row |= {
            "any_nodes": float(np.asarray(any_nodes).mean()),
            "any_tris": float(np.asarray(any_tris).mean()),
            "nodes": float(nodes.mean()),
            "boxes": float(np.asarray(h.boxes).mean()),
            "tris": float(tris.mean()),
            "iters": float(iters.mean()),
            "simd_eff": simd_efficiency(iters),
        }
    return row


def bench_scenes(scenes, n_rays: int, repeat: int, sets: list[str], width: int = 0, log=None,
                 fresh: bool = False, split: str = "off", coherent: str = "best",
                 clock: str = "wall"):  # fmt: skip
    """Rows of the table for ``scenes`` = [(name, mi.Scene)]; ``fresh``: a new draw of
    the rays every timed run, ``coherent``: Mitsuba's flag, ``clock``: the timer
    (``bench_set``); ``split``: the build's pre-splitting."""
    from trbvh.plugin.accel import TrbvhAccel
    from trbvh.plugin.triangles import scene_triangles

    from .rays import ray_set_draws

    rows = []
    for name, scene in scenes:
        st = scene_triangles(scene)
        bvh = cached_bvh(name, st, width, split) if st.num_triangles else None
        accel = TrbvhAccel(scene, bvh=bvh, triangles=st, width=width)
        draws = ray_set_draws(scene, st.positions, st.indices, n_rays, 1 + repeat if fresh else 1)
        for s in sets:
            row = {"scene": name, "set": s, "triangles": st.num_triangles}
            row |= bench_set(scene, accel, [d[s] for d in draws], repeat, coherent, clock)
            rows.append(row)
            if log:
                log(row)
    return rows


def gather_ns(repeat: int = 3) -> float:
    """Wall time per lane of one 64-bit ``dr.gather`` from a cache-resident table (24 KB),
    with the thread count of the run: a dependent chain of 20 node fetches of 12 gathers
    each over 1M lanes, best of ``repeat``. The cheapest a gather gets on this machine, so
    the bound of ``add_bounds`` is optimistic."""
    import drjit as dr
    import drjit.llvm as m

    nodes, lanes, steps = 256, 1 << 20, 20
    rng = np.random.default_rng(0)
    table = m.UInt64(rng.integers(0, 2**60, 12 * nodes, dtype=np.uint64))
    start = m.UInt32(rng.integers(0, nodes, lanes).astype(np.uint32))
    dr.eval(table, start)
    best = np.inf
    for _ in range(max(1, repeat)):
        idx, acc = start, dr.zeros(m.UInt64, lanes)
        for _ in range(steps):
            for q in range(12):
                acc += dr.gather(m.UInt64, table, 12 * idx + q)
            idx = m.UInt32((acc >> 7) % nodes)  # the next fetch depends on this one
        _sync()
        t0 = time.perf_counter()
        dr.eval(acc)
        _sync()
        best = min(best, time.perf_counter() - t0)
    return 1e9 * best / (lanes * steps * 12)


def visit_words(width: int, loop: str) -> int:
    """64-bit words a node visit of ``loop`` (a loop name of ``_loops``) reads: 8-bit
    nodes where the loop reads them and the width has them (``traverse.reads_8bit``,
    ``wide.q_words``), else ``3 * width`` words of float planes (each axis's near and far
    planes); all loops ``width / 2`` words of child references. The plain loop's root and
    depth-1 visits read theirs from width-1 arrays (``wide.top_words``), no gather; they
    count as gathers here, so on its rows the bound is, if anything, low."""
    from trbvh.drjit_kernels import traverse, wide

    q = traverse.reads_8bit(loop == "persistent") and wide.quantisable(width)
    return (wide.q_words(width) if q else 3 * width) + width // 2


def add_bounds(rows: list[dict], ns: float, width: int) -> None:
    """Add to each row the Mrays/s that the per-lane gathers alone would allow (``ns``
    per lane gather, no arithmetic, no stack): a node visit reads ``visit_words`` 64-bit
    words (8-bit nodes or float planes; the counts are the plain loop's, on the nodes it
    reads under the same switch), a triangle test 5 words. Where this bound is below half of
    Mitsuba's rays/s, the 0.5x target is out of reach for a traversal that fetches node
    data per lane, at these node and triangle counts."""
    per_tri = 5
    for r in rows:
        if "nodes" not in r:
            continue
        loops = r.get("loop", "plain / plain").split(" / ")
        per_c, per_a = (visit_words(width, loop) for loop in loops)
        g_c = r["nodes"] * per_c + r["tris"] * per_tri
        g_a = r["any_nodes"] * per_a + r["any_tris"] * per_tri
        b_c, b_a = 1e3 / (g_c * ns), 1e3 / max(g_a * ns, 1e-9)
        r |= {"gather_ns": ns, "gathers_c": g_c, "gathers_a": g_a, "bound_c": b_c,
              "bound_a": b_a, "bound_ratio_c": b_c / r["mrays_mi_c"],
              "bound_ratio_a": b_a / r["mrays_mi_a"]}  # fmt: skip


def bound_table(rows: list[dict]) -> str:
    """The gather bound of ``add_bounds`` as a Markdown table."""
    bounds = [r for r in rows if "bound_c" in r]
    if not bounds:
        return ""
    ns = bounds[0]["gather_ns"]
    head = (
        "| scene | rays | closest: gathers/ray | gather-bound Mrays/s | bound / Mitsuba "
        "| any hit: gathers/ray | gather-bound Mrays/s | bound / Mitsuba |"
    )
    lines = [head, "|---|---|" + "---:|" * 6]
    for b in bounds:
        lines.append(
            f"| {b['scene']} | {b['set']} | {b['gathers_c']:.0f} | {b['bound_c']:.1f} "
            f"| {b['bound_ratio_c']:.2f} | {b['gathers_a']:.0f} | {b['bound_a']:.1f} "
            f"| {b['bound_ratio_a']:.2f} |"
        )
    low = sum(b["bound_ratio_c"] < 0.5 for b in bounds) + sum(
        b["bound_ratio_a"] < 0.5 for b in bounds
    )
    lines.append(
        f"\n{ns:.3f} ns per lane gather (cache-resident, measured in this run); bound / "
        f"Mitsuba below 0.5 on {low} of {2 * len(bounds)} rows: there the 0.5x target is "
        "out of reach for per-lane node fetches at these node and triangle counts"
    )
    return "\n".join(lines)


def _flags(row: dict) -> str:
    """The ``coherent`` flags of Mitsuba's anchors in ``row`` (``mitsuba_anchor``)."""
    return " / ".join("on" if row.get(f"mi_{q}_coherent") else "off" for q in "ca")


def table(rows: list[dict]) -> str:
    head = (
        "| scene | rays | closest ours Mrays/s | Mitsuba | ratio | any-hit ours | Mitsuba "
        "| ratio | Mitsuba coherent (closest / any) | nodes/ray | boxes/ray | tris/ray "
        "| iters/ray | SIMD eff. | loop (closest / any) | any-hit nodes/ray | any-hit tris/ray |"
    )
    lines = [head, "|---|---|" + "---:|" * 6 + "---|" + "---:|" * 5 + "---|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['set']} {r['rays'] / 1e6:.2f}M | {r['mrays_ours_c']:.2f} "
            f"| {r['mrays_mi_c']:.2f} | {r['ratio_c']:.2f} | {r['mrays_ours_a']:.2f} "
            f"| {r['mrays_mi_a']:.2f} | {r['ratio_a']:.2f} | {_flags(r)} | {r.get('nodes', 0):.1f} "
            f"| {r.get('boxes', 0):.1f} "
            f"| {r.get('tris', 0):.1f} | {r.get('iters', 0):.1f} | {r.get('simd_eff', 0):.2f} "
            f"| {r.get('loop', 'plain')} "
            f"| {r.get('any_nodes', 0):.1f} | {r.get('any_tris', 0):.1f} |"
        )
    if rows:
        rc = np.exp(np.mean([np.log(r["ratio_c"]) for r in rows]))
        ra = np.exp(np.mean([np.log(r["ratio_a"]) for r in rows]))
        lines.append(f"\ngeometric mean ratio: closest {rc:.2f}, any-hit {ra:.2f}")
    return "\n".join(lines)


def write_plot(rows: list[dict], path: Path, title: str) -> None:
    """``report.plot_ratios`` of ``rows`` to ``path`` (its folder made if missing)."""
    from .report import plot_ratios

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(plot_ratios(rows, title))


def run(args: argparse.Namespace) -> int:
    import drjit as dr

    from . import machine

    if args.rays < 1:
        raise ValueError("--rays must be >= 1")
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    bad = set(sets) - {"primary", "diffuse", "random"}
    if bad:
        raise ValueError(f"unknown ray sets {sorted(bad)}: choose primary, diffuse, random")
    from trbvh.plugin.accel import DEFAULT_WIDTH

    width = DEFAULT_WIDTH if args.width is None else args.width
    if width not in (0, 2, 4, 8, 16):
        raise ValueError(f"--width must be 0 (binary), 2, 4, 8 or 16, got {width}")
    rows = bench_scenes(load_scenes(args.scenes), args.rays, args.repeat, sets, width=width,
                        fresh=args.fresh, split=args.split, coherent=args.coherent,
                        clock=args.clock)  # fmt: skip
    if width:
        add_bounds(rows, gather_ns(args.repeat), width)
    if args.plot is not None:
        write_plot(rows, args.plot, f"bench-trace, {args.clock} clock; {machine.describe()}")
    if args.json:
        print(json.dumps(rows))
    else:
        print(table(rows))
        fresh = "; a new draw of rays every timed run, median run" if args.fresh else ""
        print(f"threads: {dr.thread_count()}, rays per set: {args.rays:,}, width: {width}, "
              f"split: {args.split}, Mitsuba coherent: {args.coherent}, clock: {args.clock}"
              f"{fresh}; {machine.describe()}")  # fmt: skip
        if width:
            print()
            print(bound_table(rows))
    return 0
