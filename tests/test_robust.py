"""Robustness: random soups with duplicates/degenerates (hypothesis), stiff cases traced
against brute force, watertightness on closed meshes, determinism across processes.

Rays are aimed at the triangles (``cmd_stress.aimed_rays``) so most of them hit, and the
reference is the float64 brute force of ``oracles.py`` (shares no code with the
traversal). Disagreements that float32 cannot decide (the ray passes within float
tolerance of the triangle one side hit) are allowed; ``cmd_stress.compare`` says which.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
import trbvh.drjit_kernels  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracles import brute_force_closest_hit
from trbvh.drjit_kernels import traverse
from trbvh.drjit_kernels.build import build
from trbvh.drjit_kernels.validate import validate_bvh
from trbvh.drjit_kernels.wide import collapse as wide_collapse
from trbvh.eval.cmd_stress import aimed_rays, compare, trace_ours
from trbvh.eval.stiff import CASES, cube_grid, icosphere
from trbvh.eval.watertight import edge_vertex_rays, edges_of

# --------------------------------------------------------------------------- helpers


def _check_hits(pos: np.ndarray, idx: np.ndarray, bvh, n_rays: int, seed: int = 0) -> dict:
    o, d, scale = aimed_rays(pos, idx, n_rays, seed=seed)
    ours = trace_ours(bvh, o, d)
    t, prim = brute_force_closest_hit(pos, idx, o.astype(np.float64), d.astype(np.float64))
    res = compare(pos, idx, o, d, scale, ours, {"t": t, "prim": prim})
    assert res["disagree"] == 0, f"{res}: ray {res['first_disagree']}"
    return res


def _check_refs(bvh, n: int) -> None:
    refs = np.asarray(bvh.ref_tri)
    assert np.array_equal(np.unique(refs), np.arange(n)), "a triangle is not referenced"


# --------------------------------------------------------------------------- hypothesis

# Vertices on a small integer lattice make exact duplicates, shared vertices, collinear
# and point-like (zero-area) triangles common, and shrink to readable counterexamples.
_coord = st.integers(-3, 3)
_vertex = st.tuples(_coord, _coord, _coord)


@st.composite
def soups(draw) -> tuple[np.ndarray, np.ndarray]:
    verts = draw(st.lists(_vertex, min_size=1, max_size=12))
    nv = len(verts)
    tri = st.tuples(*(st.integers(0, nv - 1),) * 3)
    faces = draw(st.lists(tri, min_size=1, max_size=24))
    dup = draw(st.lists(st.integers(0, len(faces) - 1), max_size=8))  # exact duplicates
    faces = faces + [faces[k] for k in dup]
    scale = draw(st.sampled_from([1.0, 1e-6, 1e6, 0.37]))
    offset = draw(st.sampled_from([0.0, 1e6, -250.5]))
    pos = (np.asarray(verts, np.float64) * scale + offset).astype(np.float32)
    return pos, np.asarray(faces, np.uint32)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(soups(), st.integers(0, 2**31 - 1))
def test_random_soups_valid_and_hits_match(soup, seed: int) -> None:
    pos, idx = soup
    bvh = build(pos, idx)
    # The builder may pre-split (split='auto'): then a triangle has several references.
    validate_bvh(bvh, pos, idx, split=bvh.report.get("split") == "on")
    _check_refs(bvh, len(idx))
    _check_hits(pos, idx, bvh, 64, seed)


# --------------------------------------------------------------------------- stiff cases


@pytest.mark.parametrize("case", sorted(CASES))
def test_stiff_case_hits_match_brute_force(case: str) -> None:
    pos, idx = CASES[case](True)
    bvh = build(pos, idx)
    _check_refs(bvh, len(idx))
    _check_hits(pos, idx, bvh, 300, seed=7)


# --------------------------------------------------------------------------- watertight


@pytest.mark.parametrize("offset", [0.0, 1e6])
@pytest.mark.parametrize(
    "mesh",
    [
        pytest.param((lambda: icosphere(3), np.zeros(3), 0.5), id="icosphere3"),
        pytest.param((lambda: cube_grid(8), np.full(3, 0.5), 0.25), id="cube_grid8"),
    ],
)
def test_watertight_no_leaks(mesh, offset: float) -> None:
    make, centre, inner = mesh
    pos, idx = make()
    assert edges_of(idx)[1], "test mesh must be closed"
    pos = (pos.astype(np.float64) + offset).astype(np.float32)
    o, d = edge_vertex_rays(pos, idx, 50_000, centre + offset, inner, seed=3)
    hits = trace_ours(build(pos, idx), o, d)
    leaks = np.flatnonzero(hits["prim"] < 0)
    assert len(leaks) == 0, (
        f"{len(leaks)} rays passed through, e.g. o={o[leaks[0]]} d={d[leaks[0]]}"
    )


def test_watertight_rays_are_exact_on_the_cube_grid() -> None:
    """At unit scale the float32 rays pass exactly through the edge/vertex points."""
    pos, idx = cube_grid(8)
    o, d = edge_vertex_rays(pos, idx, 2000, np.full(3, 0.5), 0.25, seed=1)
    p = o.astype(np.float64) + 2.0 * d.astype(np.float64)  # the aimed point, exactly
    edges, _ = edges_of(idx)
    a, b = pos[edges[:, 0]].astype(np.float64), pos[edges[:, 1]].astype(np.float64)
    # Every aimed point lies on some edge segment (vertices included) in exact arithmetic.
    for q in p[:200]:
        cross = np.cross(b - a, q - a)
        on_line = np.abs(cross).max(1) == 0
        s = np.einsum("ek,ek->e", q - a, b - a) / np.einsum("ek,ek->e", b - a, b - a)
        assert (on_line & (s >= 0) & (s <= 1)).any()


# --------------------------------------------------------------------------- scene scale


@pytest.mark.parametrize("exponent", [-120, -100, -60, 60, 100, 126])
def test_huge_and_tiny_scenes_hit_like_brute_force(exponent: int) -> None:
    """Bug fixed: the watertight test forms products of degree 3 in the coordinates, which
    in float32 overflow past ~1e12 and flush to zero below ~1e-12; a soup scaled to ~1e18
    or ~1e-18 then missed every ray (as Mitsuba's Embree does, measured). The test now
    scales each triangle's ray-relative coordinates by a power of two
    (``traverse.adaptive_scaling``), exactly, for the binary and the wide traversal. At 2^-120,
    1.6% of the coordinates are denormal: flushed to zero (``layout.flush_denormals``),
    the BVH is valid for them (it was not: boxes built with flushed arithmetic did not
    contain the denormal vertices)."""
    pos, idx = CASES["random_soup"](True)
    pos = (np.asarray(pos, np.float32) * np.float32(2.0**exponent)).astype(np.float32)
    bvh = build(pos, idx)
    validate_bvh(bvh, pos, idx)
    _check_hits(pos, idx, bvh, 300, seed=5)
    _check_hits(pos, idx, wide_collapse(bvh, 4), 300, seed=6)


@pytest.mark.parametrize("exponent", [-100, 0, 100])
@pytest.mark.parametrize(
    "case", ["random_soup", "offset_1e6", "zero_area_mixed", "flat", "needles", "teapot_in_stadium"]
)
def test_persistent_lanes_on_8bit_nodes_hit_like_brute_force(case, exponent, monkeypatch):
    """Persistent lanes read the 8-bit nodes (under ``quantised`` "auto" as under the
    default "1"), whose box test runs in the ray's frame (``traverse._wide_boxes_qr``):
    stiff soups, scaled to 2^-100 and 2^100, still hit as the float64 brute force does."""
    pos, idx = CASES[case](True)
    pos = (np.asarray(pos, np.float32) * np.float32(2.0**exponent)).astype(np.float32)
    for key, val in (("persistent", "1"), ("quantised", "auto"), ("qdecode", "ray")):
        monkeypatch.setitem(traverse.OPTS, key, val)
    _check_hits(pos, idx, wide_collapse(build(pos, idx), 4, quantised=True), 300, seed=8)


def test_small_details_of_a_large_scene_hit_like_brute_force() -> None:
    """A cluster of 2^-8-sized triangles beside triangles 2^34 away (extent ~1.7e10), rays
    from just outside the cluster: unscaled, the triangle test is exact for this scene,
    and one scale for the scene mapping its extent to ~1 (a first version of the scaling,
    beyond 2^16) flushed the cluster's products of degree 3 to zero."""
    pos, idx = CASES["random_soup"](True)
    cluster = (np.asarray(pos, np.float32) * np.float32(2.0**-8)).astype(np.float32)
    far = np.array([[2.0**34, 0, 0], [2.0**34, 1, 0], [2.0**34, 0, 1]], np.float32)
    all_pos = np.concatenate([cluster, far])
    all_idx = np.concatenate([idx, np.array([[0, 1, 2]], np.uint32) + len(cluster)])
    assert not traverse.adaptive_scaling(build(all_pos, all_idx))
    o, d, scale = aimed_rays(cluster, idx, 300, seed=9)  # starting beside the cluster
    bvh = build(all_pos, all_idx)
    ours = trace_ours(bvh, o, d)
    t, prim = brute_force_closest_hit(all_pos, all_idx, o.astype(np.float64), d.astype(np.float64))
    res = compare(all_pos, all_idx, o, d, scale, ours, {"t": t, "prim": prim})
    assert res["disagree"] == 0, res


def test_objects_on_a_huge_ground_plane_and_the_plane_hit_like_brute_force() -> None:
    """An "infinite" ground plane (two triangles spanning +-2^100) under an ordinary soup:
    one scale per scene cannot keep both in float range (the plane's products of degree 3
    overflow unscaled; scaled to the plane, the soup's flush). Scaling each test by its
    own triangle's size hits both: rays at the soup and rays down onto the plane."""
    pos, idx = CASES["random_soup"](True)
    soup = np.asarray(pos, np.float32)
    big = np.float32(2.0**100)
    plane = np.array([[-big, -big, -2], [big, -big, -2], [big, big, -2], [-big, big, -2]],
                     np.float32)  # fmt: skip
    all_pos = np.concatenate([soup, plane])
    all_idx = np.concatenate([idx, np.array([[0, 1, 2], [0, 2, 3]], np.uint32) + len(soup)])
    bvh = build(all_pos, all_idx)
    assert traverse.adaptive_scaling(bvh)
    o1, d1, s1 = aimed_rays(soup, idx, 200, seed=2)
    rng = np.random.default_rng(3)
    o2 = np.c_[rng.uniform(-50, 50, (200, 2)), np.full(200, 5.0)].astype(np.float32)
    d2 = np.tile(np.array([0, 0, -1], np.float32), (200, 1))
    for o, d, scale in ((o1, d1, s1), (o2, d2, np.full(200, 7.0))):
        for accel in (bvh, wide_collapse(bvh, 4)):
            ours = trace_ours(accel, o, d)
            t, prim = brute_force_closest_hit(all_pos, all_idx, o.astype(np.float64),
                                              d.astype(np.float64))  # fmt: skip
            res = compare(all_pos, all_idx, o, d, scale, ours, {"t": t, "prim": prim})
            assert res["disagree"] == 0, res
    assert (trace_ours(bvh, o2, d2)["prim"] >= 0).all()  # every ray down meets something
    # The soup keeps its own SAH optimisation under the plane: its areas are 2^-212 of the
    # plane's, normal floats only in a unit high in the float range (work_tree.area_scale_for;
    # with the scene mapped to ~1 they flushed to zero and round 1 rewrote 2 treelets).
    rewritten = int(bvh.report["decisions"][0].split(",")[1].split()[0])
    assert rewritten > 100, bvh.report["decisions"][0]


def test_huge_closed_mesh_stays_watertight() -> None:
    """The exact power-of-two scaling keeps the edge decisions of the watertight test: no
    ray through a shared edge or vertex of a closed mesh at 2^70 (~1e21) passes through."""
    pos, idx = icosphere(3)
    k = np.float32(2.0**70)
    pos = (pos * k).astype(np.float32)
    o, d = edge_vertex_rays(pos, idx, 20_000, np.zeros(3), 0.5 * float(k), seed=4)
    hits = trace_ours(build(pos, idx), o, d)
    assert int((hits["prim"] < 0).sum()) == 0


# --------------------------------------------------------------------------- determinism

_DET_CASES = ["shared_centroid", "half_duplicated", "offset_1e6", "zero_area_mixed"]


def _digest(names: list[str]) -> dict[str, str]:
    out = {}
    for name in names:
        b = build(*CASES[name](True))
        h = hashlib.sha256()
        for a in (b.node_bounds, b.node_child, b.leaf_first, b.leaf_count, b.ref_tri, b.ref_verts):
            h.update(np.asarray(a).tobytes())
        out[name] = h.hexdigest()
    return out


def test_build_deterministic_across_runs() -> None:
    """Bit-identical arrays in this process (twice) and in a fresh interpreter."""
    here = _digest(_DET_CASES)
    assert _digest(_DET_CASES) == here
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); import test_robust as t; "
        "print(json.dumps(t._digest(t._DET_CASES)))"
    )
    tests_dir = str(__import__("pathlib").Path(__file__).parent)
    res = subprocess.run(
        [sys.executable, "-c", code, tests_dir], capture_output=True, text=True, check=True
    )
    assert json.loads(res.stdout.strip().splitlines()[-1]) == here


# --------------------------------------------------------------------------- the CLI


def test_stress_cli_quick_subset(capsys) -> None:
    from trbvh.eval.cli import main

    rc = main(["stress", "--quick", "--case", "n3", "--case", "flat", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [r["case"] for r in out["cases"]] == ["flat", "n3"]
    for r in out["cases"]:
        assert r["valid"] == "yes" and r["disagree"] == 0 and r["reference"] == "f64"


def test_stress_cli_unknown_case(capsys) -> None:
    from trbvh.eval.cli import main

    assert main(["stress", "--quick", "--case", "no_such_case"]) == 2
    assert "unknown case" in capsys.readouterr().err
