"""Mesh files: small readers for OFF and PLY (ascii or binary little-endian) triangle/polygon
meshes, and tet mesh read/write through meshio (.msh gmsh, .vtu/.vtk VTK, .mesh Medit).

Polygons are fan-triangulated. The surface readers serve tests, bench and demo (Blender uses its
own importers); the tet mesh files are for headless scripts (Blender has no tet meshes): a
user's tet mesh in, its ball mesh out in the same format, node numbers kept.
"""
import os
from dataclasses import dataclass, field

import numpy as np

from .mesh import MeshError


def _fan(faces):
    tris = [[f[0], f[j], f[j + 1]] for f in faces for j in range(1, len(f) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_off(path):
    words = []
    with open(path) as fh:
        for line in fh:
            line = line.split("#", 1)[0].strip()
            if line:
                words.extend(line.split())
    if words[0].upper().endswith("OFF"):
        words = words[1:] if words[0].upper() == "OFF" else [words[0][:-3]] + words[1:]
    nv, nf = int(words[0]), int(words[1])
    p = 3
    V = np.array(words[p:p + 3 * nv], dtype=np.float64).reshape(nv, 3)
    p += 3 * nv
    faces = []
    for _ in range(nf):
        c = int(words[p])
        faces.append([int(x) for x in words[p + 1:p + 1 + c]])
        p += 1 + c
    return V, _fan(faces)


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2",
              "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def read_ply(path):
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.index(b"end_header") + len(b"end_header")
    end = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii").splitlines()
    fmt, elems = None, []
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            elems.append([w[1], int(w[2]), []])
        elif w[0] == "property":
            elems[-1][2].append(w[1:])
    body = data[end:]
    if fmt == "ascii":
        toks = body.split()
        p, V, faces = 0, None, []
        for name, count, props in elems:
            if name == "vertex":
                k = len(props)
                arr = np.array(toks[p:p + k * count], dtype=np.float64).reshape(count, k)
                names = [q[-1] for q in props]
                V = arr[:, [names.index("x"), names.index("y"), names.index("z")]]
                p += k * count
            elif name == "face":
                for _ in range(count):
                    c = int(toks[p]); faces.append([int(x) for x in toks[p + 1:p + 1 + c]]); p += 1 + c
        return V, _fan(faces)
    if fmt != "binary_little_endian":
        raise ValueError(f"unsupported PLY format {fmt}")
    off, V, faces = 0, None, None
    for name, count, props in elems:
        if all(q[0] != "list" for q in props):
            dt = np.dtype([(q[1], "<" + _PLY_TYPES[q[0]]) for q in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=off)
            off += dt.itemsize * count
            if name == "vertex":
                V = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        else:
            q = props[0]
            ct, it = np.dtype("<" + _PLY_TYPES[q[1]]), np.dtype("<" + _PLY_TYPES[q[2]])
            c0 = int(np.frombuffer(body, dtype=ct, count=1, offset=off)[0])
            rec = np.dtype([("n", ct), ("v", it, (c0,))])
            arr = np.frombuffer(body, dtype=rec, count=count, offset=off)
            if (arr["n"] == c0).all():  # uniform polygon size: fast path
                faces = arr["v"].astype(np.int64)
                off += rec.itemsize * count
            else:
                faces = []
                for _ in range(count):
                    c = int(np.frombuffer(body, dtype=ct, count=1, offset=off)[0]); off += ct.itemsize
                    faces.append(np.frombuffer(body, dtype=it, count=c, offset=off).tolist()); off += it.itemsize * c
    if isinstance(faces, np.ndarray) and faces.shape[1] == 3:
        return V, faces
    return V, _fan([list(f) for f in faces])


def read_mesh(path):
    path = str(path)
    return read_ply(path) if path.lower().endswith(".ply") else read_off(path)


TET_FORMATS = {".msh": "gmsh", ".vtu": "vtu", ".vtk": "vtk", ".mesh": "medit"}
_OTHER_SOLIDS = {"tetra10", "hexahedron", "hexahedron20", "hexahedron27", "wedge", "wedge15",
                 "pyramid", "pyramid13"}


@dataclass
class TetMeshFile:
    """A tet mesh as read from a file: nodes in the file's order, the tets of all its tetra
    blocks in file order, the tets' cell data (region tags such as gmsh:physical, medit:ref)
    and the nodes' point data (a solver's results per node)."""
    nodes: np.ndarray                 # (n, 3) float64
    tets: np.ndarray                  # (t, 4) int64
    file_format: str                  # meshio's name: gmsh22, gmsh (4.1), vtu, vtk, medit
    binary: bool = None               # None: the format's own (Medit .mesh is text)
    cell_data: dict = field(default_factory=dict)     # name -> (t, ...) per tet
    point_data: dict = field(default_factory=dict)    # name -> (n, ...) per node


def _tet_format(path, file_format=None):
    ext = os.path.splitext(str(path))[1].lower()
    if file_format is not None:
        return file_format
    if ext not in TET_FORMATS:
        raise MeshError(f"{os.path.basename(str(path))}: unknown tet mesh extension {ext!r}; "
                        f"use one of {', '.join(TET_FORMATS)}")
    return TET_FORMATS[ext]


def _file_kind(path, fmt):
    """(meshio format to write the same again, binary) from the file's header."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if fmt == "gmsh":
        words = head.split(b"$MeshFormat", 1)[-1].split()
        version = words[0].decode("ascii", "replace") if words else "4.1"
        binary = len(words) > 1 and words[1] == b"1"
        return ("gmsh22" if version.startswith("2") else "gmsh"), binary
    if fmt == "vtu":
        return fmt, b'format="ascii"' not in head
    if fmt == "vtk":
        lines = head.splitlines()
        return fmt, not (len(lines) > 2 and lines[2].strip().upper() == b"ASCII")
    return fmt, None


def read_tet_mesh(path, file_format=None):
    """Read a tet mesh with meshio.

    Parameters
    ----------
    path : str or os.PathLike, a .msh (gmsh 2.2 or 4.1), .vtu, .vtk or .mesh (Medit) file
    file_format : str or None, a meshio format name, instead of the one the extension names

    Returns
    -------
    TetMeshFile; surface cells (triangles, lines, points) are not part of it.

    Raises
    ------
    MeshError if the file holds no linear tetrahedra, or other solid cells besides them
    (naming the cells it has).
    """
    import meshio
    fmt = _tet_format(path, file_format)
    m = meshio.read(str(path), file_format=fmt)
    blocks = [i for i, c in enumerate(m.cells) if c.type == "tetra"]
    if not blocks:
        have = ", ".join(f"{len(c.data)} {c.type}" for c in m.cells) or "no cells"
        raise MeshError(f"{os.path.basename(str(path))}: no tetrahedra (4-node 'tetra' cells) in "
                        f"the file, it has {have}")
    solid = [c for c in m.cells if c.type in _OTHER_SOLIDS]
    if solid:
        have = ", ".join(f"{len(c.data)} {c.type}" for c in solid)
        raise MeshError(f"{os.path.basename(str(path))}: besides its tetrahedra the file has "
                        f"{have} cells; only meshes of 4-node tetrahedra are mapped")
    tets = np.concatenate([m.cells[i].data for i in blocks]).astype(np.int64)
    cell_data = {k: np.concatenate([np.asarray(v[i]) for i in blocks])
                 for k, v in m.cell_data.items()}
    point_data = {k: np.asarray(v) for k, v in m.point_data.items()}
    out_fmt, binary = _file_kind(str(path), fmt) if file_format is None else (fmt, None)
    return TetMeshFile(np.asarray(m.points, np.float64)[:, :3], tets, out_fmt, binary,
                       cell_data, point_data)


def write_tet_mesh(path, nodes, tets, *, file_format=None, binary=None, cell_data=None,
                   point_data=None):
    """Write a tet mesh with meshio.

    Parameters
    ----------
    path : str or os.PathLike; the extension names the format unless file_format is given
    nodes : (n, 3) float array; tets : (t, 4) int array
    file_format : str or None, a meshio format name (gmsh22, gmsh, vtu, vtk, medit)
    binary : bool or None, for gmsh and VTK (None: meshio's default)
    cell_data : dict name -> (t,) per tet; point_data : dict name -> (n, ...) per node
    """
    import meshio
    fmt = _tet_format(path, file_format)
    mesh = meshio.Mesh(np.asarray(nodes, np.float64), [("tetra", np.asarray(tets, np.int64))],
                       point_data=dict(point_data or {}),
                       cell_data={k: [np.asarray(v)] for k, v in (cell_data or {}).items()})
    kw = {} if binary is None or fmt == "medit" else {"binary": bool(binary)}
    meshio.write(str(path), mesh, file_format=fmt, **kw)


def write_ball(path, domain_map, source=None, *, file_format=None):
    """Write the ball mesh of core.map_tet_mesh: node i is the user's node i at its ball
    position (new nodes after them), the tets are the map's with cell data "parent" (the
    user's tet each lies in).

    Parameters
    ----------
    path : str or os.PathLike
    domain_map : DomainMap from core.map_tet_mesh
    source : TetMeshFile or None, the file the mesh came from: then the same format (gmsh 2.2
        where its tets carry several gmsh:physical regions, which meshio's gmsh 4.1 writer
        merges), its tets' cell data carried to their children, and its float point data
        (interpolated at new nodes)
    file_format : str or None, a meshio format name (default: the source's, else the extension's)
    """
    d = domain_map
    parent = np.asarray(d.report["parent"], np.int64)
    cell_data, point_data, binary = {"parent": parent}, {}, None
    fmt = file_format
    if source is not None:
        cell_data.update({k: np.asarray(v)[parent] for k, v in source.cell_data.items()})
        point_data = _carried_point_data(d, source)
        fmt = fmt or source.file_format
        binary = source.binary
        phys = source.cell_data.get("gmsh:physical")
        if fmt == "gmsh" and phys is not None and np.unique(phys).size > 1:
            fmt = "gmsh22"
    write_tet_mesh(path, d.ball, d.tets, file_format=fmt, binary=binary, cell_data=cell_data,
                   point_data=point_data)


def _carried_point_data(d, source):
    """The source's float point data on the map's nodes: the user's nodes keep their values,
    new nodes take them by barycentric interpolation in the user's tets (the format's own
    bookkeeping, e.g. gmsh:dim_tags, is left out)."""
    from .queries import TetLocator
    n = len(source.nodes)
    keep = {k: np.asarray(v, np.float64) for k, v in source.point_data.items()
            if ":" not in k and np.asarray(v).dtype.kind == "f" and len(v) == n}
    extra = d.tet_vertices[n:]
    if not keep or len(extra) == 0:
        return keep
    t, b = TetLocator(source.nodes, source.tets).locate(extra)
    out = {}
    for k, v in keep.items():
        vals = v.reshape(n, -1)
        new = np.einsum("ij,ijk->ik", b, vals[source.tets[np.maximum(t, 0)]])
        out[k] = np.concatenate([vals, new]).reshape((-1,) + v.shape[1:])
    return out
