"""``trbvh eval`` outputs: derived numbers, ``results.json``, ``summary.md``, ``report.html``.

The HTML page is self-contained (plots and images as base64 PNG) so it can be mailed or
archived as one file. Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import metrics

ORDER = ["lbvh", "trbvh", "trbvh+split", "sweep", "embree-high", "embree-medium", "mitsuba"]
# Rays per frame for the effective-throughput plot: one 64^2 primary pass up to a
# 4K frame at 1000+ spp.
RAYS_AXIS = np.logspace(3, 11, 161)
SLACK = 1.05  # time-to-error levels: 5% above the basis accel's error


# ---------------------------------------------------------------------------- derived


def _rate(rec: dict) -> float | None:
    """Rays/s over both ray sets together (total rays / total seconds)."""
    tr = rec.get("traversal", {})
    rays = sum(v.get("rays", 0) for v in tr.values())
    secs = sum(v.get("seconds", 0.0) for v in tr.values())
    return rays / secs if rays and secs > 0 else None


def _build_s(rec: dict) -> float | None:
    b = rec.get("build", {})
    return b["build_ms"] / 1e3 if "build_ms" in b else None


def derive(entry: dict) -> None:
    """Add time-to-error, break-even and effective-throughput numbers to a scene entry."""
    renders = entry.get("renders", {})
    levels: dict[str, float] = {}
    basis = "mitsuba" if "mitsuba" in renders else next(iter(renders), None)
    if basis and renders[basis]:
        rows = renders[basis]
        # Levels that mean something on every scene: the error the basis accel reaches at
        # its largest and at a quarter of its largest spp, plus 5% slack, so an accel
        # rendering the same image (same estimator and seed, float noise apart) reaches it.
        levels[f"{basis}@{rows[-1]['spp']}spp"] = SLACK * rows[-1]["relmse"]
        q = [r for r in rows if r["spp"] == max(1, rows[-1]["spp"] // 4)]
        if q:
            levels[f"{basis}@{q[0]['spp']}spp"] = SLACK * q[0]["relmse"]
    tte: dict[str, dict[str, float | None]] = {}
    for accel, rows in renders.items():
        t = [r["wall_s"] for r in rows]
        e = [r["relmse"] for r in rows]
        tte[accel] = {name: metrics.time_to_error(t, e, lv) for name, lv in levels.items()}
    entry["error_levels"] = levels
    entry["time_to_error"] = tte
    # Trade-off: builders whose build time is meaningful (ours and Mitsuba's).
    rates, builds = {}, {}
    for b, rec in entry.get("builders", {}).items():
        if b in ("lbvh", "trbvh", "trbvh+split", "mitsuba"):
            r, bs = _rate(rec), _build_s(rec)
            if r and bs is not None:
                rates[b], builds[b] = r, bs
    entry["rays_per_s"] = rates
    be = {}
    for a, b in (
        ("trbvh", "lbvh"),
        ("trbvh+split", "lbvh"),
        ("trbvh", "mitsuba"),
        ("trbvh+split", "mitsuba"),
        ("trbvh+split", "trbvh"),
    ):
        if a in rates and b in rates:
            be[f"{a} vs {b}"] = metrics.break_even(builds[a], rates[a], builds[b], rates[b])
    entry["break_even_rays"] = be


def corpus_checks(results: dict) -> dict[str, Any]:
    """The issue's quality targets, evaluated over all scenes with the numbers present."""
    out: dict[str, Any] = {}
    scenes = results["scenes"]

    def val(e: dict, b: str, *path: str) -> float | None:
        x: Any = e.get("builders", {}).get(b, {})
        for p in path:
            if not isinstance(x, dict) or p not in x:
                return None
            x = x[p]
        return float(x) if isinstance(x, (int, float)) else None

    pairs = [
        (val(e, "trbvh", "build", "sah_layout"), val(e, "sweep", "build", "sah_layout"))
        for e in scenes
    ]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
    if pairs:
        ratios = [a / b for a, b in pairs]
        out["trbvh_sah_le_sweep"] = f"{sum(r <= 1.0 for r in ratios)}/{len(ratios)}"
        out["trbvh_sah_max_excess_pct"] = 100 * (max(ratios) - 1)
    npt = "traversal", "primary", "nodes_plus_tris", "mean"
    per = [
        (e["name"], val(e, "trbvh+split", *npt), val(e, "sweep", *npt), val(e, "embree-high", *npt))
        for e in scenes
    ]
    split_on = [
        p
        for p, e in zip(per, scenes, strict=True)
        if (
            e["builders"].get("trbvh+split", {}).get("build", {}).get("references", 0)
            > e["triangles"]
        )
    ]
    sv = [(n, a, b) for n, a, b, _ in split_on if a is not None and b is not None]
    if sv:
        out["split_scenes_le_sweep_primary"] = f"{sum(a <= b for _, a, b in sv)}/{len(sv)}"
    ev = [(a, c) for _, a, _, c in per if a is not None and c is not None]
    if ev:
        out["split_vs_embree_high_primary_avg_pct"] = 100 * (
            np.mean([a for a, _ in ev]) / np.mean([c for _, c in ev]) - 1
        )
    # The paper's headline (">90% of SBVH ray tracing performance, averaged over 20
    # scenes"), with work as the machine-independent proxy for performance: per scene
    # embree-high's (SBVH-like) nodes + triangles per ray over ours, averaged.
    for ray in ("primary", "diffuse"):
        path = "traversal", ray, "nodes_plus_tris", "mean"
        for b in ("trbvh", "trbvh+split"):
            r = [(val(e, "embree-high", *path), val(e, b, *path)) for e in scenes]
            r = [h / o for h, o in r if h is not None and o]
            if r:
                out[f"{b}_perf_vs_embree_high_{ray}_pct"] = 100 * float(np.mean(r))
    ratios = []
    for e in scenes:
        tte = e.get("time_to_error", {})
        if "trbvh" in tte and "mitsuba" in tte:
            for lv in tte["mitsuba"]:
                a, b = tte["trbvh"].get(lv), tte["mitsuba"].get(lv)
                if a and b:
                    ratios.append(a / b)
    if ratios:
        out["time_to_error_trbvh_over_mitsuba_geomean"] = float(np.exp(np.mean(np.log(ratios))))
    return out


# ---------------------------------------------------------------------------- summary.md


def _f(x: Any, spec: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(x, spec)


def _cached(scenes: list) -> str:
    """Say how much of a run was read from the cache: its wall time is not the work's."""
    hit = sum(e.get("cached_builders", 0) for e in scenes)
    total = sum(len(e.get("builders", {})) for e in scenes)
    return (
        f" ({hit} of {total} builder results read from the cache of an earlier run)" if hit else ""
    )


def _builders(results: dict) -> list[str]:
    seen = {b for e in results["scenes"] for b in e.get("builders", {})}
    return [b for b in ORDER if b in seen]


def _cell(e: dict, b: str, *path: str, spec: str = ".3g") -> str:
    x: Any = e.get("builders", {}).get(b)
    if x is None:
        return ""
    if "skipped" in x:
        return "skip"
    for p in path:
        if not isinstance(x, dict) or p not in x:
            return "—"
        x = x[p]
    return _f(x, spec)


def summary_md(results: dict) -> str:
    bs = _builders(results)
    scenes = results["scenes"]
    st = results["settings"]
    lines = [
        "# trbvh eval summary",
        "",
        f"Command: `{results.get('command') or 'trbvh eval'}`; settings: res "
        f"{st['res'][0]}x{st['res'][1]}, spp 1..{st['spp_max']}, reference {st['ref_spp']} spp "
        f"(Mitsuba `path`), {st['rays']} rays per traversal set; wall time "
        f"{_f(results.get('wall_s'), '.1f')} s on {results['machine']['cpus']} CPUs"
        f"{' (' + results['machine']['cpu'] + ')' if 'cpu' in results['machine'] else ''}"
        f"{_cached(scenes)}.",
        "",
    ]

    def table(title: str, path: tuple, spec: str, only: list[str] | None = None) -> None:
        cols = [b for b in bs if only is None or b in only]
        lines.append(f"**{title}**")
        lines.append("")
        lines.append("| scene | triangles | " + " | ".join(cols) + " |")
        lines.append("|---|---:|" + "---:|" * len(cols))
        for e in scenes:
            cells = [_cell(e, b, *path, spec=spec) for b in cols]
            lines.append(f"| {e['name']} | {e['triangles']:,} | " + " | ".join(cells) + " |")
        lines.append("")

    table("Build ms", ("build", "build_ms"), ".0f")
    counted = [b for b in bs if b != "mitsuba"]
    table("SAH (Ci=1.2, Ct=1.0, normalised by root area)", ("build", "sah_layout"), ".2f", counted)
    table(
        "Primary rays: mean nodes + triangle tests per ray",
        ("traversal", "primary", "nodes_plus_tris", "mean"),
        ".1f",
        counted,
    )
    table(
        "Diffuse rays: mean nodes + triangle tests per ray",
        ("traversal", "diffuse", "nodes_plus_tris", "mean"),
        ".1f",
        counted,
    )
    table(
        "Diffuse rays: Mrays/s (our kernel; Mitsuba = Embree)",
        ("traversal", "diffuse", "mrays_s"),
        ".2f",
    )

    lines.append("**Time to error (s, build + render) and break-even rays per frame**")
    lines.append("")
    lines.append(
        "| scene | level | "
        + " | ".join(f"{a} s" for a in _render_accels(results))
        + " | trbvh/mitsuba | break-even trbvh vs lbvh | trbvh vs mitsuba |"
    )
    lines.append("|---|---|" + "---:|" * (len(_render_accels(results)) + 3))
    for e in scenes:
        tte = e.get("time_to_error", {})
        be = e.get("break_even_rays", {})
        for lv in e.get("error_levels", {}):
            ts = [tte.get(a, {}).get(lv) for a in _render_accels(results)]
            a, b = tte.get("trbvh", {}).get(lv), tte.get("mitsuba", {}).get(lv)
            ratio = a / b if a and b else None
            lines.append(
                f"| {e['name']} | relMSE {e['error_levels'][lv]:.3g} ({lv}) | "
                + " | ".join(_f(t) for t in ts)
                + f" | {_f(ratio)} | {_be(be.get('trbvh vs lbvh'))} | "
                f"{_be(be.get('trbvh vs mitsuba'))} |"
            )
    lines.append("")
    checks = corpus_checks(results)
    if checks:
        lines.append("**Targets**")
        lines.append("")
        for k, v in checks.items():
            lines.append(f"- {k}: {_f(v, '.3g') if isinstance(v, float) else v}")
        lines.append("")
    lines.append(
        "Build times of `sweep` (numpy) and `embree-*` (Python callbacks) measure reference "
        "code, not those algorithms' speed; `mitsuba` is Mitsuba's Embree build of the same "
        "triangles. Break-even: rays per frame above which the first builder's total time "
        "(build + rays / rate) is lower; 0 = always, — = never."
    )
    return "\n".join(lines) + "\n"


def _be(x: float | None) -> str:
    if x is None:
        return "never"
    return "always" if x == 0 else f"{x:.3g}"


def _render_accels(results: dict) -> list[str]:
    seen = {a for e in results["scenes"] for a in e.get("renders", {})}
    return [a for a in ORDER if a in seen]


# ---------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def _no_minor_labels(ax: Any) -> None:
    """Log axes spanning less than a decade label every minor tick; keep only majors."""
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_error_time(entry: dict, key: str = "relmse") -> bytes | None:
    renders = entry.get("renders", {})
    if not renders:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 3.4))
    for accel, rows in renders.items():
        t = [r["wall_s"] for r in rows]
        e = [max(r[key], 1e-12) for r in rows]
        ax.loglog(t, e, "o-", label=accel)
    _no_minor_labels(ax)
    ax.set_xlabel("wall time: build + render (s)")
    ax.set_ylabel("relMSE" if key == "relmse" else "mean CIEDE2000")
    ax.set_title(f"{entry['name']}: error vs time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def plot_throughput(entry: dict) -> bytes | None:
    rates = entry.get("rays_per_s", {})
    if not rates:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 3.4))
    for b in ORDER:
        if b in rates:
            bs = entry["builders"][b]["build"]["build_ms"] / 1e3
            ax.semilogx(
                RAYS_AXIS, metrics.effective_throughput(bs, rates[b], RAYS_AXIS) / 1e6, label=b
            )
    ax.set_xlabel("rays per frame")
    ax.set_ylabel("effective Mrays/s (incl. build)")
    ax.set_title(f"{entry['name']}: build vs trace")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def plot_ratios(rows: list[dict], title: str, target: float = 0.5, stretch: float = 1.0) -> bytes:
    """``bench-trace``'s rows as a bar chart of our rays/s over Mitsuba's (closest and any
    hit, one pair of bars per scene and ray set), on a log axis so that 0.5x and 2x sit
    the same distance from parity, with the issue's ``target`` and ``stretch`` lines."""
    if not rows:
        raise ValueError("plot_ratios needs at least one bench-trace row")
    plt = _plt()
    labels = [f"{r['scene']} / {r['set']}" for r in rows]
    y = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(6.4, 0.32 * len(rows) + 1.4))
    for k, (key, name) in enumerate((("ratio_c", "closest hit"), ("ratio_a", "any hit"))):
        vals = [r[key] for r in rows]
        ax.barh(y + (k - 0.5) * 0.38, vals, height=0.36, label=name)
    ax.set_xscale("log")
    ax.axvline(target, color="k", ls="--", lw=1, label=f"target {target:g}x")
    ax.axvline(stretch, color="k", ls=":", lw=1, label=f"stretch {stretch:g}x")
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()  # the table's order, top to bottom
    lo = min(min(r["ratio_c"], r["ratio_a"]) for r in rows)
    hi = max(max(r["ratio_c"], r["ratio_a"]) for r in rows)
    ax.set_xlim(min(0.1, lo / 1.3), max(2.0, hi * 1.3))
    ticks = [t for t in (0.1, 0.2, 0.5, 1.0, 2.0, 4.0) if ax.get_xlim()[0] <= t]
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    _no_minor_labels(ax)
    ax.set_xlabel("our rays/s / Mitsuba's (Embree), same rays, same process")
    ax.set_title(title, fontsize=9)
    ax.grid(True, axis="x", which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def plot_corpus_error_time(results: dict) -> bytes | None:
    """All scenes on one log-log plot: time normalised by Mitsuba's at spp 1, per accel."""
    scenes = [e for e in results["scenes"] if e.get("renders")]
    if not scenes:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    colours = {}
    for e in scenes:
        for accel, rows in e["renders"].items():
            c = colours.setdefault(accel, f"C{len(colours)}")
            ax.loglog(
                [r["wall_s"] for r in rows],
                [max(r["relmse"], 1e-12) for r in rows],
                "-",
                color=c,
                alpha=0.6,
                label=accel if accel not in ax.get_legend_handles_labels()[1] else None,
            )
    _no_minor_labels(ax)
    ax.set_xlabel("wall time: build + render (s)")
    ax.set_ylabel("relMSE")
    ax.set_title("error vs time, all scenes")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _image_png(path: Path, kind: str, vmax: float | None = None) -> bytes | None:
    """PNG preview: 'render' tonemapped sRGB, 'diff' luminance in magma, 'heat' channel 0
    (nodes per primary ray) in viridis."""
    from .images import read_exr, tonemap

    if not path.exists():
        return None
    img = read_exr(path)
    plt = _plt()
    if kind == "render":
        arr = (255 * tonemap(img)).astype(np.uint8)
        if arr.shape[-1] == 1:
            arr = np.repeat(arr, 3, -1)
        buf = io.BytesIO()
        plt.imsave(buf, arr, format="png")
        return buf.getvalue()
    x = img[..., 0] if kind == "heat" else img.mean(-1)
    buf = io.BytesIO()
    plt.imsave(
        buf,
        x,
        cmap="viridis" if kind == "heat" else "magma",
        vmin=0,
        vmax=vmax if vmax else max(float(x.max()), 1e-9),
        format="png",
    )
    return buf.getvalue()


def _b64(png: bytes | None, title: str, width: int = 192) -> str:
    if png is None:
        return ""
    data = base64.b64encode(png).decode()
    return (
        f'<figure><img width="{width}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(title)}</figcaption></figure>"
    )


# ---------------------------------------------------------------------------- html


def _md_table_to_html(md: str) -> str:
    """The summary's Markdown tables as HTML (the page shows the same numbers)."""
    out, rows = [], []

    def flush() -> None:
        if rows:
            head, body = rows[0], rows[2:]
            out.append(
                "<table><tr>"
                + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                + "</tr>"
                + "".join(
                    "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                    for r in body
                )
                + "</table>"
            )
            rows.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
            continue
        flush()
        if line.startswith("# "):
            out.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("**") and line.endswith("**"):
            out.append(f"<h3>{html.escape(line.strip('*'))}</h3>")
        elif line.startswith("- "):
            out.append(f"<li>{html.escape(line[2:])}</li>")
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(out)


def report_html(results: dict, out: Path) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>trbvh eval</title><style>",
        "body{font-family:sans-serif;max-width:1400px;margin:auto;padding:1em}",
        "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;"
        "padding:2px 6px;text-align:right;font-size:13px}figure{display:inline-block;"
        "margin:4px;text-align:center;font-size:12px}img{image-rendering:pixelated}",
        "</style></head><body>",
        _md_table_to_html(summary_md(results)),
        _b64(plot_corpus_error_time(results), "error vs time, all scenes", 480),
    ]
    for e in results["scenes"]:
        parts.append(f"<h2>{html.escape(e['name'])}</h2>")
        parts.append(
            f"<p>{e['triangles']:,} triangles, {e.get('analytic_shapes', 0)} analytic "
            f"shapes; {_f(e.get('scene_wall_s'), '.1f')} s.</p>"
        )
        parts.append(_builder_table(e))
        parts.append(_b64(plot_error_time(e), "relMSE vs time", 360))
        parts.append(_b64(plot_error_time(e, "ciede2000"), "CIEDE2000 vs time", 360))
        parts.append(_b64(plot_throughput(e), "effective throughput", 360))
        if e.get("break_even_rays"):
            parts.append(
                "<p>Break-even rays per frame: "
                + html.escape(", ".join(f"{k}: {_be(v)}" for k, v in e["break_even_rays"].items()))
                + "</p>"
            )
        if e.get("same_seed_agreement"):
            parts.append(
                "<p>Same seed, same estimator, ours vs Mitsuba: "
                + html.escape(json.dumps(e["same_seed_agreement"]))
                + "</p>"
            )
        files = e.get("files", {})
        imgs = []
        for k, rel in files.items():
            if k == "reference" or k.startswith("render/"):
                imgs.append(_b64(_image_png(out / rel, "render"), k))
        for k, rel in files.items():
            if k.startswith("diff/"):
                imgs.append(_b64(_image_png(out / rel, "diff"), k))
        heat = {k: out / rel for k, rel in files.items() if k.startswith("heatmap/")}
        vmax = 0.0
        from .images import read_exr

        for p in heat.values():
            vmax = max(vmax, float(read_exr(p)[..., 0].max()))
        for k, p in heat.items():
            imgs.append(_b64(_image_png(p, "heat", vmax), f"{k} (nodes/ray, max {vmax:.0f})"))
        parts.append("<div>" + "".join(imgs) + "</div>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _builder_table(e: dict) -> str:
    cols = [
        "build ms",
        "stages ms",
        "SAH",
        "nodes",
        "leaves",
        "refs",
        "prim nodes mean/p99",
        "prim tris mean/p99",
        "diff nodes mean/p99",
        "diff tris mean/p99",
        "prim Mrays/s",
        "diff Mrays/s",
    ]
    rows = []
    for b in ORDER:
        rec = e.get("builders", {}).get(b)
        if rec is None:
            continue
        if "skipped" in rec:
            rows.append(
                f"<tr><td>{b}</td><td colspan='{len(cols)}'>skipped: "
                f"{html.escape(rec['skipped'])}</td></tr>"
            )
            continue
        bd, tr = rec.get("build", {}), rec.get("traversal", {})

        def mp(k: str, c: str, tr: dict = tr) -> str:
            x = tr.get(k, {}).get(c)
            return f"{x['mean']:.1f} / {x['p99']:.0f}" if x else "—"

        stages = ", ".join(f"{k} {v:.0f}" for k, v in bd.get("stages_ms", {}).items())
        cells = [
            _f(bd.get("build_ms"), ".1f"),
            stages,
            _f(bd.get("sah_layout"), ".2f"),
            _f(bd.get("nodes"), "d"),
            _f(bd.get("leaves"), "d"),
            _f(bd.get("references"), "d"),
            mp("primary", "nodes"),
            mp("primary", "tris"),
            mp("diffuse", "nodes"),
            mp("diffuse", "tris"),
            _f(tr.get("primary", {}).get("mrays_s"), ".2f"),
            _f(tr.get("diffuse", {}).get("mrays_s"), ".2f"),
        ]
        rows.append(
            f"<tr><td>{b}</td>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>"
        )
    return (
        "<table><tr><th>builder</th>"
        + "".join(f"<th>{c}</th>" for c in cols)
        + "</tr>"
        + "".join(rows)
        + "</table>"
    )


def write_all(results: dict, out: Path) -> None:
    """results.json, summary.md, report.html and error_vs_time.png (the corpus plot, for
    pages that cannot embed the HTML) in ``out``."""
    from .cmd_eval import _json_default

    out.mkdir(parents=True, exist_ok=True)
    results = dict(results)
    results["targets"] = corpus_checks(results)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "summary.md").write_text(summary_md(results))
    (out / "report.html").write_text(report_html(results, out))
    png = plot_corpus_error_time(results)
    if png is not None:
        (out / "error_vs_time.png").write_bytes(png)
