"""Bad input through the CLI: non-zero exit, a message naming the culprit, no output file.

The CLI runs in-process (``trbvh.eval.cli.main``) on small PLY/OBJ/XML files written to
``tmp_path``. PLY files are binary little-endian so NaN/Inf and negative indices reach
the loader as bits (Mitsuba's ASCII PLY parser rejects the text "nan" before any check of
ours could run).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import trbvh.drjit_kernels  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from trbvh.eval.cli import main

TRI = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]


def write_ply(path: Path, verts: list, faces: list) -> Path:
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(head.encode())
        for v in verts:
            f.write(struct.pack("<3f", *v))
        for fa in faces:
            f.write(struct.pack("<B3i", 3, *fa))
    return path


def write_scene(path: Path, shapes: dict[str, Path]) -> Path:
    body = "".join(
        f'<shape type="ply" id="{sid}"><string name="filename" value="{p}"/></shape>'
        for sid, p in shapes.items()
    )
    path.write_text(f'<scene version="3.0.0">{body}</scene>\n')
    return path


def run_cli(capsys, *argv: str) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def good_rays(path: Path) -> Path:
    rays = np.array([[0.2, 0.2, 1.0, 0.0, 0.0, -1.0, 0.0, np.inf]], np.float32)
    np.save(path, rays)
    return path


# --------------------------------------------------------------------------- inputs

NAN = float("nan")


def nan_ply(tmp: Path) -> Path:
    return write_ply(tmp / "nan.ply", [*TRI, (0.0, NAN, 1.0)], [(0, 1, 2), (1, 2, 3)])


def inf_ply(tmp: Path) -> Path:
    return write_ply(tmp / "inf.ply", [*TRI, (float("inf"), 0, 1.0)], [(0, 1, 2), (1, 2, 3)])


def oob_ply(tmp: Path) -> Path:
    return write_ply(tmp / "oob.ply", TRI, [(0, 1, 2), (0, 1, 7)])


def empty_ply(tmp: Path) -> Path:
    return write_ply(tmp / "empty.ply", TRI, [])


def oob_obj(tmp: Path) -> Path:
    p = tmp / "oob.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n")
    return p


def empty_obj(tmp: Path) -> Path:
    p = tmp / "empty.obj"
    p.write_text("# no vertices, no faces\n")
    return p


def no_shapes_xml(tmp: Path) -> Path:
    p = tmp / "empty.xml"
    p.write_text('<scene version="3.0.0"></scene>\n')
    return p


# (make, text that must appear in the message)
BAD = {
    "nan_ply": (nan_ply, "nan.ply"),
    "inf_ply": (inf_ply, "inf.ply"),
    "oob_ply": (oob_ply, "triangle 1 references vertex 7"),
    "empty_ply": (empty_ply, "empty.ply"),
    "oob_obj": (oob_obj, "9"),
    "empty_obj": (empty_obj, "empty.obj"),
    "no_shapes_xml": (no_shapes_xml, "no shapes"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_build_bad_input(case: str, tmp_path: Path, capsys) -> None:
    make, text = BAD[case]
    rc, err = run_cli(capsys, "build", make(tmp_path))
    assert rc != 0
    assert err.startswith("trbvh build: error:") and text in err, err


@pytest.mark.parametrize("case", sorted(BAD))
def test_trace_bad_input_writes_nothing(case: str, tmp_path: Path, capsys) -> None:
    make, text = BAD[case]
    out = tmp_path / "sub" / "hits.npz"
    rays = good_rays(tmp_path / "rays.npy")
    rc, err = run_cli(capsys, "trace", make(tmp_path), "--rays", rays, "--out", out)
    assert rc != 0 and text in err, err
    assert not out.exists() and not out.parent.exists()


@pytest.mark.parametrize(
    "rays, text",
    [
        (np.full((2, 8), np.nan, np.float32), "NaN"),
        (np.zeros((2, 8), np.float32), "zero direction"),
        (np.zeros((0, 8), np.float32), "non-empty"),
        (np.zeros((3, 5), np.float32), "(R,8)"),
    ],
)
def test_trace_bad_rays_writes_nothing(rays, text: str, tmp_path: Path, capsys) -> None:
    mesh = write_ply(tmp_path / "ok.ply", TRI, [(0, 1, 2)])
    np.save(tmp_path / "rays.npy", rays)
    out = tmp_path / "hits.npz"
    rc, err = run_cli(capsys, "trace", mesh, "--rays", tmp_path / "rays.npy", "--out", out)
    assert rc != 0 and text in err, err
    assert not out.exists()


def test_trace_good_input_writes_output(tmp_path: Path, capsys) -> None:
    """The control: the same command on good input succeeds and writes the file."""
    mesh = write_ply(tmp_path / "ok.ply", TRI, [(0, 1, 2)])
    out = tmp_path / "hits.npz"
    rc, _ = run_cli(capsys, "trace", mesh, "--rays", good_rays(tmp_path / "r.npy"), "--out", out)
    assert rc == 0
    hits = np.load(out)
    assert hits["prim"].tolist() == [0] and hits["t"][0] == pytest.approx(1.0)


# --------------------------------------------------------------------------- known gaps
# Each xfail below documents a gap outside this file's owner (plugin/triangles.py, or
# Mitsuba's loaders); strict=True makes the suite notice when one gets fixed.


@pytest.mark.parametrize("bad_ply", [nan_ply, oob_ply], ids=["nan", "out_of_range"])
def test_build_scene_names_bad_shape(tmp_path: Path, capsys, bad_ply) -> None:
    xml = write_scene(
        tmp_path / "s.xml",
        {"good": write_ply(tmp_path / "ok.ply", TRI, [(0, 1, 2)]), "badmesh": bad_ply(tmp_path)},
    )
    rc, err = run_cli(capsys, "build", xml)
    assert rc == 2 and "badmesh" in err


@pytest.mark.xfail(
    strict=True,
    reason="Mitsuba's PLY loader silently maps a negative vertex index (-1) to 0, so the "
    "face is changed before trbvh sees it; only a PLY reader of our own could reject it",
)
def test_build_negative_index_ply(tmp_path: Path, capsys) -> None:
    ply = write_ply(tmp_path / "neg.ply", TRI, [(0, 1, 2), (0, -1, 2)])
    rc, _ = run_cli(capsys, "build", ply)
    assert rc != 0


def test_scene_triangles_nan_names_shape_and_vertex() -> None:
    import mitsuba as mi
    import trbvh.plugin  # noqa: F401
    from trbvh.plugin.triangles import scene_triangles

    def mesh(name: str, pos: list) -> object:
        m = mi.Mesh(name, len(pos), 1)
        params = mi.traverse(m)
        params["vertex_positions"] = mi.Float(np.asarray(pos, np.float32).ravel())
        params["faces"] = mi.UInt32([0, 1, 2])
        params.update()
        return m

    scene = mi.load_dict(
        {"type": "scene", "a": mesh("good", TRI), "b": mesh("badmesh", [*TRI[:2], (0, NAN, 0)])}
    )
    # Mitsuba gives a shape loaded from a dict the dict key as its id ("b").
    with pytest.raises(ValueError, match="shape 'b': vertex 2"):
        scene_triangles(scene)
