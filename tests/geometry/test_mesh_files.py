"""Mesh files: STL (binary and ASCII) and OBJ readers, and their errors."""

from __future__ import annotations

import struct
from pathlib import Path

import coal
import numpy as np
import pytest
from geometry_support import CUBE_T, CUBE_V, coal_distance

from taskqp.errors import ObstacleError
from taskqp.geometry.mesh_files import read_mesh_file
from taskqp.geometry.meshes import ConvexMesh, Mesh


def _write_binary_stl(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    with path.open("wb") as f:
        f.write(b"binary stl".ljust(80, b" "))
        f.write(struct.pack("<I", T.shape[0]))
        for tri in T:
            f.write(struct.pack("<3f", 0, 0, 0))
            for i in tri:
                f.write(struct.pack("<3f", *V[i]))
            f.write(struct.pack("<H", 0))


def _write_ascii_stl(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    lines = ["solid cube"]
    for tri in T:
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {V[i][0]} {V[i][1]} {V[i][2]}" for i in tri]
        lines += [" endloop", "endfacet"]
    lines.append("endsolid cube")
    path.write_text("\n".join(lines))


def _write_obj(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    lines = ["# cube", *[f"v {x} {y} {z}" for x, y, z in V]]
    lines += [f"f {a + 1}/1 {b + 1}/1 {c + 1}/1" for a, b, c in T]
    path.write_text("\n".join(lines))


@pytest.mark.parametrize("writer,suffix", [(_write_binary_stl, ".stl"),
                                           (_write_ascii_stl, ".stl"), (_write_obj, ".obj")])
def test_mesh_from_file(tmp_path: Path, writer, suffix) -> None:
    path = tmp_path / f"cube{suffix}"
    writer(path, CUBE_V, CUBE_T)
    V, T = read_mesh_file(path)
    assert V.shape == (8, 3) and T.shape == (12, 3)
    m = Mesh.from_file(path, position=[0, 0, 1.0])
    d, _, _ = coal_distance(m, coal.Sphere(0.1), [0, 0, 3.0])
    assert d == pytest.approx(3.0 - 1.5 - 0.1, abs=1e-6)
    cm = ConvexMesh.from_file(path, scale=2.0)
    d, _, _ = coal_distance(cm, coal.Sphere(0.1), [3.0, 0, 0])
    assert d == pytest.approx(3.0 - 1.0 - 0.1, abs=1e-6)


def test_obj_polygons_and_negative_indices(tmp_path: Path) -> None:
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n")
    _, T = read_mesh_file(path)
    assert T.shape == (2, 3)


@pytest.mark.parametrize(("name", "content", "match"), [
    ("garbage.stl", b"\x00\xff" * 50, r"garbage\.stl"),
    ("notstl.stl", b"hello world", "not an STL"),
    ("trunc.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n",
     "multiple of 3"),
    ("num.stl", b"solid x\nvertex 0 zero 0\n", "line 2"),
    ("bad.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 7\n", "line 3"),
    ("flat.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
    ("cube.ply", b"ply", "unsupported format"),
    ("empty.stl", b"", None),
])
def test_mesh_file_errors(tmp_path: Path, name: str, content: bytes, match: str | None) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ObstacleError, match=match):
        Mesh.from_file(path)


def test_missing_mesh_file(tmp_path: Path) -> None:
    with pytest.raises(ObstacleError, match="does not exist"):
        Mesh.from_file(tmp_path / "missing.stl")
