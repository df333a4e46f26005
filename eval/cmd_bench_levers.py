"""``trbvh bench-levers``: A/B of the traversal's lever switches in one process.

``traverse.OPTS`` holds the switches (loop structure, persistent lanes, any-hit child
order, quantised nodes, ray sorting...). Each variant is a comma-separated list of
``key=value`` overrides (an empty string: the defaults). For every ray set, Mitsuba's
queries and every variant run ``--repeat`` times in turn, the best of each kept (with
``--fresh`` the median, as in ``bench-trace``), so all
variants see the same machine state; ratios are to Mitsuba's time in the same run (the
faster of its two ``coherent`` flags, as in ``bench-trace``).
``--clock cpu`` times the process's CPU time over its thread count (``cmd_bench_trace.CLOCKS``,
the same clock as ``bench-trace --clock cpu``): steadier when other jobs share the machine
(it counts every thread, Embree's included; until 5349b70 it was the sum, twice these ms
on two threads). ``--clock kernels`` sums the
execution times of the kernels a query launched (``dr.kernel_history``; Mitsuba's kernel
includes its Embree calls): the traversal alone, without the Python, launch and read-back
gaps between kernels that wall time adds. Every variant's hits are checked
against the first variant's (``diff`` = rays whose t or occlusion differ).
``--fresh``: every timed run traces a new draw of the ray set, of the same kind and
count (``rays.ray_sets``), never traced before: what a renderer sees from one frame to
the next, where the same rays every run let every recording replay; the median run is
reported.
"""

from __future__ import annotations

import argparse

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-levers", help="A/B of traversal lever switches (traverse.OPTS)")
    p.add_argument("scene", help="a built-in scene name, a scene .xml or a folder holding one")
    p.add_argument("variants", nargs="*", default=[""], help="key=value[,key=value] each")
    p.add_argument("--sets", default="primary,diffuse,random", help="comma-separated ray sets")
    p.add_argument("--rays", type=int, default=1_000_000, help="rays per set")
    p.add_argument(
        "--repeat", type=int, default=3, help="timed runs each, best kept (--fresh: median)"
    )
    p.add_argument("--clock", choices=("wall", "cpu", "kernels"), default="wall")
    p.add_argument("--fresh", action="store_true", help="a new draw of the rays every run")
    p.set_defaults(func=run)


def parse_variant(variant: str, opts: dict) -> dict:
    """``opts`` with the ``key=value[,key=value]`` overrides of ``variant``; a key that is
    not one of ``opts`` is an error."""
    out = dict(opts)
    for kv in filter(None, variant.split(",")):
        key, sep, val = kv.partition("=")
        if not sep or key not in opts:
            raise ValueError(f"bad lever {kv!r}: use key=value with key in {sorted(opts)}")
        out[key] = val
    return out


def lever_accel(scene):
    """Our accel on ``scene`` as bench-levers times it (and profile-query profiles it):
    the default builder and width, with the 8-bit nodes too, so the 'quantised' switch
    has something to read. Returns (the scene's triangles, the accel)."""
    from trbvh.drjit_kernels.wide import collapse
    from trbvh.plugin.accel import DEFAULT_WIDTH, TrbvhAccel, default_builder
    from trbvh.plugin.triangles import scene_triangles

    st = scene_triangles(scene)
    wb = collapse(default_builder()(st.positions, st.indices), DEFAULT_WIDTH, quantised=True)
    return st, TrbvhAccel(scene, bvh=wb, triangles=st, width=DEFAULT_WIDTH)


def query_fns(scene, acc, ray) -> tuple[dict, dict]:
    """The queries the lever tools time on ``ray``, each returning what to evaluate: ours
    {"c": closest hit t, "a": any hit} and Mitsuba's {("c" | "a", coherent flag): ...} at
    both of its ``coherent`` flags (its time is the faster one's, as in bench-trace's
    anchor, ``cmd_bench_trace.mitsuba_anchor``)."""
    import mitsuba as mi

    from .cmd_bench_trace import COHERENT_FLAGS

    on = mi.Bool(True)
    ours = {
        "c": lambda: acc.ray_intersect_preliminary(ray, on).t,
        "a": lambda: acc.ray_test(ray, on),
    }
    theirs = {}
    for f in COHERENT_FLAGS["best"]:
        theirs["c", f] = lambda f=f: scene.ray_intersect_preliminary(ray, mi.Bool(f), on).t
        theirs["a", f] = lambda f=f: scene.ray_test(ray, mi.Bool(f), on)
    return ours, theirs


def _bench_set(scene, acc, draws: list, variants: dict, repeat: int, clock) -> dict:
    """Time of Mitsuba's and of every variant's queries on the rays of ``draws`` (one
    array: the same rays every run, the best run; more: the first for the warm-up, then
    a new one every run, the median run: ``cmd_bench_trace.pick_run``), and each
    variant's disagreements with the first one on the first draw: {(who, 'c'|'a'): s,
    ('diff', v): n}. ``clock``: a timer (seconds), or None to sum
    the query's kernel times."""
    import drjit as dr
    from trbvh.drjit_kernels import traverse

    from .cmd_bench_trace import (
        COHERENT_FLAGS,
        kernel_seconds,
        pick_run,
        time_kernels,
        time_query,
    )
    from .rays import _mi_ray

    rays = [_mi_ray(r) for r in draws]
    dr.eval(rays)
    fns = [query_fns(scene, acc, ray) for ray in rays]

    def timed(fn) -> float:
        if clock is not None:  # bench-trace's timer, on the same clock
            return time_query(fn, clock)
        return kernel_seconds(time_kernels(fn)[1])

    out, ref = {}, None
    for v, opts in variants.items():  # warm-up, and the agreement check
        traverse.OPTS.update(opts)
        got = [np.asarray(q()) for q in fns[0][0].values()]
        ref = ref or got
        out["diff", v] = sum(int(np.sum(a != b)) for a, b in zip(got, ref, strict=True))
    times = {}
    for i in range(max(1, repeat)):
        ours, theirs = fns[(i + 1) % len(rays)]
        for k, fn in theirs.items():
            times.setdefault(("mi", *k), []).append(timed(fn))
        for v, opts in variants.items():
            traverse.OPTS.update(opts)
            for k, fn in ours.items():
                times.setdefault((v, k), []).append(timed(fn))
    out |= {key: pick_run(t, len(rays) > 1, best=min) for key, t in times.items()}
    for k in fns[0][0]:
        out["mi", k] = min(out.pop(("mi", k, f)) for f in COHERENT_FLAGS["best"])
    return out


def run(args: argparse.Namespace) -> int:
    import drjit as dr
    from trbvh.drjit_kernels import traverse

    from . import machine
    from .cmd_bench_trace import CLOCKS, load_scenes
    from .rays import ray_set_draws

    variants = {v: parse_variant(v, traverse.OPTS) for v in args.variants or [""]}
    ((name, scene),) = load_scenes([args.scene])
    st, acc = lever_accel(scene)
    draws = ray_set_draws(scene, st.positions, st.indices, args.rays,
                          1 + args.repeat if args.fresh else 1)  # fmt: skip
    clock = CLOCKS.get(args.clock)  # None: the kernels' own times
    history = dr.flag(dr.JitFlag.KernelHistory)
    if args.clock == "kernels":
        dr.set_flag(dr.JitFlag.KernelHistory, True)
    print("| scene | rays | variant | closest ratio | ms | any-hit ratio | ms | diff |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    try:
        with traverse.opts_restored():
            for s in [x.strip() for x in args.sets.split(",") if x.strip()]:
                b = _bench_set(scene, acc, [d[s] for d in draws], variants, args.repeat, clock)
                for v in variants:
                    print(
                        f"| {name} | {s} {len(draws[0][s]):,} | {v or 'defaults'} "
                        f"| {b['mi', 'c'] / b[v, 'c']:.2f} | {1e3 * b[v, 'c']:.1f} "
                        f"| {b['mi', 'a'] / b[v, 'a']:.2f} | {1e3 * b[v, 'a']:.1f} "
                        f"| {b['diff', v]} |"
                    )
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, history)
    fresh = "; a new draw of rays every run, median run" if args.fresh else ""
    print(f"\nclock: {args.clock}{fresh}; ratio = Mitsuba's time / ours (same run); threads: "
          f"{dr.thread_count()}; {machine.describe()}")  # fmt: skip
    return 0
