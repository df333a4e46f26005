"""``trbvh eval``: the evaluation harness (issue 7). For every scene and builder:

1. **Build**: ``lbvh`` (radix tree + collapse), ``trbvh`` (treelet rounds, no splits),
   ``trbvh+split`` (the default config with ``split='auto'``), ``sweep`` (full-sweep SAH,
   ``baselines.sweep``), ``embree-high`` / ``embree-medium`` (Embree's ``rtcBuildBVH``,
   ``baselines.embree``), ``mitsuba`` (Mitsuba's own Embree build of the same triangles,
   time only). Stage times, SAH, nodes, leaves, references.
2. **Traversal**: our kernel on every BVH for the same primary (scene camera) and
   one-bounce diffuse ray sets (``eval.rays``): mean / p99 nodes and triangle tests per
   ray, Mrays/s; Mitsuba's Mrays/s on the same rays (a triangles-only Mitsuba scene, so
   both trace the same geometry).
3. **Error against run time**: a reference (Mitsuba's native ``path`` at ``--ref-spp``),
   then renders at 1, 2, 4, ... ``--spp-max`` spp with ``trbvh_path`` through each accel
   of ``--render`` (the same integrator for all, so only the ray queries differ); wall
   time = build + render (synchronised; kernel compilation excluded by one warm-up
   render); relMSE and mean CIEDE2000 against the reference.
4. **Trade-off**: effective throughput ``R / (build + R / rate)`` against rays per frame,
   and the break-even ray counts (TRBVH vs LBVH, TRBVH vs Mitsuba).

Everything lands in DIR (per scene ``DIR/<scene>/``): JSON per step, EXRs, PNGs, and
``report.html``, ``summary.md``, ``results.json`` (``eval.report``). A step whose output
exists is not recomputed unless ``--force``; cache file names carry the settings they
depend on, so changing ``--res`` re-renders but keeps the builds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import machine
from .mitsuba_build import mitsuba_triangle_scene

BUILDERS = ["lbvh", "trbvh", "trbvh+split", "sweep", "embree-high", "embree-medium", "mitsuba"]
OURS = ["lbvh", "trbvh", "trbvh+split"]
DEFAULT_RENDER = ["trbvh", "mitsuba"]
RAY_SETS = ("primary", "diffuse")


@dataclasses.dataclass
class Settings:
    res: tuple[int, int] = (64, 64)
    spp_max: int = 16
    ref_spp: int = 1024
    rays: int = 16384
    builders: tuple[str, ...] = tuple(BUILDERS)
    render: tuple[str, ...] = tuple(DEFAULT_RENDER)
    sweep_max_tris: int = 2_000_000
    embree_max_tris: int = 2_000_000
    repeat: int = 3
    seed: int = 0
    force: bool = False

    def spp_list(self) -> list[int]:
        out, s = [], 1
        while s <= self.spp_max:
            out.append(s)
            s *= 2
        return out


# ---------------------------------------------------------------------------- CLI


def _csv(s: str) -> list[str]:
    return [x for x in (p.strip() for p in s.split(",")) if x]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluation harness: builders, traversal, error vs time")
    p.add_argument(
        "scenes",
        nargs="*",
        help="scene .xml files, folders, or builtin:NAME (default: all built-ins)",
    )
    p.add_argument("--out", required=True, help="output / cache folder")
    p.add_argument("--spp-max", type=int, default=Settings.spp_max)
    p.add_argument("--ref-spp", type=int, default=Settings.ref_spp, help="reference spp")
    p.add_argument("--res", type=int, nargs=2, default=list(Settings.res), metavar=("W", "H"))
    p.add_argument("--rays", type=int, default=Settings.rays, help="rays per traversal set")
    p.add_argument(
        "--builders",
        type=_csv,
        default=list(BUILDERS),
        help=f"comma list from {','.join(BUILDERS)}",
    )
    p.add_argument(
        "--render",
        type=_csv,
        default=list(DEFAULT_RENDER),
        help="accels to render progressively: builder names or 'mitsuba' ('' none)",
    )
    p.add_argument("--sweep-max-tris", type=int, default=Settings.sweep_max_tris)
    p.add_argument("--embree-max-tris", type=int, default=Settings.embree_max_tris)
    p.add_argument("--repeat", type=int, default=Settings.repeat, help="timed trace repeats")
    p.add_argument("--force", action="store_true", help="recompute everything")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> Settings:
    s = Settings(
        res=(int(args.res[0]), int(args.res[1])),
        spp_max=int(args.spp_max),
        ref_spp=int(args.ref_spp),
        rays=int(args.rays),
        builders=tuple(args.builders),
        render=tuple(args.render),
        sweep_max_tris=int(args.sweep_max_tris),
        embree_max_tris=int(args.embree_max_tris),
        repeat=int(args.repeat),
        force=bool(args.force),
    )
    bad = [b for b in s.builders if b not in BUILDERS]
    if bad:
        raise ValueError(f"unknown builder(s) {bad}: choose from {BUILDERS}")
    bad = [r for r in s.render if r not in BUILDERS]
    if bad:
        raise ValueError(f"unknown --render accel(s) {bad}: choose from {BUILDERS}")
    if s.spp_max < 1 or s.ref_spp < 1 or s.rays < 1 or min(s.res) < 1:
        raise ValueError("--spp-max, --ref-spp, --rays and --res must be positive")
    return s


def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    t0 = time.perf_counter()
    results = evaluate(args.scenes, Path(args.out), settings, quiet=args.quiet)
    results["wall_s"] = time.perf_counter() - t0
    from .report import write_all

    write_all(results, Path(args.out))
    print((Path(args.out) / "summary.md").read_text())
    print(f"wrote {args.out}/report.html, summary.md, results.json in {results['wall_s']:.1f} s")
    return 0


# ---------------------------------------------------------------------------- scenes


@dataclasses.dataclass
class SceneSpec:
    name: str
    path: str | None  # None for a built-in scene
    load: Callable[[], tuple[Any, dict]]  # -> (mi.Scene, integrator params)


def scene_specs(paths: list[str], res: tuple[int, int]) -> list[SceneSpec]:
    """Built-in scenes when ``paths`` is empty, else every scene.xml the paths give."""
    from .scenes import builtin_scenes, corpus_paths

    builtins = list(builtin_scenes())
    if not paths:
        return [SceneSpec(n, None, lambda n=n: _load_builtin(n, res)) for n in builtins]
    specs = []
    files = []
    for p in paths:
        # ``builtin:NAME`` picks one built-in scene (tests, quick checks).
        if p.startswith("builtin:"):
            n = p.split(":", 1)[1]
            if n not in builtins:
                raise ValueError(f"no built-in scene {n!r}: choose from {builtins}")
            specs.append(SceneSpec(n, None, lambda n=n: _load_builtin(n, res)))
        else:
            files.append(p)
    for p in corpus_paths(files) if files else []:
        q = Path(p)
        name = q.parent.name if q.name == "scene.xml" else q.stem
        specs.append(SceneSpec(name, str(q), lambda p=p: _load_xml(p, res)))
    return specs


def _load_builtin(name: str, res: tuple[int, int]) -> tuple[Any, dict]:
    import mitsuba as mi
    import trbvh.plugin  # noqa: F401  (variant, integrators)

    from .scenes import builtin_scenes

    d = dict(builtin_scenes()[name])
    sensor = dict(d["sensor"])
    sensor["film"] = {
        **dict(sensor.get("film", {"type": "hdrfilm"})),
        "width": res[0],
        "height": res[1],
    }
    d["sensor"] = sensor
    integ = d.get("integrator", {})
    params = {k: integ[k] for k in ("max_depth", "rr_depth", "hide_emitters") if k in integ}
    return mi.load_dict(d), params


def _load_xml(path: str, res: tuple[int, int]) -> tuple[Any, dict]:
    from .cmd_render import load_scene

    scene, params, _ = load_scene(path, res)
    return scene, params


# ---------------------------------------------------------------------------- cache


class Cache:
    """JSON / EXR files under one scene folder; ``get`` returns None when absent or
    forced, so each step reads ``cached = cache.get(...)`` then computes and ``put``s."""

    def __init__(self, root: Path, force: bool) -> None:
        self.root, self.force = root, force
        root.mkdir(parents=True, exist_ok=True)

    def path(self, rel: str) -> Path:
        p = self.root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def get(self, rel: str) -> Any:
        p = self.root / rel
        if self.force or not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None  # a half-written file from an interrupted run: recompute

    def put(self, rel: str, value: Any) -> Any:
        p = self.path(rel)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(value, indent=1, default=_json_default))
        os.replace(tmp, p)  # atomic: an interrupted run never leaves a truncated file
        return value

    def has(self, rel: str) -> bool:
        return not self.force and (self.root / rel).exists()


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ---------------------------------------------------------------------------- builders


def _config(**kw: Any) -> Any:
    """A BuildConfig with only the fields this version of the builder has (``split`` is
    newer than ``rounds``), so the harness runs against older and newer builders."""
    from trbvh.drjit_kernels.build import BuildConfig

    names = {f.name for f in dataclasses.fields(BuildConfig)}
    return BuildConfig(**{k: v for k, v in kw.items() if k in names})


def _has_split() -> bool:
    from trbvh.drjit_kernels.build import BuildConfig

    return "split" in {f.name for f in dataclasses.fields(BuildConfig)}


def build_one(name: str, positions: np.ndarray, indices: np.ndarray, s: Settings) -> tuple:
    """(Bvh or None, report dict). Raises ``Skip`` with a reason for a builder that
    cannot run here (missing library, above its size cap)."""
    n = len(indices)
    if name in OURS:
        from trbvh.drjit_kernels.build import build

        if name == "lbvh":
            cfg = _config(rounds=0, split="off")
        elif name == "trbvh":
            cfg = _config(split="off")
        else:
            if not _has_split():
                raise Skip("this builder has no BuildConfig.split yet")
            cfg = _config(split="auto")
        _warm_up(name, positions, indices, cfg)
        bvh = build(positions, indices, cfg)
        rep = dict(bvh.report)
        rep.setdefault("sah", rep.get("sah"))
        from trbvh.drjit_kernels.sah import sah_cost

        rep["sah_layout"] = sah_cost(bvh)  # the same measure for every builder
        return bvh, rep
    if name == "sweep":
        if n > s.sweep_max_tris:
            raise Skip(f"{n:,} triangles above --sweep-max-tris {s.sweep_max_tris:,}")
        from .baselines.sweep import build_sweep

        bvh = build_sweep(positions, indices)
        return bvh, {**bvh.report, "sah_layout": bvh.report["sah"]}
    if name.startswith("embree-"):
        if n > s.embree_max_tris:
            raise Skip(f"{n:,} triangles above --embree-max-tris {s.embree_max_tris:,}")
        from .baselines import embree

        ok, why = embree.available()
        if not ok:
            raise Skip(why)
        bvh = embree.build_embree(positions, indices, name.split("-", 1)[1])
        return bvh, {**bvh.report, "sah_layout": bvh.report["sah"]}
    if name == "mitsuba":
        _, ms = mitsuba_triangle_scene(positions, indices)
        return None, {"build_ms": ms, "stages_ms": {"embree (mitsuba scene)": ms}, "triangles": n}
    raise ValueError(f"unknown builder {name!r}")


_WARM: set[str] = set()


def _warm_up(name: str, positions: np.ndarray, indices: np.ndarray, cfg: Any) -> None:
    """Compile the builder's kernels before timing (Dr.Jit kernels do not depend on the
    array sizes, so one build of a small prefix of the mesh per process suffices)."""
    if name in _WARM:
        return
    from trbvh.drjit_kernels.build import build

    build(positions, indices[: min(len(indices), 20000)], cfg)
    _WARM.add(name)


class Skip(Exception):
    """A builder that cannot run for this scene; the message is the reason reported."""


_MI_SCENES: dict[int, tuple] = {}


# ---------------------------------------------------------------------------- traversal


def ray_sets(scene: Any, s: Settings, cache: Cache) -> dict[str, np.ndarray]:
    """Primary and diffuse rays (``eval.rays``), cached as .npy so every builder, in this
    run and later ones, traces exactly the same rays."""
    out = {}
    for kind in RAY_SETS:
        p = cache.path(f"rays/{kind}_{s.rays}.npy")
        if p.exists() and not cache.force:
            out[kind] = np.load(p)
    if len(out) == len(RAY_SETS):
        return out
    from .rays import diffuse_rays, primary_rays

    prim = primary_rays(scene, s.rays, seed=s.seed)
    out = {"primary": prim, "diffuse": diffuse_rays(scene, prim, seed=s.seed + 1)}
    for kind, rays in out.items():
        np.save(cache.path(f"rays/{kind}_{s.rays}.npy"), rays)
    return out


def trace_counts(bvh: Any, rays: np.ndarray, repeat: int) -> dict[str, Any]:
    """Counts (with counters) and Mrays/s (best of ``repeat``, without counters)."""
    from .cmd_trace import trace_ours

    if len(rays) == 0:
        return {"rays": 0}
    out, secs = trace_ours(bvh, rays, any_hit=False, counters=True, repeat=repeat)
    from .metrics import count_stats

    nodes, tris = out["nodes"].astype(np.float64), out["tris"].astype(np.float64)
    return {
        "rays": len(rays),
        "nodes": count_stats(nodes),
        "tris": count_stats(tris),
        "nodes_plus_tris": count_stats(nodes + tris),
        "hit_frac": float(np.isfinite(out["t"]).mean()),
        "seconds": secs,
        "mrays_s": len(rays) / secs / 1e6 if secs > 0 else None,
    }


def trace_mitsuba_rate(mscene: Any, rays: np.ndarray, repeat: int) -> dict[str, Any]:
    from .cmd_trace import trace_mitsuba

    if len(rays) == 0:
        return {"rays": 0}
    out, secs = trace_mitsuba(mscene, _NoShapes(), rays, any_hit=False, repeat=repeat)
    return {
        "rays": len(rays),
        "hit_frac": float(np.isfinite(out["t"]).mean()),
        "seconds": secs,
        "mrays_s": len(rays) / secs / 1e6 if secs > 0 else None,
    }


class _NoShapes:
    """``trace_mitsuba`` maps hits to merged indices via ``st.shape_index``; the scene
    of ``mitsuba_triangle_scene`` has one mesh, so the map is the identity."""

    shape_index = np.zeros(1, np.uint32)


def heatmap_counts(bvh: Any, scene: Any, res: tuple[int, int]) -> np.ndarray:
    """(H,W,2) nodes / tris of one primary ray per pixel (scanline order of eval.rays)."""
    from .cmd_trace import trace_ours
    from .rays import primary_rays

    w, h = res
    rays = primary_rays(scene, w * h, seed=0)
    out, _ = trace_ours(bvh, rays, any_hit=False, counters=True, repeat=0)
    # primary_rays picks its own W'xH' with about w*h pixels and the film's aspect;
    # with our film that is exactly (w, h).
    hh = max(1, round(math.sqrt(len(rays) / (w / h))))
    ww = len(rays) // hh
    img = np.stack([out["nodes"], out["tris"]], -1).astype(np.float32)
    return img[: ww * hh].reshape(hh, ww, 2)


# ---------------------------------------------------------------------------- renders


def _integrator(accel: str, params: dict) -> dict:
    return {"type": "trbvh_path", "accel": accel, **params}


def render_timed(scene: Any, integ: dict, spp: int, seed: int) -> tuple[np.ndarray, float]:
    from .cmd_render import render

    return render(scene, integ, spp, seed)


def reference_image(scene: Any, params: dict, s: Settings, cache: Cache) -> np.ndarray:
    """Mitsuba's own ``path`` integrator and accel at ``ref_spp`` (cached EXR)."""
    from .images import read_exr, write_exr

    rel = f"reference_{s.res[0]}x{s.res[1]}_{s.ref_spp}spp.exr"
    p = cache.path(rel)
    if p.exists() and not cache.force:
        return read_exr(p)
    img, secs = render_timed(scene, {"type": "path", **params}, s.ref_spp, 1_000_003)
    write_exr(p, img)
    cache.put(rel + ".json", {"seconds": secs, "spp": s.ref_spp})
    return img


def _render_rel(accel: str, s: Settings) -> str:
    return f"renders/{accel}_{s.res[0]}x{s.res[1]}_spp{s.spp_max}.json"


def _renders_cached(accel: str, s: Settings, cache: Cache) -> bool:
    got = cache.get(_render_rel(accel, s))
    return got is not None and all(
        cache.has(f"renders/{accel}_{s.res[0]}x{s.res[1]}_{r['spp']}spp.exr") for r in got
    )


def progressive(
    scene: Any,
    params: dict,
    accel_name: str,
    prepare: Callable[[], float],
    ref: np.ndarray,
    s: Settings,
    cache: Cache,
) -> list[dict]:
    """Renders at 1, 2, 4, ... spp through one accel; ``prepare`` installs the accel and
    returns its build seconds. Cached per (accel, resolution, spp list)."""
    from .images import write_exr
    from .metrics import mean_ciede2000, rel_mse

    rel = _render_rel(accel_name, s)
    if _renders_cached(accel_name, s, cache):
        return cache.get(rel)
    build_s = prepare()
    which = "mitsuba" if accel_name == "mitsuba" else "trbvh"
    integ = _integrator(which, params)
    render_timed(scene, integ, 1, s.seed)  # warm-up: kernel compilation is not run time
    rows = []
    for spp in s.spp_list():
        img, secs = render_timed(scene, integ, spp, s.seed)
        if secs < 0.5:
            # Short renders are at the mercy of scheduling noise on a shared machine:
            # take the better of two (same seed, so the same image).
            img, secs2 = render_timed(scene, integ, spp, s.seed)
            secs = min(secs, secs2)
        write_exr(cache.path(f"renders/{accel_name}_{s.res[0]}x{s.res[1]}_{spp}spp.exr"), img)
        rows.append(
            {
                "spp": spp,
                "build_s": build_s,
                "render_s": secs,
                "wall_s": build_s + secs,
                "relmse": rel_mse(img, ref),
                "ciede2000": mean_ciede2000(img, ref),
            }
        )
    return cache.put(rel, rows)


# ---------------------------------------------------------------------------- per scene


def evaluate_scene(spec: SceneSpec, out: Path, s: Settings, bar: Any) -> dict:
    """Every step for one scene; returns its entry of results.json."""
    import drjit as dr
    from trbvh.plugin.triangles import scene_triangles

    cache = Cache(out / spec.name, s.force)
    scene, params = spec.load()
    st = scene_triangles(scene)
    n = st.num_triangles
    entry: dict[str, Any] = {
        "name": spec.name,
        "path": spec.path,
        "triangles": n,
        "analytic_shapes": len(st.analytic),
        "integrator": params,
        "builders": {},
    }
    if n == 0:
        entry["note"] = "no triangles: nothing to build"
        return entry
    rays = None
    mscene = None
    bvhs: dict[str, Any] = {}
    renders_needed = set(s.render)

    def get_rays() -> dict[str, np.ndarray]:
        nonlocal rays
        if rays is None:
            rays = ray_sets(scene, s, cache)
        return rays

    for b in s.builders:
        bar.set_postfix_str(f"{spec.name}: {b}")
        rel = f"builders/{b}_rays{s.rays}.json"
        rec = cache.get(rel)
        heat_rel = f"heatmaps/{b}_{s.res[0]}x{s.res[1]}.exr"
        need_bvh = b in renders_needed and b != "mitsuba" and not _renders_cached(b, s, cache)
        need_heat = b != "mitsuba" and not cache.has(heat_rel)
        if rec is not None and not need_bvh and not (need_heat and "skipped" not in rec):
            entry["builders"][b] = rec
            entry["cached_builders"] = entry.get("cached_builders", 0) + 1
            bar.update(1)
            continue
        try:
            bvh, rep = build_one(b, st.positions, st.indices, s)
        except Skip as e:  # not cached: the reason may change with the options
            entry["builders"][b] = {"skipped": str(e)}
            bar.update(1)
            continue
        if rec is None:
            rec = {"build": _slim(rep)}
            if b == "mitsuba":
                mscene, _ = mitsuba_triangle_scene(st.positions, st.indices)
                rec["traversal"] = {
                    k: trace_mitsuba_rate(mscene, r, s.repeat) for k, r in get_rays().items()
                }
            else:
                rec["traversal"] = {
                    k: trace_counts(bvh, r, s.repeat) for k, r in get_rays().items()
                }
            cache.put(rel, rec)
        if bvh is not None:
            bvhs[b] = (bvh, rep)
            if need_heat:
                from .images import write_exr

                write_exr(
                    cache.path(heat_rel),
                    np.pad(heatmap_counts(bvh, scene, s.res), ((0, 0), (0, 0), (0, 1))),
                )
        entry["builders"][b] = rec
        bar.update(1)
        dr.sync_thread()

    # Error against run time.
    bar.set_postfix_str(f"{spec.name}: reference")
    ref = reference_image(scene, params, s, cache)
    entry["renders"] = {}
    for accel in s.render:
        bar.set_postfix_str(f"{spec.name}: render {accel}")
        if accel == "mitsuba":

            def prep(st=st) -> float:
                # Mitsuba's build happens at scene load; time it on the same triangles.
                return mitsuba_triangle_scene(st.positions, st.indices)[1] / 1e3

        elif accel in bvhs:

            def prep(accel=accel) -> float:
                from trbvh.plugin.accel import TrbvhAccel
                from trbvh.plugin.integrators import set_accel

                bvh, rep = bvhs[accel]
                set_accel(scene, TrbvhAccel(scene, bvh=bvh, triangles=st))
                return float(rep["build_ms"]) / 1e3

        else:
            rec = entry["builders"].get(accel, {})
            if "skipped" in rec:
                continue
            cached = cache.get(_render_rel(accel, s))
            if cached is not None:
                entry["renders"][accel] = cached
            continue
        entry["renders"][accel] = progressive(scene, params, accel, prep, ref, s, cache)
        bar.update(1)
    _differences(entry, s, cache)
    entry["files"] = _files(entry, s, cache)
    return entry


def _slim(rep: dict) -> dict:
    """The build report without bulky or non-JSON fields."""
    keep = (
        "builder",
        "triangles",
        "references",
        "nodes",
        "leaves",
        "leaf_size_avg",
        "leaf_size_max",
        "depth",
        "stages_ms",
        "build_ms",
        "sah",
        "sah_initial",
        "sah_layout",
        "rounds_run",
        "split",
        "split_callback",
        "decisions",
        "threads",
        "tree_levels",
        "note",
    )
    return {k: rep[k] for k in keep if k in rep}


def _differences(entry: dict, s: Settings, cache: Cache) -> None:
    """|ours - Mitsuba| at equal spp and seed (same estimator: should be ~0) and each
    accel's error image against the reference, at ``spp_max``."""
    from .images import read_exr, write_exr

    w, h = s.res
    ref_p = cache.root / f"reference_{w}x{h}_{s.ref_spp}spp.exr"
    imgs = {}
    for accel in entry.get("renders", {}):
        p = cache.root / f"renders/{accel}_{w}x{h}_{s.spp_max}spp.exr"
        if p.exists():
            imgs[accel] = read_exr(p)
    ref = read_exr(ref_p)
    for accel, img in imgs.items():
        write_exr(cache.path(f"diff/{accel}_vs_reference.exr"), np.abs(img - ref))
    if "mitsuba" in imgs:
        for accel, img in imgs.items():
            if accel != "mitsuba":
                d = np.abs(img - imgs["mitsuba"])
                write_exr(cache.path(f"diff/{accel}_vs_mitsuba.exr"), d)
                entry.setdefault("same_seed_agreement", {})[accel] = {
                    "max_abs_diff": float(d.max()),
                    "frac_within_1e-3": float(
                        (d <= 1e-3 * np.maximum(1, np.abs(imgs["mitsuba"]))).all(-1).mean()
                    ),
                }


def _files(entry: dict, s: Settings, cache: Cache) -> dict:
    """Relative paths of the images the report embeds (only those that exist)."""
    w, h = s.res
    name = entry["name"]
    cand = {"reference": f"reference_{w}x{h}_{s.ref_spp}spp.exr"}
    for accel in entry.get("renders", {}):
        cand[f"render/{accel}"] = f"renders/{accel}_{w}x{h}_{s.spp_max}spp.exr"
        cand[f"diff/{accel}_vs_reference"] = f"diff/{accel}_vs_reference.exr"
        cand[f"diff/{accel}_vs_mitsuba"] = f"diff/{accel}_vs_mitsuba.exr"
    for b in entry["builders"]:
        cand[f"heatmap/{b}"] = f"heatmaps/{b}_{w}x{h}.exr"
    return {k: f"{name}/{v}" for k, v in cand.items() if (cache.root / v).exists()}


# ---------------------------------------------------------------------------- driver


def evaluate(paths: list[str], out: Path, s: Settings, quiet: bool = False) -> dict:
    """Run every scene; returns the results.json content (report written by the caller)."""
    import trbvh.plugin  # noqa: F401  (variant, integrators)
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    specs = scene_specs(paths, s.res)
    results: dict[str, Any] = {
        "settings": {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()
        },
        "command": "trbvh eval " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["eval"] else None,
        "scenes_arg": list(paths),
        "machine": machine.record(),
        "scenes": [],
    }
    total = len(specs) * (len(s.builders) + len(s.render))
    with tqdm(total=total, desc="trbvh eval", unit="step", disable=quiet, file=sys.stderr) as bar:
        for spec in specs:
            t0 = time.perf_counter()
            entry = evaluate_scene(spec, out, s, bar)
            entry["scene_wall_s"] = time.perf_counter() - t0
            from .report import derive

            derive(entry)
            results["scenes"].append(entry)
    return results
