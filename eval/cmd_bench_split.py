"""``trbvh bench-split``: does pre-splitting pay off? SAH and traversal work per scene.

For every scene: the split statistic and what ``split='auto'`` decides, then for
splitting off and on the SAH, the references and the mean nodes + triangles tested per
primary ray of the scene's camera (our traversal's counters; machine-independent), and
the same for random rays aimed at random triangles from outside the scene (``rays.
random_rays``): the two disagree on many scenes (splitting helps incoherent rays where it
hurts camera rays), which is worth seeing beside the issue's primary-ray metric.
"""

from __future__ import annotations

import argparse

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-split", help="pre-splitting off vs on vs auto (Markdown table)")
    p.add_argument("paths", nargs="*", help="scenes or folders (default: built-in scenes)")
    p.add_argument("--rays", type=int, default=64 * 64, help="primary rays per scene")
    p.add_argument("--random-rays", type=int, default=16384, help="random rays per scene")
    p.add_argument(
        "--max-splits",
        type=int,
        default=None,
        help="splits per triangle at most (BuildConfig.split_max; default 4)",
    )
    p.set_defaults(func=run)


def _work(bvh, rays: np.ndarray) -> float:
    """Mean nodes + triangles per ray."""
    import drjit as dr
    from trbvh.drjit_kernels import traverse

    m = dr.llvm
    o = m.Array3f(*(m.Float(rays[:, k]) for k in range(3)))
    d = m.Array3f(*(m.Float(rays[:, 3 + k]) for k in range(3)))
    hit = traverse.intersect(bvh, o, d, m.Float(rays[:, 6]), m.Float(rays[:, 7]), counters=True)
    return float(np.mean(np.asarray(hit.nodes)) + np.mean(np.asarray(hit.tris)))


def _scenes(paths: list[str]) -> list[tuple[str, object]]:
    import mitsuba as mi

    from .scenes import builtin_scenes, corpus_paths

    if not paths:
        return [(k, mi.load_dict(v)) for k, v in builtin_scenes().items()]
    return [(p.split("/")[-2], mi.load_file(p)) for p in corpus_paths(paths)]


def run(args: argparse.Namespace) -> int:
    import trbvh.plugin  # noqa: F401  (variant, libLLVM)
    from tqdm import tqdm
    from trbvh.drjit_kernels.build import BuildConfig, build
    from trbvh.plugin.triangles import scene_triangles

    from .rays import primary_rays, random_rays

    cap = {} if args.max_splits is None else {"split_max": args.max_splits}

    lines = [
        "| scene | statistic | auto | SAH off | SAH on | refs on / off | work off | work on "
        "| on vs off | auto vs best | random rays: work off | work on | on vs off |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, scene in tqdm(_scenes(args.paths), desc="bench-split", disable=None):
        st = scene_triangles(scene)
        rays = primary_rays(scene, args.rays)
        rand = random_rays(st.positions, st.indices, args.random_rays)
        res, r_work = {}, {}
        for mode in ("off", "on", "auto"):
            bvh = build(st.positions, st.indices, BuildConfig(split=mode, **cap))
            res[mode] = (bvh.report, _work(bvh, rays))
            r_work[mode] = _work(bvh, rand)
        (off, w_off), (on, w_on), (auto, w_auto) = res["off"], res["on"], res["auto"]
        best = min(w_off, w_on)
        lines.append(
            f"| {name} | {auto['split_statistic']:.3f} | {auto['split']} | {off['sah']:.2f} | "
            f"{on['sah']:.2f} | {on['references'] / off['references']:.2f} | {w_off:.1f} | "
            f"{w_on:.1f} | {100 * (w_on / w_off - 1):+.0f}% | {100 * (w_auto / best - 1):+.0f}% | "
            f"{r_work['off']:.1f} | {r_work['on']:.1f} | "
            f"{100 * (r_work['on'] / r_work['off'] - 1):+.0f}% |"
        )
    print("\n".join(lines))
    print(
        "\nwork = mean nodes visited + triangles tested per ray (our traversal): primary rays "
        "of the scene camera, and random rays from outside aimed at random triangles"
    )
    return 0
