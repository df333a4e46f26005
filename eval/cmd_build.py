"""``trbvh build PATH``: build the TRBVH of a .ply/.obj/.xml and print its report."""

from __future__ import annotations

import argparse
import json

from trbvh.drjit_kernels.build import BuildConfig


def add_build_options(p: argparse.ArgumentParser) -> None:
    """Builder options shared by every command that builds."""
    d = BuildConfig()
    p.add_argument("--treelet", type=int, default=d.treelet, help="leaves per treelet (paper: 7)")
    p.add_argument("--rounds", type=int, default=d.rounds, help="optimisation rounds (paper: 3)")
    p.add_argument("--max-leaf", type=int, default=d.max_leaf, help="max references per leaf")
    p.add_argument("--morton-bits", type=int, default=d.morton_bits, help="bits per axis")
    p.add_argument("--backend", choices=["llvm", "cuda"], default=d.backend)
    p.add_argument(
        "--split",
        choices=["auto", "on", "off"],
        default=d.split,
        help="triangle pre-splitting (default off; auto: keep the split tree where its "
        "SAH is >1%% lower)",
    )
    p.add_argument(
        "--split-beta",
        type=float,
        default=d.split_beta,
        help="splitting budget: extra references per triangle",
    )
    p.add_argument(
        "--dp",
        choices=["auto", "warp", "lane"],
        default=d.dp,
        help="treelet DP mapping: 32-lane groups (warp) or one lane per treelet",
    )


def config_from(args: argparse.Namespace) -> BuildConfig:
    return BuildConfig(
        treelet=args.treelet,
        rounds=args.rounds,
        max_leaf=args.max_leaf,
        morton_bits=args.morton_bits,
        backend=args.backend,
        dp=args.dp,
        split=args.split,
        split_beta=args.split_beta,
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="build the TRBVH of a mesh or scene and report")
    p.add_argument("path", help=".ply, .obj or Mitsuba .xml scene")
    add_build_options(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--kernels",
        action="store_true",
        help="also count the build's Dr.Jit launches by kind (a warm-up build first, so "
        "compilation and freeze recording are not counted)",
    )
    p.set_defaults(func=run)


def format_report(r: dict) -> str:
    lines = [
        f"triangles {r['triangles']:,}  references {r['references']:,}  "
        f"nodes {r['nodes']:,}  leaves {r['leaves']:,}  depth {r['depth']}",
        f"SAH {r['sah_initial']:.3f} (LBVH) -> {r['sah']:.3f}  "
        f"({100 * (1 - r['sah'] / r['sah_initial']):.1f}% lower)",
        f"leaf size avg {r['leaf_size_avg']:.2f} max {r['leaf_size_max']}  "
        f"backend {r['backend']} threads {r['threads']} dp {r['dp']}",
        f"build {r['build_ms']:.1f} ms: "
        + ", ".join(f"{k} {v:.1f}" for k, v in r["stages_ms"].items()),
    ]
    lines.insert(
        2,
        f"split {r['split']} ({r['split_reason']}), {r['tree_references']:,} "
        f"tree references, {r['rounds_run']} rounds run",
    )
    lines += [f"  - {d}" for d in r["decisions"]]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from trbvh.drjit_kernels.build import build
    from trbvh.plugin.triangles import load_triangles

    tris = load_triangles(args.path)
    cfg = config_from(args)
    if args.kernels:
        bvh, launches = _counted_build(tris, cfg)
        bvh.report["launches"] = launches
    else:
        bvh = build(tris.positions, tris.indices, cfg)
    text = json.dumps(bvh.report, indent=1) if args.json else format_report(bvh.report)
    if args.kernels and not args.json:
        kinds = ", ".join(f"{k} {n}" for k, n in launches.items() if k != "total")
        text += f"\nkernel launches {launches['total']:,}: {kinds}"
    print(text)
    return 0


def _counted_build(tris, cfg: BuildConfig) -> tuple:
    """A build with ``dr.JitFlag.KernelHistory`` on, after a warm-up build: (bvh, launch
    counts by kernel type, with ``total``)."""
    from collections import Counter

    import drjit as dr
    from trbvh.drjit_kernels.build import build

    build(tris.positions, tris.indices, cfg)
    dr.sync_thread()
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # drop what came before
        bvh = build(tris.positions, tris.indices, cfg)
        dr.sync_thread()
        kinds = Counter(str(k["type"]).rsplit(".", 1)[-1] for k in dr.kernel_history())
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    return bvh, {"total": sum(kinds.values()), **dict(kinds.most_common())}
