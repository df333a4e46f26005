"""Mitsuba adapter: scene triangles, accel queries, integrators, CLI commands."""

from __future__ import annotations

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import trbvh.plugin  # noqa: F401  (variant + integrators; conftest set up libLLVM)
from conftest import shared_scenes_dir
from oracle_bvh import median_split_bvh
from trbvh.eval import cli, machine
from trbvh.eval.images import frac_within, read_exr, write_exr
from trbvh.plugin.accel import MitsubaAccel, TrbvhAccel, make_accel
from trbvh.plugin.integrators import set_accel
from trbvh.plugin.triangles import load_triangles, scene_triangles


def _has_builder() -> bool:
    try:
        import trbvh.drjit_kernels.build  # noqa: F401
    except ImportError:
        return False
    return True


needs_builder = pytest.mark.skipif(not _has_builder(), reason="drjit_kernels.build missing")


def small_cornell(extra: dict | None = None, res: int = 32) -> mi.Scene:
    d = mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = res
    d.update(extra or {})
    return mi.load_dict(d)


def random_rays(n: int, seed: int = 0) -> mi.Ray3f:
    rng = np.random.default_rng(seed)
    o = rng.uniform(-0.9, 0.9, (3, n)).astype(np.float32)
    d = rng.normal(size=(3, n))
    d = (d / np.linalg.norm(d, axis=0)).astype(np.float32)
    return mi.Ray3f(mi.Point3f(*map(mi.Float, o)), mi.Vector3f(*map(mi.Float, d)))


def render(scene, accel: str, spp: int = 4, seed: int = 1) -> np.ndarray:
    integ = mi.load_dict({"type": "trbvh_path", "accel": accel, "max_depth": 6})
    return np.array(mi.render(scene, integrator=integ, spp=spp, seed=seed))


def test_cornell_trbvh_matches_mitsuba_accel():
    scene = small_cornell()
    set_accel(scene, TrbvhAccel(scene, builder=median_split_bvh))
    ours, theirs = render(scene, "trbvh"), render(scene, "mitsuba")
    assert frac_within(ours, theirs) >= 0.999
    assert ours.mean() > 0.01


def test_mitsuba_accel_matches_builtin_path_integrator():
    scene = small_cornell()
    ref = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 6}), spp=4, seed=1)
    assert frac_within(render(scene, "mitsuba"), np.array(ref)) >= 0.999


DISK_TO_WORLD = mi.ScalarTransform4f().translate([-0.4, 0.2, 0.1]).rotate([1, 0, 0], 30)
ANALYTIC = {
    "ball": {"type": "sphere", "center": [0.3, -0.5, 0.2], "radius": 0.3},
    "disc": {"type": "disk", "to_world": DISK_TO_WORLD},
    "can": {"type": "cylinder", "radius": 0.15, "p0": [-0.5, -1, -0.5], "p1": [-0.5, -0.4, -0.5]},
}


def test_mesh_plus_analytic_shapes_match_scene_queries():
    scene = small_cornell(ANALYTIC)
    acc, ref = TrbvhAccel(scene, builder=median_split_bvh), MitsubaAccel(scene)
    assert sorted(a.kind for a in acc.triangles.analytic) == ["cylinder", "disk", "sphere"]
    ray = random_rays(20000)
    sa, sb = acc.ray_intersect(ray), ref.ray_intersect(ray)
    ta, tb = sa.t.numpy(), sb.t.numpy()
    assert np.array_equal(np.isfinite(ta), np.isfinite(tb))
    m = np.isfinite(tb)
    assert np.allclose(ta[m], tb[m], rtol=1e-4, atol=1e-5)
    same = (sa.shape == sb.shape).numpy()
    assert same.mean() > 0.999
    ok = m & same
    for field in ("p", "n", "uv"):
        diff = np.abs(getattr(sa, field).numpy() - getattr(sb, field).numpy())[:, ok]
        assert (diff.max(0) < 1e-3).mean() > 0.999, field
    short = mi.Ray3f(ray, 0.4)
    assert (acc.ray_test(short).numpy() == ref.ray_test(short).numpy()).mean() > 0.999


def test_mesh_plus_sphere_render_matches():
    scene = small_cornell({"ball": ANALYTIC["ball"]})
    set_accel(scene, TrbvhAccel(scene, builder=median_split_bvh))
    assert frac_within(render(scene, "trbvh"), render(scene, "mitsuba")) >= 0.999


def test_stats_integrator_channels():
    scene = small_cornell()
    set_accel(scene, TrbvhAccel(scene, builder=median_split_bvh))
    img = np.array(mi.render(scene, integrator=mi.load_dict({"type": "trbvh_stats"}), spp=1))
    assert img[..., 0].mean() >= 1 and img[..., 1].mean() >= 1 and (img[..., 2] == 0).all()


def test_unsupported_shape_names_id_and_type(tmp_path):
    curve = tmp_path / "c.txt"
    curve.write_text("0 0 0 0.1\n0 1 0 0.1\n0 2 0 0.1\n")
    scene = mi.load_dict({"type": "scene", "hair": {"type": "linearcurve", "filename": str(curve)},
                          "m": {"type": "rectangle"}})  # fmt: skip
    with pytest.raises(ValueError, match=r"'hair'.*LinearCurve"):
        scene_triangles(scene)
    with pytest.raises(ValueError, match="unknown accel"):
        make_accel(scene, "optix")


def test_empty_scene_is_rejected():
    with pytest.raises(ValueError, match="no shapes"):
        scene_triangles(mi.load_dict({"type": "scene"}))


def write_ply(path, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 300
    c = rng.uniform(-1, 1, (n, 1, 3))
    pos = (c + rng.normal(0, 0.15, (n, 3, 3))).reshape(-1, 3).astype(np.float32)
    mesh = mi.Mesh("soup", 3 * n, n)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(pos.reshape(-1))
    params["faces"] = mi.UInt32(np.arange(3 * n, dtype=np.uint32))
    params.update()
    mesh.write_ply(str(path))
    return pos, np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)


def test_load_triangles_ply_keeps_face_order(tmp_path):
    pos, idx = write_ply(tmp_path / "m.ply")
    st = load_triangles(tmp_path / "m.ply")
    assert np.allclose(st.positions[st.indices], pos[idx])
    assert (st.shape_index == 0).all() and np.array_equal(st.prim_index, np.arange(len(idx)))
    with pytest.raises(FileNotFoundError):
        load_triangles(tmp_path / "missing.ply")


@needs_builder
def test_trace_cli_on_ply(tmp_path, capsys):
    from oracle_bvh import brute_force

    pos, idx = write_ply(tmp_path / "m.ply")
    rng = np.random.default_rng(3)
    o = rng.uniform(-2, 2, (500, 3))
    d = rng.normal(size=(500, 3))
    rays = np.c_[o, d, np.zeros(500), np.full(500, np.inf)].astype(np.float32)
    np.save(tmp_path / "r.npy", rays)
    args = ["trace", str(tmp_path / "m.ply"), "--rays", str(tmp_path / "r.npy"),
            "--out", str(tmp_path / "h.npz"), "--vs-mitsuba", "--counters", "--json",
            "--repeat", "1"]  # fmt: skip
    assert cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["hit_agreement"] > 0.99 and report["mrays_ours"] > 0
    hits = np.load(tmp_path / "h.npz")
    t_ref, p_ref = brute_force(pos, idx, rays)
    assert np.array_equal(np.isfinite(hits["t"]), np.isfinite(t_ref))
    assert (hits["prim"] == p_ref).mean() > 0.99 and hits["prim"].dtype == np.int64
    assert {"u", "v", "nodes", "tris"} <= set(hits.files)
    args[args.index("--vs-mitsuba")] = "--any-hit"
    assert cli.main(args) == 0
    assert np.array_equal(np.load(tmp_path / "h.npz")["hit"], np.isfinite(t_ref))


@needs_builder
@pytest.mark.parametrize("width", ["0", "4"])
def test_trace_cli_random_rays_agree_with_mitsuba(tmp_path, capsys, width):
    write_ply(tmp_path / "m.ply")
    args = ["trace", str(tmp_path / "m.ply"), "--rays", "random:2000", "--out",
            str(tmp_path / "h.npz"), "--vs-mitsuba", "--json", "--repeat", "1",
            "--width", width]  # fmt: skip
    assert cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rays"] == 2000 and report["hit_agreement"] >= 0.999
    assert report["t_rel_err_frac_1e-4"] <= 0.01


def test_bench_split_on_builtin_scenes(capsys):
    assert cli.main(["bench-split", "--rays", "256", "--random-rays", "256"]) == 0
    out = capsys.readouterr().out
    assert "| cornell-box |" in out and "| terrain-spheres |" in out
    row = next(r for r in out.splitlines() if r.startswith("| cornell-box |"))
    assert len(row.strip("|").split("|")) == 13  # incl. the random-ray columns


def test_bench_build_reports_first_and_best_builds(capsys):
    assert cli.main(["bench-build", "--repeat", "2"]) == 0
    out = capsys.readouterr().out
    assert "| ours ms | ours first ms |" in out
    row = next(r for r in out.splitlines() if r.startswith("| terrain-spheres |"))
    best, first = (float(x) for x in row.strip("|").split("|")[2:4])
    assert 0 < best <= first
    assert machine.describe() in out  # the table says which CPU made it


def test_machine_cpu_name(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B45\n")
    assert machine.cpu_name(info) == "AMD EPYC 9B45"
    info.write_text("processor\t: 0\nmodel name\t:\n")  # empty: fall back, never ""
    assert machine.cpu_name(info) and machine.cpu_name(info) != "AMD EPYC 9B45"
    assert machine.cpu_name(tmp_path / "missing")


def test_trace_cli_bad_input(tmp_path):
    write_ply(tmp_path / "m.ply")
    rays = np.zeros((4, 8), np.float32)
    rays[:, 3] = 1
    rays[0, 0] = np.nan
    np.save(tmp_path / "r.npy", rays)
    base = ["trace", str(tmp_path / "m.ply"), "--out", str(tmp_path / "h.npz"), "--rays"]
    assert cli.main(base + [str(tmp_path / "r.npy")]) == 2
    assert cli.main(base + [str(tmp_path / "nope.npy")]) == 2
    assert not (tmp_path / "h.npz").exists()


def test_exr_roundtrip(tmp_path):
    img = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32)
    write_exr(tmp_path / "a.exr", img)
    assert np.array_equal(read_exr(tmp_path / "a.exr"), img)


SCENE_XML = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="3"/></integrator>
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="64"/><integer name="height" value="64"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="rectangle"><bsdf type="diffuse"/></shape>
  <shape type="sphere"><point name="center" value="0.3, 0.2, 0.5"/>
    <float name="radius" value="0.3"/></shape>
  <emitter type="constant"/>
</scene>
"""


@needs_builder
def test_render_and_compare_cli(tmp_path, capsys):
    xml = tmp_path / "s.xml"
    xml.write_text(SCENE_XML)
    out = tmp_path / "img.exr"
    assert cli.main(["render", str(xml), "--spp", "2", "--res", "16", "12", "--out", str(out)]) == 0
    assert read_exr(out).shape == (12, 16, 3)
    capsys.readouterr()
    args = ["compare", str(xml), "--spp", "2", "--res", "16", "16", "--out", str(tmp_path / "c"),
            "--json"]  # fmt: skip
    assert cli.main(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["frac_within_1e-3"] >= 0.999 and rep["tris_mean"] > 0  # 2 triangles: root is a leaf
    for name in ("ours", "mitsuba", "absdiff", "stats"):
        assert (tmp_path / "c" / f"{name}.exr").is_file()
    assert cli.main(["render", str(tmp_path / "missing.xml"), "--out", str(out)]) == 2
    capsys.readouterr()
    split = ["render", str(xml), "--spp", "2", "--res", "16", "12", "--split", "on", "--json"]
    assert cli.main([*split, "--out", str(tmp_path / "s.exr")]) == 0
    assert json.loads(capsys.readouterr().out)["split"] == "on"
    bad = [*split, "--accel", "mitsuba", "--out", str(tmp_path / "b.exr")]
    assert cli.main(bad) == 2 and not (tmp_path / "b.exr").exists()
    assert "needs accel 'trbvh'" in capsys.readouterr().err


@needs_builder
def test_shared_scene_trace_agrees_with_mitsuba():
    path = shared_scenes_dir() / "bunny" / "scene.xml"
    if not path.is_file():
        pytest.skip("bunny scene missing")
    from trbvh.eval.cmd_render import load_scene

    scene, _, _ = load_scene(str(path), (32, 32))
    acc, ref = make_accel(scene, "trbvh"), MitsubaAccel(scene)
    sensor = scene.sensors()[0]
    idx = dr.arange(mi.UInt32, 32 * 32)
    pos = mi.Point2f((mi.Float(idx % 32) + 0.5) / 32, (mi.Float(idx // 32) + 0.5) / 32)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    ta = acc.ray_intersect_preliminary(mi.Ray3f(ray)).t.numpy()
    tb = ref.ray_intersect_preliminary(mi.Ray3f(ray)).t.numpy()
    assert (np.isfinite(ta) == np.isfinite(tb)).mean() > 0.999


def test_path_integrator_split_option():
    from trbvh.plugin.integrators import get_accel

    scene = small_cornell()
    integ = mi.load_dict({"type": "trbvh_path", "split": "on", "max_depth": 6})
    on = np.array(mi.render(scene, integrator=integ, spp=4, seed=1))
    off = render(scene, "trbvh")
    assert frac_within(on, off) >= 0.999  # same image, another tree
    refs = {s: dr.width(get_accel(scene, "trbvh", s).bvh.ref_tri) for s in ("off", "on")}
    assert refs["on"] > refs["off"]
    with pytest.raises(Exception, match="split must be"):
        mi.load_dict({"type": "trbvh_path", "split": "sometimes"})
    with pytest.raises(Exception, match="needs accel 'trbvh'"):
        mi.load_dict({"type": "trbvh_stats", "accel": "mitsuba", "split": "on"})


@pytest.mark.parametrize("mode", ["1", "auto"])
def test_adapter_persistent_lanes_match_plain_loop(mode, monkeypatch):
    # The Mitsuba (AD) variant's types through the persistent path, incl. analytic shapes
    # merged after the triangle hit and a partly inactive mask.
    from trbvh.drjit_kernels import persistent, traverse

    scene = small_cornell(ANALYTIC)
    acc = TrbvhAccel(scene, builder=median_split_bvh)
    ray = random_rays(5000, seed=3)
    active = mi.Bool(np.random.default_rng(1).uniform(size=5000) > 0.2)
    monkeypatch.setitem(traverse.OPTS, "persistent", "0")
    plain = acc.ray_intersect_preliminary(ray, active)
    want = [plain.t.numpy(), plain.prim_index.numpy(), plain.shape_index.numpy()]
    monkeypatch.setitem(traverse.OPTS, "persistent", mode)
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    assert persistent.use_persistent(acc.bvh, ray.d, False, False)
    got = acc.ray_intersect_preliminary(ray, active)
    have = [got.t.numpy(), got.prim_index.numpy(), got.shape_index.numpy()]
    for a, b in zip(want, have, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("packets", ["2", "auto"])
def test_adapter_packets_match_plain_loop(packets, monkeypatch):
    # Two rays per lane through the adapter: Mitsuba (AD) types, analytic shapes merged
    # after the triangle hit, a partly inactive mask, and camera rays (coherent).
    from trbvh.drjit_kernels import packets as pk
    from trbvh.drjit_kernels import traverse

    scene = small_cornell(ANALYTIC)
    acc = TrbvhAccel(scene, builder=median_split_bvh)
    sensor = scene.sensors()[0]
    u = np.linspace(0.01, 0.99, 70)
    px, py = np.meshgrid(u, u)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px.ravel(), py.ravel()), mi.Point2f(0.5))
    active = mi.Bool(np.random.default_rng(2).uniform(size=dr.width(ray.o)) > 0.2)
    monkeypatch.setitem(traverse.OPTS, "packets", "0")
    plain = acc.ray_intersect_preliminary(ray, active)
    want = [plain.t.numpy(), plain.prim_index.numpy(), plain.shape_index.numpy()]
    occ = acc.ray_test(ray, active).numpy()
    monkeypatch.setitem(traverse.OPTS, "packets", packets)
    monkeypatch.setattr(pk, "MIN_NODES", 1)
    assert pk.use_packets(acc.bvh, ray.d, False, False) == 2
    got = acc.ray_intersect_preliminary(ray, active)
    have = [got.t.numpy(), got.prim_index.numpy(), got.shape_index.numpy()]
    for a, b in zip(want, have, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(occ, acc.ray_test(ray, active).numpy())
    assert np.isfinite(want[0]).mean() > 0.5


def test_gather_bound_counts_the_node_layout_each_loop_reads(monkeypatch):
    """Persistent lanes read the 8-bit nodes under quantised "auto" (7 words per 4-wide
    node), the other loops the float planes (14); "1" (the default) makes every loop
    read 8-bit ones."""
    from trbvh.drjit_kernels import traverse
    from trbvh.eval.cmd_bench_trace import add_bounds, visit_words

    assert visit_words(4, "plain") == 7  # the default
    monkeypatch.setitem(traverse.OPTS, "quantised", "auto")

    assert [visit_words(4, x) for x in ("persistent", "plain", "packets of 2")] == [7, 14, 14]
    assert visit_words(8, "persistent") == 12 and visit_words(2, "persistent") == 7
    row = {"nodes": 10.0, "tris": 4.0, "any_nodes": 5.0, "any_tris": 2.0, "mrays_mi_c": 1.0,
           "mrays_mi_a": 1.0, "loop": "persistent / shared occluders"}  # fmt: skip
    add_bounds([row], 0.25, 4)
    assert row["gathers_c"] == 7 * 10 + 5 * 4 and row["gathers_a"] == 14 * 5 + 5 * 2
    monkeypatch.setitem(traverse.OPTS, "quantised", "0")
    assert visit_words(4, "persistent") == 14


def test_bench_trace_loop_column_follows_the_trip_model(monkeypatch):
    """bench-trace's loop column reports the loops the queries take: with the trip
    sample each query takes of its own rays (``traverse.sampled_loop``), closest and any
    hit alike."""
    from trbvh.drjit_kernels import persistent, traverse, wide
    from trbvh.eval.cmd_bench_trace import _loops

    rng = np.random.default_rng(5)
    pts = rng.random((600, 3)).astype(np.float32)
    wb = wide.collapse(median_split_bvh(pts, np.arange(600).reshape(-1, 3)), 4)
    monkeypatch.setattr(persistent, "MIN_NODES", 1)
    monkeypatch.setitem(traverse.OPTS, "occluders", "0")
    ray = random_rays(4096)
    seen = []
    for trips, want in (((10.1, 0.47), "plain / plain"), ((26.6, 0.26), "persistent / persistent")):
        monkeypatch.setattr(persistent, "trip_sample", lambda *a, t=trips: seen.append(a[-1]) or t)
        assert _loops(wb, ray) == want
    assert seen == [False, True, False, True]


def test_bench_trace_cli_rows(capsys):
    args = ["bench-trace", "cornell-box", "--rays", "2000", "--repeat", "1", "--json"]
    assert cli.main(args) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["set"] for r in rows] == ["primary", "diffuse", "random"]
    for r in rows:
        assert r["hit_agree"] >= 0.999 and r["mrays_ours_c"] > 0 and r["mrays_mi_a"] > 0
        assert 0 < r["simd_eff"] <= 1 and r["nodes"] > 0
        assert r["loop"] == "plain / plain"  # a 36-triangle tree: the plain loops
        # any hit stops at its first hit: on average less work than the closest hit
        assert 0 < r["any_nodes"] <= r["nodes"] and r["any_tris"] <= r["tris"]
        # the gather bound: 7 words per 8-bit 4-wide node visit, 5 per triangle test
        assert r["gathers_c"] == pytest.approx(7 * r["nodes"] + 5 * r["tris"])
        assert r["bound_c"] == pytest.approx(1e3 / (r["gathers_c"] * r["gather_ns"]))
        assert r["bound_ratio_a"] == pytest.approx(r["bound_a"] / r["mrays_mi_a"])
        for q in "ca":  # Mitsuba's anchor: the faster of its two coherent flags
            both = [r[f"mrays_mi_{q}_coh{f}"] for f in (0, 1)]
            assert r[f"mrays_mi_{q}"] == max(both)
            assert r[f"mi_{q}_coherent"] == (both[1] > both[0])
            assert r[f"ratio_{q}"] == pytest.approx(r[f"mrays_ours_{q}"] / max(both))
    from trbvh.eval.cmd_bench_trace import bound_table, table

    assert "| plain / plain |" in table(rows)
    assert bound_table(rows).count("| cornell-box |") == 3
    args = ["bench-trace", "cornell-box", "--rays", "500", "--repeat", "1", "--sets", "random"]
    assert cli.main(args) == 0
    assert machine.describe() in capsys.readouterr().out  # the Markdown footer names the CPU
    assert cli.main([*args, "--coherent", "off", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["mi_c_coherent"] is False and "mrays_mi_c_coh1" not in row


def test_bench_trace_plot(tmp_path, capsys):
    """``--plot`` writes the ratios as a PNG chart beside the table; the chart grows with
    the rows, and no rows is an error, not an empty picture."""
    import matplotlib.image as mpimg
    from trbvh.eval.report import plot_ratios

    out = tmp_path / "sub" / "ratios.png"
    args = ["bench-trace", "cornell-box", "--rays", "500", "--repeat", "1", "--sets", "random"]
    assert cli.main([*args, "--plot", str(out)]) == 0
    assert "| cornell-box |" in capsys.readouterr().out  # the table is still printed
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    row = {"scene": "s", "set": "primary", "ratio_c": 0.3, "ratio_a": 1.4}
    heights = []
    for n in (3, 12):
        path = tmp_path / f"{n}.png"
        path.write_bytes(plot_ratios([row] * n, "title"))
        heights.append(mpimg.imread(path).shape[0])
    assert heights[1] > heights[0]
    with pytest.raises(ValueError, match="at least one"):
        plot_ratios([], "title")


def test_bench_trace_split_traces_the_pre_split_tree(capsys):
    from trbvh.eval import cmd_bench_trace as bt

    args = ["bench-trace", "cornell-box", "--rays", "2000", "--repeat", "1", "--split", "on"]
    assert cli.main([*args, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 3 and all(r["hit_agree"] >= 0.999 for r in rows)
    binary = bt._BVH_CACHE["cornell-box", 0, "on"]
    assert binary.report["split"] == "on"
    assert binary.num_refs > binary.num_triangles  # pieces of split triangles
    assert ("cornell-box", 4, "on") in bt._BVH_CACHE  # the tree traced: its collapse
    assert cli.main(args) == 0
    assert "split: on" in capsys.readouterr().out


def test_bench_levers_cli(capsys):
    args = ["bench-levers", "cornell-box", "", "persistent=1,any_order=near", "quantised=1",
            "--rays", "2000", "--repeat", "1", "--sets", "random", "--clock", "cpu"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    rows = [r for r in out.splitlines() if r.startswith("| cornell-box")]
    assert len(rows) == 3
    assert all(r.rstrip(" |").endswith("| 0") for r in rows)  # every variant: same hits
    assert machine.describe() in out
    from trbvh.drjit_kernels import traverse

    assert traverse.OPTS["persistent"] == "auto"  # switches restored
    assert cli.main(["bench-levers", "cornell-box", "warp=9", "--rays", "100"]) == 2


def test_bench_levers_kernel_clock(capsys):
    """``--clock kernels``: times from the kernel history, the flag restored after."""
    import drjit as dr

    args = ["bench-levers", "cornell-box", "", "root=gather", "--rays", "3000", "--repeat",
            "1", "--sets", "primary", "--clock", "kernels"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    rows = [r.split("|") for r in out.splitlines() if r.startswith("| cornell-box")]
    # Ratios of kernel times: an empty history (0 s) would divide by zero.
    assert len(rows) == 2 and all(0 < float(r[k]) < 1e6 for r in rows for k in (4, 6))
    assert all(r[8].strip() == "0" for r in rows)
    assert "clock: kernels" in out
    assert not dr.flag(dr.JitFlag.KernelHistory)


def test_ray_set_draws_differ_and_repeat():
    """``ray_sets(..., draw)``: another draw is other rays of the same kinds and count
    (but diffuse, whose count follows the primary hits); the same draw, the same rays."""
    import mitsuba as mi
    from trbvh.eval.rays import ray_sets
    from trbvh.eval.scenes import builtin_scenes
    from trbvh.plugin.triangles import scene_triangles

    scene = mi.load_dict(builtin_scenes()["cornell-box"])
    st = scene_triangles(scene)
    a, b, a2 = (ray_sets(scene, st.positions, st.indices, 500, j) for j in (0, 1, 0))
    for s in ("primary", "diffuse", "random"):
        assert np.array_equal(a[s], a2[s])
        assert not np.array_equal(a[s][:100], b[s][:100])
    assert len(a["primary"]) == len(b["primary"]) and len(a["random"]) == len(b["random"])


def test_bench_trace_cpu_clock_times_every_query(capsys, monkeypatch):
    """``--clock cpu``: every timed run (ours and Mitsuba's) reads the CPU clock, and the
    rates are rays per second of it: with a fake clock that moves 0.5 s a reading, each
    query's rate is its ray count / 0.5 s, and the footer names the clock."""
    from trbvh.eval import cmd_bench_trace as bt

    readings = []
    monkeypatch.setitem(bt.CLOCKS, "cpu", lambda: readings.append(0) or 0.5 * len(readings))
    args = ["bench-trace", "cornell-box", "--rays", "300", "--repeat", "2", "--sets", "random"]
    assert cli.main([*args, "--clock", "cpu", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    timed = [
        k for k in row if k.startswith("mrays_ours_") or k.startswith("mrays_mi_") and "_coh" in k
    ]
    assert row["clock"] == "cpu" and len(timed) == 6  # ours and Mitsuba's two flags
    assert len(readings) == 2 * 2 * len(timed)  # two runs of each, two readings a run
    for k in [*timed, "mrays_mi_c", "mrays_mi_a"]:
        assert row[k] == pytest.approx(row["rays"] / 0.5 / 1e6), k
    assert cli.main([*args, "--clock", "cpu"]) == 0
    assert "clock: cpu" in capsys.readouterr().out
    assert bt._cpu_clock() >= 0


def test_bench_levers_cpu_clock_is_bench_traces(capsys, monkeypatch):
    """``bench-levers --clock cpu`` reads ``cmd_bench_trace.CLOCKS["cpu"]`` (one CPU clock
    for both benchmarks): with a fake clock that moves 0.5 s a reading, every timed query
    takes 500 ms."""
    from trbvh.eval import cmd_bench_trace as bt

    readings = []
    monkeypatch.setitem(bt.CLOCKS, "cpu", lambda: readings.append(0) or 0.5 * len(readings))
    args = ["bench-levers", "cornell-box", "--rays", "300", "--repeat", "1", "--sets", "random"]
    assert cli.main([*args, "--clock", "cpu"]) == 0
    (row,) = [x for x in capsys.readouterr().out.splitlines() if x.startswith("| cornell-box")]
    assert row.count("| 500.0 |") == 2 and len(readings) == 2 * (2 + 4)  # ours 2, Mitsuba's 4


@pytest.mark.parametrize("cmd", ["bench-trace", "bench-levers"])
def test_fresh_draws_are_timed_one_per_run(cmd, capsys, monkeypatch):
    """``--fresh``: 1 + repeat draws of the sets (the warm-up's, then one per timed run,
    so the queries see each ray set once), and the footer says so."""
    from trbvh.eval import rays

    seeds = []
    draw = rays.random_rays
    monkeypatch.setattr(
        rays, "random_rays", lambda p, i, n, seed: seeds.append(seed) or draw(p, i, n, seed)
    )
    args = [cmd, "cornell-box", "--rays", "400", "--repeat", "3", "--sets", "random", "--fresh"]
    assert cli.main(args) == 0
    assert "a new draw of rays every" in capsys.readouterr().out
    assert seeds == [2, 5, 8, 11]


def test_fresh_draws_report_the_median_run():
    """On the same rays a query's rate is its best run; on fresh draws the median run, so a
    draw that records or compiles counts as a renderer's frame would pay it; one rule for
    both benchmarks (bench-levers picks among times)."""
    from trbvh.eval.cmd_bench_trace import pick_run

    runs = [10.0, 2.0, 9.0]  # the second run paid a recording
    assert pick_run(runs, fresh=False) == 10.0
    assert pick_run(runs, fresh=True) == 9.0
    assert pick_run([10.0, 2.0, 3.0], fresh=True) == 3.0
    times = [0.1, 0.5, 0.11]  # bench-levers: times, the least the best
    assert pick_run(times, fresh=False, best=min) == 0.1
    assert pick_run(times, fresh=True, best=min) == 0.11


def test_bench_render_cli(capsys, tmp_path):
    """``bench-render``: one row per variant, both accels render the same image (the
    agreement column), the switches restored; a bad switch or film size is an error."""
    from trbvh.drjit_kernels import traverse

    args = ["bench-render", "cornell-box", "--res", "24", "16", "--spp", "2", "--repeat", "1",
            "--variant", "cull=0"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    rows = [r.split("|") for r in out.splitlines() if r.startswith("| cornell-box")]
    assert [r[3].strip() for r in rows] == ["defaults", "cull=0"]
    assert all(r[2].strip() == "24x16, 2 spp" for r in rows)
    assert all(float(r[k]) > 0 for r in rows for k in (4, 5, 6, 7, 8))
    assert all(float(r[10].strip(" %")) >= 99.0 for r in rows)
    assert machine.describe() in out
    assert traverse.OPTS["cull"] == "plain"
    assert cli.main(["bench-render", "cornell-box", "--variant", "warp=9"]) == 2
    assert cli.main(["bench-render", "cornell-box", "--res", "0", "8"]) == 2
    mesh = tmp_path / "tri.obj"  # a mesh alone: no camera or lights to render
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert cli.main(["bench-render", str(mesh)]) == 2
    assert "needs a scene .xml" in capsys.readouterr().err


def test_render_agreement_counts_pixels():
    """bench-render's agreement column is ``images.frac_within``, compare's measure."""
    from trbvh.eval.images import frac_within as agreement

    ref = np.ones((2, 2, 3), dtype=np.float32)
    img = ref.copy()
    img[0, 0, 2] += 2e-3  # one channel of one pixel out of tolerance
    img[1, 1] += 5e-4
    assert agreement(img, ref) == 0.75
    assert agreement(100 * ref + 0.05, 100 * ref) == 1.0  # relative above 1


@needs_builder
def test_persistent_replay_in_a_compressed_loop(monkeypatch):
    """A wavefront path loop (``dr.while_loop(mode="evaluated", compress=True)``) hands
    each bounce fewer rays. Persistent lanes recorded on a batch that filled its size
    class exactly, then replayed on the next, smaller one, returned results at the
    recorded width (a failed ``dr.select`` in ``_preliminary``; ``traverse._batch_key``):
    each bounce's answers are as wide as its rays."""
    from trbvh.drjit_kernels import persistent, traverse
    from trbvh.eval.rays import _mi_ray, ray_set_draws
    from trbvh.plugin.triangles import scene_triangles

    monkeypatch.setitem(traverse.OPTS, "persistent", "1")
    scene = small_cornell()
    st = scene_triangles(scene)
    acc = TrbvhAccel(scene, triangles=st)
    n = 2 << (persistent.full_lanes() - 1).bit_length()  # a power of two, above full lanes
    ray = _mi_ray(ray_set_draws(scene, st.positions, st.indices, n, 1)[0]["random"])
    widths = []

    def body(ray, active, i):
        pi = acc.ray_intersect_preliminary(ray, active)
        widths.append((dr.width(ray.o), dr.width(pi.t)))
        keep = dr.arange(mi.UInt32, dr.width(ray.o)) % 50 != 3  # 2% fewer rays a bounce
        return ray, active & pi.is_valid() & keep, i + 1

    state = (ray, dr.full(mi.Bool, True, n), dr.zeros(mi.UInt32, n))
    dr.while_loop(state, lambda r, a, i: a & (i < 3), body, mode="evaluated", compress=True)
    assert len(widths) == 3 and widths[0] == (n, n)
    assert all(a == b for a, b in widths) and widths[2][0] < widths[1][0] < n


_TAIL_PROBE = """
import trbvh.drjit_kernels  # libLLVM first (drjit_kernels/_libllvm.py)
import drjit as dr
from drjit.llvm import UInt32, Bool

def tail_writes(w):
    tgt = dr.zeros(UInt32, w + 16)
    dr.scatter(tgt, 1, dr.arange(UInt32, w))
    return dr.count(dr.gather(UInt32, tgt, dr.arange(UInt32, 16) + w) != 0)[0]

seen = [tail_writes(683)]
def body(i, alive):
    seen.append(tail_writes(683))
    return i + 1, alive & (i < 1)
state = (UInt32(0), dr.full(Bool, True, 1000))
dr.while_loop(state, lambda i, a: a, body, mode="evaluated", compress=COMPRESS)
print(*seen)
"""


@pytest.mark.parametrize("compress", [False, True])
def test_compressed_loop_tail_lanes(compress):
    """Dr.Jit 1.5.0 (LLVM): a kernel launched from the body of an evaluated
    ``dr.while_loop`` with ``compress=True`` runs its last, partial packet unmasked
    (mitsuba-renderer/drjit#468, docs/platform-findings.md), which is why no compressed
    wavefront path loop is offered. Run in a subprocess: the probe writes past an array.
    Pins the platform: a Dr.Jit that fixes it fails here, and the finding should go."""
    import subprocess
    import sys

    code = _TAIL_PROBE.replace("COMPRESS", str(compress))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    outside, *inside = (int(x) for x in out.stdout.split())
    assert outside == 0
    assert inside and all(x == (5 if compress else 0) for x in inside)


def test_opts_restored_puts_every_switch_back():
    """The benchmarks' variants leave ``traverse.OPTS`` as they found it, even when a run
    raises: changed switches come back and added keys go."""
    from trbvh.drjit_kernels import traverse

    before = dict(traverse.OPTS)
    with pytest.raises(RuntimeError, match="mid-run"):
        with traverse.opts_restored():
            traverse.OPTS.update(pop="late", extra="1")
            raise RuntimeError("mid-run")
    assert traverse.OPTS == before
