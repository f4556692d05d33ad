"""Triangle meshes on disk: OBJ and PLY reading (validated) and fast OBJ writing.

Vertex order is preserved exactly on read and write (layers share topology by vertex index).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soma_cli.errors import InputError


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OBJ or PLY triangle mesh, keeping vertex order.

    Returns vertices (N, 3) float64 and faces (F, 3) int32 (quads and polygons are fan-triangulated).
    Raises InputError for unreadable files, no faces, out-of-range indices or non-finite coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        vertices, faces = _read_obj(path)
    elif suffix == ".ply":
        vertices, faces = _read_ply(path)
    else:
        raise InputError(f"{path}: unknown mesh format {suffix!r}; use .obj or .ply")
    if len(faces) == 0:
        raise InputError(f"{path}: mesh has no faces")
    if not np.isfinite(vertices).all():
        raise InputError(f"{path}: mesh has non-finite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"{path}: face index out of range (mesh has {len(vertices)} vertices)")
    return vertices, faces.astype(np.int32)


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path, "rb") as fh:
        for number, raw in enumerate(fh, start=1):
            if raw.startswith(b"v "):
                parts = raw.split()
                try:
                    vertices.append([float(parts[1]), float(parts[2]), float(parts[3])])
                except (ValueError, IndexError):
                    raise InputError(f"{path}:{number}: bad vertex line") from None
            elif raw.startswith(b"f "):
                try:
                    idx = [int(tok.split(b"/")[0]) for tok in raw.split()[1:]]
                except ValueError:
                    raise InputError(f"{path}:{number}: bad face line") from None
                if len(idx) < 3:
                    raise InputError(f"{path}:{number}: a face needs at least 3 vertices")
                n = len(vertices)
                idx = [i - 1 if i > 0 else n + i for i in idx]  # OBJ is 1-based; negative = relative
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
    # int64 here: an index too large for int32 must reach read_mesh's range check, not overflow
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), _indices(faces, path)


def read_obj_uv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read a triangle OBJ with texture coordinates -> vertices (N,3), faces (F,3), uv (U,2), uv_faces (F,3).

    corner_uv = uv[uv_faces] gives the (F, 3, 2) per-face-corner UVs; seams are where a vertex has several
    uv indices. Every face must carry `v/vt` indices.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    vertices, uv, faces, uv_faces = [], [], [], []
    with open(path, "rb") as fh:
        for number, raw in enumerate(fh, start=1):
            try:
                if raw.startswith(b"v "):
                    p = raw.split()
                    vertices.append([float(p[1]), float(p[2]), float(p[3])])
                elif raw.startswith(b"vt "):
                    p = raw.split()
                    uv.append([float(p[1]), float(p[2])])
                elif raw.startswith(b"f "):
                    toks = [t.split(b"/") for t in raw.split()[1:]]
                    if len(toks) != 3:
                        raise InputError(f"{path}:{number}: only triangles are supported here")
                    if any(len(t) < 2 or not t[1] for t in toks):
                        raise InputError(f"{path}:{number}: face without texture coordinates (v/vt)")
                    faces.append([int(t[0]) - 1 for t in toks])
                    uv_faces.append([int(t[1]) - 1 for t in toks])
            except (ValueError, IndexError):
                raise InputError(f"{path}:{number}: malformed line") from None
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    UV = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    F = _indices(faces, path)
    FT = _indices(uv_faces, path)
    if len(F) == 0:
        raise InputError(f"{path}: mesh has no faces")
    if F.min() < 0 or F.max() >= len(V) or FT.min() < 0 or FT.max() >= len(UV):
        raise InputError(f"{path}: face index out of range")
    if not (np.isfinite(V).all() and np.isfinite(UV).all()):
        raise InputError(f"{path}: mesh has non-finite vertex or texture coordinates")
    return V, F.astype(np.int32), UV, FT.astype(np.int32)


def _indices(rows: list, path: Path) -> np.ndarray:
    """Face index rows -> (F, 3) int64; an index beyond int64 is out of range like any other."""
    try:
        return np.asarray(rows, dtype=np.int64).reshape(-1, 3)
    except OverflowError:
        raise InputError(f"{path}: face index out of range") from None


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
        vertices = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    except Exception as err:  # trimesh raises many types on malformed files
        first = " ".join(str(err).split())[:200] or type(err).__name__
        raise InputError(f"{path}: cannot read PLY: {first}") from None
    return vertices, faces


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, *, normals: np.ndarray | None = None,
              uv: np.ndarray | None = None, uv_faces: np.ndarray | None = None, colors: np.ndarray | None = None,
              header: str | None = None) -> None:
    """Write a triangle mesh as OBJ (vertex order kept; 9 significant digits, ~1e-9 relative).

    vertices (N,3); faces (F,3) 0-based; normals (N,3) optional (written as `vn`, indexed like vertices);
    uv (U,2) with uv_faces (F,3) optional; colors (N,3) in [0,1] optional (the common `v x y z r g b` extension).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    lines = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    if colors is not None:
        vc = np.hstack([vertices, np.asarray(colors, dtype=np.float64)])
        lines.append(_rows("v", vc, "%.9g"))
    else:
        lines.append(_rows("v", vertices, "%.9g"))
    if normals is not None:
        lines.append(_rows("vn", np.asarray(normals, dtype=np.float64), "%.6f"))
    if uv is not None:
        lines.append(_rows("vt", np.asarray(uv, dtype=np.float64), "%.7f"))
    f1 = faces + 1
    if uv is not None and uv_faces is not None:
        t1 = np.asarray(uv_faces, dtype=np.int64) + 1
        if normals is not None:
            cols = np.stack([f1, t1, f1], axis=-1).reshape(len(f1), 9)
            lines.append(_rows("f", cols, "%d", fmt_line="f %d/%d/%d %d/%d/%d %d/%d/%d"))
        else:
            cols = np.stack([f1, t1], axis=-1).reshape(len(f1), 6)
            lines.append(_rows("f", cols, "%d", fmt_line="f %d/%d %d/%d %d/%d"))
    elif normals is not None:
        cols = np.stack([f1, f1], axis=-1).reshape(len(f1), 6)
        lines.append(_rows("f", cols, "%d", fmt_line="f %d//%d %d//%d %d//%d"))
    else:
        lines.append(_rows("f", f1, "%d"))
    Path(path).write_text("\n".join(line for line in lines if line) + "\n")


def _rows(tag: str, values: np.ndarray, fmt: str, fmt_line: str | None = None) -> str:
    if len(values) == 0:
        return ""
    line = fmt_line or (tag + " " + " ".join([fmt] * values.shape[1]))
    return "\n".join(line % tuple(row) for row in values.tolist())
