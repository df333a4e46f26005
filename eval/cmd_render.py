"""``trbvh render``: render a Mitsuba scene with our integrators and a chosen accel.

Also home of the scene-loading helpers the ``compare`` command shares.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

INTEGRATOR_PARAMS = {"max_depth": int, "rr_depth": int, "hide_emitters": bool}


def _set_film(root: ET.Element, res: tuple[int, int] | None) -> None:
    if res is None:
        return
    if res[0] <= 0 or res[1] <= 0:
        raise ValueError(f"--res must be positive, got {res}")
    films = root.findall("./sensor/film")
    if not films:
        raise ValueError("scene has no <sensor><film>: cannot set the resolution")
    for film in films:
        for name, value in zip(("width", "height"), res, strict=True):
            el = film.find(f"./integer[@name='{name}']")
            if el is None:
                el = ET.SubElement(film, "integer", name=name)
            el.set("value", str(value))


def _integrator_params(root: ET.Element) -> dict[str, Any]:
    """max_depth/rr_depth/hide_emitters of the scene's own <integrator>, if any."""
    out: dict[str, Any] = {}
    integ = root.find("./integrator")
    if integ is None:
        return out
    for el in integ:
        name, value = el.get("name"), el.get("value")
        if name in INTEGRATOR_PARAMS and value is not None and not value.startswith("$"):
            kind = INTEGRATOR_PARAMS[name]
            out[name] = value.lower() == "true" if kind is bool else kind(value)
    return out


def load_scene(path: str, res: tuple[int, int] | None = None):
    """Load ``path`` (Mitsuba XML), optionally at another film resolution.

    Returns ``(scene, integrator_params, load_seconds)``; the load time includes
    Mitsuba's own (Embree) acceleration structure build.
    """
    import mitsuba as mi
    import trbvh.plugin  # noqa: F401  (variant + integrator registration)

    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such scene: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{path}: not valid XML: {e}") from e
    _set_film(root, res)
    params = _integrator_params(root)
    # Relative file names in the scene resolve against its folder.
    mi.file_resolver().prepend(os.path.dirname(os.path.abspath(path)))
    t0 = time.perf_counter()
    try:
        scene = mi.load_string(ET.tostring(root, encoding="unicode"))
    except RuntimeError as e:
        raise ValueError(f"{path}: Mitsuba cannot load the scene: {e}") from e
    return scene, params, time.perf_counter() - t0


def prepare_accel(scene, name: str, split: str = "off") -> float:
    """Build (and cache for the integrators) the accel ``name``; returns build seconds.
    ``split``: the TRBVH builder's pre-splitting (``BuildConfig.split``)."""
    from trbvh.plugin.accel import make_accel
    from trbvh.plugin.integrators import set_accel

    accel = make_accel(scene, name, split)
    set_accel(scene, accel, split)
    return float(accel.build_time_s)


def render(scene, integrator: dict, spp: int | None, seed: int = 0) -> tuple[np.ndarray, float]:
    """Render with the integrator described by ``integrator``; (image, seconds)."""
    import drjit as dr
    import mitsuba as mi

    if spp is not None and spp <= 0:
        raise ValueError(f"--spp must be positive, got {spp}")
    integ = mi.load_dict(integrator)
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integ, spp=spp or 0, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    seconds = time.perf_counter() - t0
    img = np.array(img, dtype=np.float32)
    return img[..., :3] if img.shape[-1] > 3 else img, seconds


def integrator_dict(kind: str, accel: str, params: dict[str, Any], split: str = "off") -> dict:
    if kind == "stats":
        return {"type": "trbvh_stats", "accel": accel, "split": split}
    return {"type": "trbvh_path", "accel": accel, "split": split, **params}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="render a Mitsuba scene through an accel")
    p.add_argument("scene", help="Mitsuba scene .xml")
    p.add_argument("--accel", choices=("trbvh", "mitsuba"), default="trbvh")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (scene's if unset)")
    p.add_argument("--res", type=int, nargs=2, metavar=("W", "H"), default=None)
    p.add_argument("--integrator", choices=("path", "stats"), default="path")
    p.add_argument(
        "--split",
        choices=("off", "on", "auto"),
        default="off",
        help="pre-splitting of the TRBVH build (default off)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .exr")
    p.add_argument("--json", action="store_true", help="print timings as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .images import write_exr

    scene, params, load_s = load_scene(args.scene, tuple(args.res) if args.res else None)
    build_s = prepare_accel(scene, args.accel, args.split)
    integ = integrator_dict(args.integrator, args.accel, params, args.split)
    img, render_s = render(scene, integ, args.spp, args.seed)
    write_exr(args.out, img)
    report = {
        "scene": args.scene,
        "accel": args.accel,
        "split": args.split,
        "integrator": args.integrator,
        "resolution": [int(img.shape[1]), int(img.shape[0])],
        "load_s": load_s,
        "build_s": build_s,
        "render_s": render_s,
        "out": args.out,
    }
    print(json.dumps(report) if args.json else "\n".join(f"{k}: {v}" for k, v in report.items()))
    return 0
