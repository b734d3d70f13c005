"""Small readers for OFF and PLY (ascii or binary little-endian) triangle/polygon meshes.

Polygons are fan-triangulated. Used by tests, bench and demo; Blender uses its own importers.
"""
import numpy as np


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
