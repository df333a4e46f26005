"""``trbvh bench-build``: build times and SAH per scene, optionally beside Mitsuba's."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import machine
from .cmd_build import add_build_options, config_from
from .scenes import builtin_scene_triangles, corpus_paths


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-build", help="benchmark builds (Markdown table)")
    p.add_argument("paths", nargs="*", help="meshes/scenes or folders (default: built-in scenes)")
    p.add_argument("--vs-mitsuba", action="store_true", help="also time Mitsuba's Embree build")
    p.add_argument(
        "--repeat",
        type=int,
        default=2,
        help="builds per scene, best kept (>= 1); the first is also reported",
    )
    add_build_options(p)
    p.set_defaults(func=run)


def _inputs(paths: list[str]) -> list[tuple[str, object]]:
    from trbvh.plugin.triangles import load_triangles

    if not paths:
        return builtin_scene_triangles()
    out = []
    for p in corpus_paths(paths):
        out.append(
            (
                Path(p).parent.name if Path(p).name in ("mesh.ply", "scene.xml") else Path(p).stem,
                load_triangles(p),
            )
        )
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm
    from trbvh.drjit_kernels.build import build

    from .mitsuba_build import mitsuba_build_ms

    cfg = config_from(args)
    rows = []
    items = _inputs(args.paths)
    for name, tris in tqdm(items, desc="bench-build", disable=None):
        best, first_ms = None, None
        for _ in range(max(1, args.repeat)):
            bvh = build(tris.positions, tris.indices, cfg)
            first_ms = bvh.report["build_ms"] if first_ms is None else first_ms
            if best is None or bvh.report["build_ms"] < best["build_ms"]:
                best = bvh.report
        mi_ms = None
        if args.vs_mitsuba:
            mi_ms = min(
                mitsuba_build_ms(tris.positions, tris.indices) for _ in range(max(1, args.repeat))
            )
        rows.append((name, best, first_ms, mi_ms))
    print(table(rows, args.vs_mitsuba))
    return 0


def table(rows: list, vs: bool) -> str:
    """Rows of (name, best build's report, first build's ms, Mitsuba's best ms or None).
    The first build of a scene is what a one-off render pays (in the first scene of a
    process it also loads the kernel cache and records the frozen kernels)."""
    head = "| scene | triangles | ours ms | ours first ms |"
    sep = "|---|---:|---:|---:|"
    if vs:
        head += " Mitsuba (Embree) ms | ours / Mitsuba |"
        sep += "---:|---:|"
    head += " Mtris/s | SAH LBVH -> TRBVH |"
    sep += "---:|---|"
    lines = [head, sep]
    for name, r, first_ms, mi_ms in rows:
        line = f"| {name} | {r['triangles']:,} | {r['build_ms']:.0f} | {first_ms:.0f} |"
        if vs:
            line += f" {mi_ms:.0f} | {r['build_ms'] / mi_ms:.2f} |"
        mtris = r["triangles"] / (1e3 * r["build_ms"])
        drop = 100 * (1 - r["sah"] / r["sah_initial"])
        line += f" {mtris:.2f} | {r['sah_initial']:.2f} -> {r['sah']:.2f} (-{drop:.0f}%) |"
        lines.append(line)
    lines.append(f"\n{machine.describe()}, backend {rows[0][1]['backend'] if rows else '-'}")
    return "\n".join(lines)
