"""``trbvh bench-render``: time to image, our BVH against Embree, inside one path tracer.

``bench-trace`` times each query alone, on evaluated batches, where the batch-level loops
(packets, persistent lanes, shared occluders) apply. A renderer sees the queries inside
its integrator: Mitsuba's integrators run the path loop symbolically, one render kernel in
which every query is traced inline, so only the plain per-ray loop is available to us
there, and the shading between bounces is part of each frame. For every scene this
renders one frame

* with ``trbvh_path`` on our BVH (``accel='trbvh'``),
* with ``trbvh_path`` on Mitsuba's own queries (``accel='mitsuba'``: Embree), the same
  integrator and sampler, so the two differ only in their ray queries,
* and with Mitsuba's C++ ``path``, what a Mitsuba user renders with today,

each first at seed 0 (the "first frame": it compiles the render kernel unless Dr.Jit's
cache in ``~/.drjit`` already holds it), then ``--repeat`` times at new seeds, the best
kept (the machine is shared: ratios are what count). Ratios are their time / ours, as
in ``bench-trace`` (above 1: we are faster). The first frames of the two ``trbvh_path``
renders see the same samples, so their images agree up to float noise in the hit points
and ties between coplanar triangles (README, "Agreement with Mitsuba"): the share of
pixels within ``1e-3 * max(1, |theirs|)`` (``images.frac_within``, as in
``compare``) shows that both did the same work. Builds are
not timed here (``bench-build``). ``--variant k=v,...``: ``traverse.OPTS`` overrides,
each timed as one more row of ours, on the same scene and machine state.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-render", help="frame time: trbvh_path on our BVH vs on Embree")
    p.add_argument("scenes", nargs="*", default=["cornell-box"],
                   help="built-in scene names, scene .xml files or their folders")  # fmt: skip
    p.add_argument("--res", type=int, nargs=2, metavar=("W", "H"), default=(256, 256))
    p.add_argument("--spp", type=int, default=16, help="samples per pixel")
    p.add_argument("--repeat", type=int, default=3, help="timed frames each, best kept")
    p.add_argument("--variant", action="append", default=[], metavar="K=V[,K=V]",
                   help="traverse.OPTS overrides, one more row each")  # fmt: skip
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    p.set_defaults(func=run)


def load_frames(paths: list[str], res: tuple[int, int]) -> list[tuple[str, object, dict]]:
    """(name, mi.Scene at film size ``res``, the scene's integrator parameters) of each
    built-in scene name or scene file / folder in ``paths``."""
    import mitsuba as mi
    import trbvh.plugin  # noqa: F401  (variant, integrators)

    from .cmd_render import load_scene
    from .scenes import builtin_scenes, corpus_paths

    if res[0] <= 0 or res[1] <= 0:
        raise ValueError(f"--res must be positive, got {list(res)}")
    builtin, out, files = builtin_scenes(), [], []
    for p in paths:
        if p in builtin:
            d = builtin[p]
            d["sensor"]["film"] |= {"width": res[0], "height": res[1]}
            out.append((p, mi.load_dict(d), {}))
        else:
            files.append(p)
    for f in map(Path, corpus_paths(files)):
        if f.suffix.lower() != ".xml":  # a mesh alone has no camera or lights to render
            raise ValueError(f"bench-render needs a scene .xml, not {f}")
        scene, params, _ = load_scene(str(f), res)
        out.append((f.parent.name, scene, params))
    return out


def _frames(scene, integ, spp: int, repeat: int, clock) -> tuple[float, float, np.ndarray]:
    """(first frame s, best of ``repeat`` later frames s, the first frame's image)."""
    import mitsuba as mi

    from .cmd_bench_trace import time_query

    def frame(seed: int):
        return mi.render(scene, integrator=integ, spp=spp, seed=seed)

    img = []  # the first frame's, kept for the agreement check

    def first_frame():
        img.append(frame(0))
        return img[0]

    first = time_query(first_frame, clock)
    best = min(time_query(lambda s=s: frame(s), clock) for s in range(1, 1 + max(1, repeat)))
    return first, best, np.array(img[0], dtype=np.float32)


def bench_scene(scene, params: dict, spp: int, repeat: int, variants: dict, clock) -> list[dict]:
    """One row per variant of ours (``variants``: name -> ``traverse.OPTS`` overrides),
    each with Embree's ``trbvh_path`` and Mitsuba's ``path`` times of the same scene."""
    import mitsuba as mi
    from trbvh.drjit_kernels import traverse

    from .cmd_render import prepare_accel
    from .images import frac_within

    prepare_accel(scene, "trbvh")
    prepare_accel(scene, "mitsuba")
    integ = {k: mi.load_dict({"type": "trbvh_path", "accel": k, **params})
             for k in ("trbvh", "mitsuba")}  # fmt: skip
    theirs = _frames(scene, integ["mitsuba"], spp, repeat, clock)
    path = _frames(scene, mi.load_dict({"type": "path", **params}), spp, repeat, clock)
    rows = []
    with traverse.opts_restored():
        for name, opts in variants.items():  # each a whole OPTS (``parse_variant``)
            traverse.OPTS.update(opts)
            ours = _frames(scene, integ["trbvh"], spp, repeat, clock)
            rows.append({"variant": name, "ours": ours[:2], "embree": theirs[:2],
                         "path": path[:2], "agree": frac_within(ours[2], theirs[2])})  # fmt: skip
    return rows


def table(results: list[tuple[str, str, list[dict]]]) -> str:
    """Markdown table of ``bench_scene`` rows: (scene, frame, rows) each."""
    lines = [
        "| scene | frame | variant | ours ms | trbvh_path on Embree ms | ratio "
        "| Mitsuba `path` ms | ratio | first frame ours / Embree / `path` ms "
        "| pixels agreeing |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, frame, rows in results:
        for r in rows:
            (f0, ours), (f1, emb), (f2, path) = r["ours"], r["embree"], r["path"]
            lines.append(
                f"| {name} | {frame} | {r['variant'] or 'defaults'} | {1e3 * ours:.0f} "
                f"| {1e3 * emb:.0f} | {emb / ours:.2f} | {1e3 * path:.0f} | {path / ours:.2f} "
                f"| {1e3 * f0:.0f} / {1e3 * f1:.0f} / {1e3 * f2:.0f} | {100 * r['agree']:.2f}% |"
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import drjit as dr
    from trbvh.drjit_kernels import traverse

    from . import machine
    from .cmd_bench_levers import parse_variant
    from .cmd_bench_trace import CLOCKS

    if args.spp <= 0:
        raise ValueError(f"--spp must be positive, got {args.spp}")
    variants = {v: parse_variant(v, traverse.OPTS) for v in ["", *args.variant]}
    frame = f"{args.res[0]}x{args.res[1]}, {args.spp} spp"
    results, t0 = [], time.perf_counter()
    frames = load_frames(args.scenes, tuple(args.res))
    for i, (name, scene, params) in enumerate(frames):
        print(f"[{i + 1}/{len(frames)}] {name} ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr, flush=True)  # fmt: skip
        rows = bench_scene(scene, params, args.spp, args.repeat, variants, CLOCKS[args.clock])
        results.append((name, frame, rows))
    print(table(results))
    print(f"\nbest of {max(1, args.repeat)} frames each, clock: {args.clock}; ratio = "
          f"Embree's (or `path`'s) time / ours; threads: {dr.thread_count()}; "
          f"{machine.describe()}")  # fmt: skip
    return 0
