"""``trbvh eval`` (harness, cache, report) and ``trbvh compare --baseline`` (regressions),
on the built-in Cornell box at tiny settings, plus the metrics' formulas."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from trbvh.eval import metrics
from trbvh.eval.cli import main

TINY = [
    "builtin:cornell-box",
    "--res",
    "8",
    "8",
    "--spp-max",
    "2",
    "--ref-spp",
    "8",
    "--rays",
    "256",
    "--repeat",
    "1",
    "--quiet",
    "--builders",
    "lbvh,trbvh,sweep,embree-medium,mitsuba",
    "--render",
    "trbvh,mitsuba",
]


# ---------------------------------------------------------------------------- metrics


def test_rel_mse_and_counts() -> None:
    ref = np.ones((2, 2, 3))
    assert metrics.rel_mse(ref, ref) == 0.0
    assert metrics.rel_mse(2 * ref, ref) == pytest.approx(1 / (1 + metrics.REL_EPS))
    s = metrics.count_stats(np.arange(101))
    assert s == {"mean": 50.0, "p99": 99.0}
    assert metrics.count_stats(np.zeros(0)) == {"mean": 0.0, "p99": 0.0}


def test_time_to_error_interpolates_log_log() -> None:
    t, e = [1.0, 10.0], [1.0, 0.01]
    assert metrics.time_to_error(t, e, 0.1) == pytest.approx(math.sqrt(10))
    assert metrics.time_to_error(t, e, 2.0) == 1.0  # already below at the first point
    assert metrics.time_to_error(t, e, 1e-3) is None  # never reached


def test_break_even() -> None:
    # A: 1 s build, 2 rays/s; B: 0 s build, 1 ray/s -> equal at R = 1 / (1 - 1/2) = 2.
    assert metrics.break_even(1.0, 2.0, 0.0, 1.0) == pytest.approx(2.0)
    assert metrics.break_even(0.0, 2.0, 1.0, 1.0) == 0.0  # A better everywhere
    assert metrics.break_even(1.0, 1.0, 0.0, 2.0) is None  # A never wins
    r = np.array([1e3, 1e9])
    eff = metrics.effective_throughput(1.0, 1e6, r)
    assert eff[0] < 1e3 and eff[1] == pytest.approx(1e6, rel=1e-2)


# ---------------------------------------------------------------------------- harness


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval")
    assert main(["eval", *TINY, "--out", str(out)]) == 0
    return out


def test_eval_writes_report(tiny_run: Path) -> None:
    out = tiny_run
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html
    summary = (out / "summary.md").read_text()
    assert "| cornell-box |" in summary and "Build ms" in summary
    res = json.loads((out / "results.json").read_text())
    from trbvh.eval import machine

    assert res["machine"] == machine.record()  # one source for the machine facts
    assert f"CPUs ({machine.cpu_name()})" in summary
    (scene,) = res["scenes"]
    assert scene["name"] == "cornell-box" and scene["triangles"] > 0
    for b in ("lbvh", "trbvh", "sweep"):
        rec = scene["builders"][b]
        assert rec["build"]["sah_layout"] > 0
        assert rec["traversal"]["primary"]["nodes"]["mean"] > 0
        assert rec["traversal"]["diffuse"]["rays"] > 0
    assert "mrays_s" in scene["builders"]["mitsuba"]["traversal"]["primary"]
    assert [r["spp"] for r in scene["renders"]["trbvh"]] == [1, 2]
    assert all(r["wall_s"] >= r["render_s"] > 0 for r in scene["renders"]["trbvh"])
    # Same integrator and seed through both accels: the images agree.
    assert scene["same_seed_agreement"]["trbvh"]["frac_within_1e-3"] > 0.95
    assert (out / "cornell-box" / "heatmaps" / "trbvh_8x8.exr").exists()


def test_eval_cache_skips_work(tiny_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from trbvh.eval import cmd_eval

    def boom(*a: object, **k: object) -> None:
        raise AssertionError("recomputed a cached step")

    monkeypatch.setattr(cmd_eval, "build_one", boom)
    monkeypatch.setattr(cmd_eval, "render_timed", boom)
    monkeypatch.setattr(cmd_eval, "trace_counts", boom)
    before = json.loads((tiny_run / "results.json").read_text())
    assert main(["eval", *TINY, "--out", str(tiny_run)]) == 0
    after = json.loads((tiny_run / "results.json").read_text())
    assert after["scenes"][0]["builders"] == before["scenes"][0]["builders"]
    # the summary says its wall time is that of a cached re-run
    assert "builder results read from the cache" in (tiny_run / "summary.md").read_text()


def test_compare_baseline_detects_drift(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    import shutil

    from trbvh.eval.images import read_exr, write_exr

    base = tmp_path / "base"
    shutil.copytree(tiny_run, base)
    # Inject an image drift (the saved trbvh render brighter) and a count regression
    # (the saved lbvh primary count lower than what the code now produces).
    img = base / "cornell-box" / "renders" / "trbvh_8x8_2spp.exr"
    write_exr(img, 1.5 * read_exr(img) + 0.05)
    res = json.loads((base / "results.json").read_text())
    tr = res["scenes"][0]["builders"]["lbvh"]["traversal"]["primary"]["nodes_plus_tris"]
    tr["mean"] *= 0.5
    (base / "results.json").write_text(json.dumps(res))
    rc = main(["compare", "--baseline", str(base), "--out", str(tmp_path / "rerun")])
    text = capsys.readouterr().out
    assert rc == 1
    assert "FAIL" in text and "render/trbvh" in text and "lbvh: primary" in text
    rows = json.loads((tmp_path / "rerun" / "regression.json").read_text())["checks"]
    # Everything not tampered with passes: the re-run reproduces the saved run.
    bad = {r["check"] for r in rows if r["status"] == "FAIL"}
    assert bad == {
        "render/trbvh: mean CIEDE2000",
        "render/trbvh: relMSE",
        "lbvh: primary nodes+tris/ray",
    }


def test_eval_rejects_unknown_builder(tmp_path: Path) -> None:
    assert main(["eval", "--out", str(tmp_path), "--builders", "nope"]) == 2


def test_corpus_checks_perf_vs_sbvh_like() -> None:
    """Performance relative to embree-high (the paper's "% of SBVH"), with work as the
    proxy: the per-scene mean of embree-high's nodes+tris per ray over ours."""
    from trbvh.eval.report import corpus_checks

    def scene(ours: float, sbvh: float) -> dict:
        def work(x: float) -> dict:
            return {"traversal": {"primary": {"nodes_plus_tris": {"mean": x}}}}

        return {
            "name": "s",
            "triangles": 1,
            "builders": {"trbvh": work(ours), "embree-high": work(sbvh)},
        }

    no_sbvh = scene(5.0, 1.0)
    del no_sbvh["builders"]["embree-high"]  # skipped builders leave the average
    out = corpus_checks({"scenes": [scene(20.0, 18.0), scene(10.0, 11.0), no_sbvh]})
    assert out["trbvh_perf_vs_embree_high_primary_pct"] == pytest.approx(100 * (0.9 + 1.1) / 2)
    assert "trbvh+split_perf_vs_embree_high_primary_pct" not in out  # not measured
    assert "trbvh_perf_vs_embree_high_diffuse_pct" not in out
