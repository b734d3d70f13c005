"""Exact morph between two meshes of any topology: the common refinement of their sphere maps.

The paper (Patro, Voruganti, Dasgupta, Basu, "Domain Mapping using Nonlinear Finite Element
Formulation", Sec. 1 and its morphing example) morphs through the common sphere; ``core.morph``
samples B at A's vertices only, so B's own features between them are lost.  Here, as in Kent,
Carlson & Parent (1992) and Alexa (1999), the two spherical triangulations are overlaid: every
overlay face lies inside one face of A and one face of B, so placing its corners by barycentric
coordinates in A's face reproduces A exactly, and in B's face reproduces B exactly.

Construction (all vectorized over candidate face pairs, no loop per face):
1. A's unit sphere image is turned onto B's by the same alignment as ``core.morph``
   (``morph.alignment``: poles, or landmarks), then by a tiny deterministic rotation, so that no
   vertex of one mesh lies on an edge or a vertex of the other (symbolic degeneracies of the
   alignment: coincident poles, identical meshes).
2. Candidate pairs (face of A, face of B) come from KD-trees over face centroids, by bounding caps.
3. One orientation predicate per (edge, point) pair: det(lo, hi, x) = (lo x hi) . x with the edge's
   endpoints in index order, so every face pair that looks at the same edge and point sees the
   same number.  A point is inside a face when it is left of its three edges; an A edge crosses a
   B edge when each separates the other's endpoints.  If any predicate is within ``_TOL`` of zero
   the tiny rotation is changed (a few fixed axes) and the overlay restarted (this is found in
   the batch where it happens, so a restart costs at most the work done so far).
4. Each face pair's intersection is a convex spherical polygon whose corners are: A corners inside
   the B face, B corners inside the A face, and edge crossings (at most 6).  The corners are sorted
   by angle and the polygon fanned into triangles.  Corners are identified globally by their
   combinatorial key (A vertex, B vertex, or (A edge, B edge)), so the result is one closed mesh.
5. Barycentrics come from the same predicates (a crossing of arc p-q by the plane of r-s is
   |d_q| p + |d_p| q), so vertices on a shared edge get identical positions in both faces.

The result is checked before it is returned: closed and manifold, Euler characteristic 2, no flipped
or degenerate triangle on the sphere, total solid angle 4 pi, every vertex of A and of B present.
"""
import time
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.spatial import cKDTree

from .linalg import cross as _cross
from .mesh import MeshError, edge_table, unique_edges
from .morph import alignment, axis_angle, directions, unit
from .quality import solid_angles

__all__ = ["overlay", "Overlay", "carried_edges"]

_TOL = 1e-13          # |predicate| below this (unit vectors) counts as degenerate
_PERTURB = 1e-5       # radians of the deterministic tiny rotation of A's sphere image
# generic axes (no symmetry axis of a cube, an icosahedron or a body of revolution)
_AXES = np.array([[0.3128, 0.7431, 0.5915], [-0.6843, 0.2254, 0.6935],
                  [0.1852, -0.8869, 0.4232], [0.8314, 0.1277, -0.5408]])
_CHUNK = 200_000      # face pairs per vectorized batch (bounds memory at ~0.5 GB)

KIND_A, KIND_B, KIND_CROSS = 0, 1, 2


@dataclass
class Overlay:
    vertices_a: np.ndarray      # (k,3) positions on A (A's coordinates)
    vertices_b: np.ndarray      # (k,3) positions on B (B's coordinates)
    triangles: np.ndarray       # (t,3) outward
    face_a: np.ndarray          # (t,) A face containing each triangle
    face_b: np.ndarray          # (t,) B face containing each triangle
    bary_a: np.ndarray          # (k,3) barycentrics of each vertex in A face vface_a
    bary_b: np.ndarray          # (k,3) barycentrics of each vertex in B face vface_b
    vface_a: np.ndarray         # (k,)
    vface_b: np.ndarray         # (k,)
    corner_bary_a: np.ndarray   # (t,3,3) barycentrics of each triangle corner in face_a
    corner_bary_b: np.ndarray   # (t,3,3) the same in face_b
    directions: np.ndarray      # (k,3) unit directions on A's sphere (A's frame)
    kind: np.ndarray            # (k,) KIND_A, KIND_B or KIND_CROSS
    source: np.ndarray          # (k,2) (A vertex, -1), (-1, B vertex) or (A edge, B edge)
    edges_a: np.ndarray         # (ea,2) A's edges (the ids in `source`)
    edges_b: np.ndarray         # (eb,2) B's edges
    rotation: np.ndarray        # (3,3) A directions -> B directions (alignment and perturbation)
    report: dict = field(default_factory=dict)


def _dot(a, b):
    # fixed summation order: the same (edge, point) gives bit-identical predicates everywhere
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


class _Side:
    """One mesh on the unit sphere: directions, faces, edge table, per-face edge ids and signs."""

    def __init__(self, U, T):
        self.U, self.T = U, T
        self.edges, self.tri_edge, counts, _ = edge_table(T)
        if (counts != 2).any():
            raise MeshError(f"the map's mesh is not closed: {int((counts != 2).sum())} edges "
                            f"without exactly two faces")
        self.tri_sign = np.where(T < np.roll(T, -1, axis=1), 1.0, -1.0)   # edge i runs lo -> hi?
        self.normal = _cross(U[self.edges[:, 0]], U[self.edges[:, 1]])  # plane of edge lo -> hi
        c = U[T].sum(axis=1)
        self.centroid = unit(c)
        self.radius = np.linalg.norm(U[T] - self.centroid[:, None], axis=2).max(axis=1)
        self.det = _dot(U[T[:, 0]], _cross(U[T[:, 1]], U[T[:, 2]]))


def _candidates(A, B):
    """Face pairs whose bounding caps meet (chord distance of centroids <= sum of radii). Faces are
    bucketed by radius (powers of two) so a few large faces do not widen every query."""
    la = np.floor(np.log2(np.maximum(A.radius, 1e-12))).astype(int)
    lb = np.floor(np.log2(np.maximum(B.radius, 1e-12))).astype(int)
    out_a, out_b = [], []
    treesB = {}
    for ka in np.unique(la):
        ia = np.flatnonzero(la == ka)
        ta = cKDTree(A.centroid[ia])
        for kb in np.unique(lb):
            if kb not in treesB:
                ib = np.flatnonzero(lb == kb)
                treesB[kb] = (ib, cKDTree(B.centroid[ib]))
            ib, tb = treesB[kb]
            r = float(A.radius[ia].max() + B.radius[ib].max()) * (1 + 1e-9) + 1e-9
            m = ta.sparse_distance_matrix(tb, r, output_type="ndarray")
            i, j = ia[m["i"]], ib[m["j"]]
            keep = m["v"] <= (A.radius[i] + B.radius[j]) * (1 + 1e-9) + 1e-9
            out_a.append(i[keep])
            out_b.append(j[keep])
    return np.concatenate(out_a), np.concatenate(out_b)


def _predicates(A, B, fa, fb):
    """DB[c, j, i] = det(B edge j of fb, A corner i of fa) oriented along the face, and
    DA[c, i, j] = det(A edge i of fa, B corner j of fb)."""
    pa = A.U[A.T[fa]]                     # (c,3,3) corner i
    pb = B.U[B.T[fb]]
    NB = B.normal[B.tri_edge[fb]] * B.tri_sign[fb][..., None]      # (c,3 edges,3)
    NA = A.normal[A.tri_edge[fa]] * A.tri_sign[fa][..., None]
    DB = _dot(NB[:, :, None, :], pa[:, None, :, :])                # (c, j, i)
    DA = _dot(NA[:, :, None, :], pb[:, None, :, :])                # (c, i, j)
    return pa, pb, DA, DB


class _Degenerate(Exception):
    """Some predicate is too close to zero for its sign to be sure: try another tiny rotation."""


_NXT = np.array([1, 2, 0])
_II, _JJ = np.divmod(np.arange(9), 3)      # crossing slot (i, j): A edge i, B edge j


@dataclass
class _Pairs:
    """Face pairs (fa, fb) that meet: their corners pa, pb (c,3,3), the predicates DA (c,i,j)
    and DB (c,j,i) of _predicates, the weights of a crossing of A edge i and B edge j on its ends
    (wq, wp of a_i, a_i+1; ws, wr of b_j, b_j+1; each (c,3,3)), the crossings' unnormalised
    points xA (c,3,3,3), and per pair its 15 corner slots (3 A corners, 3 B corners, 9 crossings
    (i, j)): `valid` (c,15) and their count k."""
    fa: np.ndarray
    fb: np.ndarray
    pa: np.ndarray
    pb: np.ndarray
    DA: np.ndarray
    DB: np.ndarray
    wq: np.ndarray
    wp: np.ndarray
    ws: np.ndarray
    wr: np.ndarray
    xA: np.ndarray
    valid: np.ndarray
    k: np.ndarray

    def take(self, idx):
        return _Pairs(*(getattr(self, f.name)[idx] for f in fields(self)))


def _meeting_pairs(A, B, fa, fb, stats):
    """The pairs of (fa, fb) whose faces meet, as _Pairs; _Degenerate when a predicate's sign is
    unsure, MeshError when two faces meet in something that is not a convex polygon."""
    pa, pb, DA, DB = _predicates(A, B, fa, fb)
    lo = min(float(np.abs(DA).min()), float(np.abs(DB).min()))
    stats["min_abs_predicate"] = min(stats.get("min_abs_predicate", np.inf), lo)
    if lo < _TOL:
        stats["near_degenerate_predicates"] = int((np.abs(DA) < _TOL).sum() + (np.abs(DB) < _TOL).sum())
        raise _Degenerate()
    nxt = _NXT
    inA = (DB > 0).all(axis=1)            # (c, i) A corner i inside B face
    inB = (DA > 0).all(axis=1)            # (c, j) B corner j inside A face
    sB = DB > 0                           # side of A corner i w.r.t. B edge j: (c, j, i)
    sA = DA > 0                           # side of B corner j w.r.t. A edge i: (c, i, j)
    # A edge i = (a_i, a_i+1), B edge j = (b_j, b_j+1)
    crosses = ((sB.transpose(0, 2, 1) != sB[:, :, nxt].transpose(0, 2, 1))
               & (sA != sA[:, :, nxt]))
    # most candidate pairs (overlapping bounding caps) do not meet: drop them before the geometry
    idx = np.flatnonzero(inA.any(axis=1) | inB.any(axis=1) | crosses.any(axis=(1, 2)))
    fa, fb, pa, pb, DA, DB = fa[idx], fb[idx], pa[idx], pb[idx], DA[idx], DB[idx]
    inA, inB, crosses = inA[idx], inB[idx], crosses[idx]
    c = len(idx)
    dp = DB.transpose(0, 2, 1)                            # (c, i, j): B edge j vs a_i
    dq = DB[:, :, nxt].transpose(0, 2, 1)                 # B edge j vs a_i+1
    er = DA                                               # A edge i vs b_j
    es = DA[:, :, nxt]                                    # A edge i vs b_j+1
    wq, wp = np.abs(dq), np.abs(dp)                       # weights of a_i, a_i+1
    xA = wq[..., None] * pa[:, :, None, :] + wp[..., None] * pa[:, nxt][:, :, None, :]
    ws, wr = np.abs(es), np.abs(er)                       # weights of b_j, b_j+1
    xB = ws[..., None] * pb[:, None, :, :] + wr[..., None] * pb[:, nxt][:, None, :, :]
    crosses &= _dot(xA, xB) > 0           # the arcs meet here, not at the antipode
    valid = np.concatenate([inA, inB, crosses.reshape(c, 9)], axis=1)
    k = valid.sum(axis=1)
    bad = (k > 0) & ((k < 3) | (k > 6))
    if bad.any():
        raise MeshError(f"overlay: {int(bad.sum())} face pairs meet in a polygon with "
                        f"{sorted(set(k[bad].tolist()))} corners (not a convex polygon); the maps "
                        f"are not bijective there")
    return _Pairs(fa, fb, pa, pb, DA, DB, wq, wp, ws, wr, xA, valid, k)


def _barycentrics(pp):
    """Barycentrics (c,15,3) of every corner slot in its A face and in its B face."""
    c2, nxt, ii, jj = len(pp.fa), _NXT, _II, _JJ
    eye = np.eye(3)
    # in the A face: the coefficient of a_0 is det(a_1, a_2, x) = DA edge 1, and so on
    ba = np.zeros((c2, 15, 3))
    ba[:, :3] = eye
    ba[:, 3:6] = pp.DA[:, [1, 2, 0], :].transpose(0, 2, 1)
    bb = np.zeros((c2, 15, 3))
    bb[:, 3:6] = eye
    bb[:, :3] = pp.DB[:, [1, 2, 0], :].transpose(0, 2, 1)
    cr_a = np.zeros((c2, 3, 3, 3))
    cr_a[:, ii, jj, ii] = pp.wq.reshape(c2, 9)
    cr_a[:, ii, jj, nxt[ii]] = pp.wp.reshape(c2, 9)
    cr_b = np.zeros((c2, 3, 3, 3))
    cr_b[:, ii, jj, jj] = pp.ws.reshape(c2, 9)
    cr_b[:, ii, jj, nxt[jj]] = pp.wr.reshape(c2, 9)
    ba[:, 6:] = cr_a.reshape(c2, 9, 3)
    bb[:, 6:] = cr_b.reshape(c2, 9, 3)
    ba /= np.where(pp.valid, ba.sum(axis=2), 1.0)[..., None]
    bb /= np.where(pp.valid, bb.sum(axis=2), 1.0)[..., None]
    return ba, bb


def _corner_order(X, valid):
    """Per pair the slots of its convex polygon's corners (first 6) ordered by angle about
    their mean."""
    c2 = len(X)
    m = unit((X * valid[..., None]).sum(axis=1))
    first = np.argmax(valid, axis=1)
    # tangent coordinates from differences X - m: on a polygon of size s the raw X . e1 would
    # carry e1's radial rounding (~1e-16 / s) and misorder corners of 1e-8-sized polygons
    Dm = X - m[:, None]
    e1 = Dm[np.arange(c2), first]
    e1 = unit(e1 - _dot(e1, m)[:, None] * m)
    e2 = _cross(m, e1)
    ang = np.arctan2(_dot(Dm, e2[:, None]), _dot(Dm, e1[:, None]))
    ang = np.where(valid, ang, np.inf)
    return np.argsort(ang, axis=1, kind="stable")[:, :6]


def _pair_polygons(A, B, fa, fb, nA, nB, nEB, stats):
    """Triangles of the intersection polygons of the face pairs (fa, fb): (triangle keys, their
    A faces, B faces, corner barycentrics in A and in B, the corners' per-vertex data), or None."""
    pp = _meeting_pairs(A, B, fa, fb, stats)
    keep = pp.k >= 3
    if not keep.any():
        return None
    pp = pp.take(np.flatnonzero(keep))
    fa, fb, valid, k, c2 = pp.fa, pp.fb, pp.valid, pp.k, len(pp.fa)
    X = np.concatenate([pp.pa, pp.pb, unit(pp.xA).reshape(c2, 9, 3)], axis=1)       # (c,15,3)
    ba, bb = _barycentrics(pp)
    ea, eb = A.tri_edge[fa], B.tri_edge[fb]                 # (c,3)
    key = np.concatenate([A.T[fa], nA + B.T[fb],
                          nA + nB + (ea[:, _II] * nEB + eb[:, _JJ])], axis=1).astype(np.int64)
    kind = np.concatenate([np.zeros(3, int), np.ones(3, int), np.full(9, 2)])
    src0 = np.concatenate([A.T[fa], np.full((c2, 3), -1), ea[:, _II]], axis=1)
    src1 = np.concatenate([np.full((c2, 3), -1), B.T[fb], eb[:, _JJ]], axis=1)
    order = _corner_order(X, valid)
    tris, tfa, tfb, cba, cbb = [], [], [], [], []
    r = np.arange(c2)
    for j in range(1, 5):                 # fan (o_0, o_j, o_j+1) of a polygon with k corners
        s = np.flatnonzero(j + 1 < k)
        if not len(s):
            break
        slots = order[s][:, [0, j, j + 1]]                 # (s,3)
        rs = r[s][:, None]
        tris.append(key[rs, slots])
        tfa.append(fa[s])
        tfb.append(fb[s])
        cba.append(ba[rs, slots])
        cbb.append(bb[rs, slots])
    flat = np.flatnonzero(valid.ravel())
    vert = {"key": key.ravel()[flat], "kind": np.tile(kind, c2)[flat],
            "src0": src0.ravel()[flat], "src1": src1.ravel()[flat],
            "fa": np.repeat(fa, 15)[flat], "fb": np.repeat(fb, 15)[flat],
            "ba": ba.reshape(-1, 3)[flat], "bb": bb.reshape(-1, 3)[flat]}
    return (np.concatenate(tris), np.concatenate(tfa), np.concatenate(tfb),
            np.concatenate(cba), np.concatenate(cbb), vert)


def _check(tris, nverts, X):
    """Closed, manifold, Euler 2, orientation and total solid angle; returns a report dict."""
    t = len(tris)
    he = np.stack([tris, np.roll(tris, -1, axis=1)], axis=2).reshape(-1, 2)
    k = np.int64(nverts)
    fwd = he[:, 0] * k + he[:, 1]
    rev = he[:, 1] * k + he[:, 0]
    fs = np.sort(fwd)
    dup = int((fs[1:] == fs[:-1]).sum())
    unmatched = int((~np.isin(rev, fwd)).sum())
    used = np.zeros(nverts, bool)
    used[tris.ravel()] = True
    E = len(fwd) // 2
    euler = int(used.sum()) - E + t
    a, b, c = X[tris[:, 0]], X[tris[:, 1]], X[tris[:, 2]]
    # orientation from edge vectors: accurate for tiny slivers where det(a, b, c) is all rounding
    det = _dot(a, _cross(b - a, c - a))
    om = solid_angles(X, tris)
    rep = {"duplicate_half_edges": dup, "unmatched_half_edges": unmatched,
           "unused_vertices": int((~used).sum()), "euler": euler,
           "flipped": int((det < 0).sum()), "degenerate": int((det == 0).sum()),
           "min_det": float(det.min()) if t else 0.0,
           "solid_angle_error": float(abs(om.sum() - 4 * np.pi))}
    rep["ok"] = (dup == 0 and unmatched == 0 and rep["unused_vertices"] == 0 and euler == 2
                 and rep["flipped"] == 0 and rep["degenerate"] == 0 and rep["solid_angle_error"] < 1e-8)
    return rep


def _assemble(A, B, fa, fb, VA, VB, prog, budget, stats):
    """Polygons of all candidate pairs -> one indexed mesh with its per-vertex data."""
    nA, nB, nEB = len(A.U), len(B.U), len(B.edges)
    parts = []
    for s in range(0, len(fa), _CHUNK):
        out = _pair_polygons(A, B, fa[s:s + _CHUNK], fb[s:s + _CHUNK], nA, nB, nEB, stats)
        if out is not None:
            parts.append(out)
        frac = min(1.0, (s + _CHUNK) / max(len(fa), 1))
        prog("overlay: polygons", 0.2 + 0.6 * frac)
        budget("polygons", frac)
    if not parts:
        raise MeshError("overlay: no face of A meets a face of B (empty maps?)")
    tkey = np.concatenate([p[0] for p in parts])
    out = {"face_a": np.concatenate([p[1] for p in parts]), "face_b": np.concatenate([p[2] for p in parts]),
           "corner_bary_a": np.concatenate([p[3] for p in parts]),
           "corner_bary_b": np.concatenate([p[4] for p in parts])}
    vk = {f: np.concatenate([p[5][f] for p in parts]) for f in parts[0][5]}
    del parts
    ukeys, first = np.unique(vk["key"], return_index=True)
    out["triangles"] = np.searchsorted(ukeys, tkey)
    kind = vk["kind"][first]
    source = np.stack([vk["src0"][first], vk["src1"][first]], axis=1)
    vface_a, vface_b = vk["fa"][first], vk["fb"][first]
    bary_a, bary_b = vk["ba"][first], vk["bb"][first]
    del vk
    na_found, nb_found = int((kind == KIND_A).sum()), int((kind == KIND_B).sum())
    if na_found != nA or nb_found != nB:
        raise MeshError(f"overlay: found {na_found} of A's {nA} and {nb_found} of B's {nB} vertices "
                        f"inside the other map (the maps do not cover the sphere once)")
    TA, TB = A.T, B.T
    vertices_a = np.einsum("ki,kij->kj", bary_a, VA[TA[vface_a]])
    vertices_b = np.einsum("ki,kij->kj", bary_b, VB[TB[vface_b]])
    ia, ib = kind == KIND_A, kind == KIND_B
    vertices_a[ia] = VA[source[ia, 0]]     # exact, not 1*x + 0*y + 0*z
    vertices_b[ib] = VB[source[ib, 1]]
    X = unit(np.einsum("ki,kij->kj", bary_a, A.U[TA[vface_a]]))    # B's frame
    X[ib] = B.U[source[ib, 1]]
    X[ia] = A.U[source[ia, 0]]
    out.update(vertices_a=vertices_a, vertices_b=vertices_b, bary_a=bary_a, bary_b=bary_b,
               vface_a=vface_a, vface_b=vface_b, kind=kind, source=source, X=X)
    return out


def overlay(map_a, map_b, *, align="poles", landmarks=None, progress=None, time_budget=None):
    """The common refinement of two SurfaceMaps on the sphere (see the module docstring).

    Parameters
    ----------
    map_a, map_b : SurfaceMap
        Fold-free sphere maps of the two meshes.
    align, landmarks
        As ``core.morph.morph``: landmarks are (A vertex, B vertex) pairs of the maps' welded
        vertices.
    progress : callable, optional
        progress(stage, fraction), called between stages and batches.
    time_budget : float, optional
        Seconds (None = no limit), checked where progress is reported.

    Returns
    -------
    Overlay
        Its report: sizes (n_a, n_b, vertices, triangles, crossings, candidate_pairs), seconds
        per stage, perturbation (one entry per tiny rotation tried: axis, angle, near-degenerate
        predicates, the smallest |predicate|, why it was rejected), check (the final checks).
        Raises MeshError when a map folds on the sphere or the overlay fails its checks.
    """
    prog = progress or (lambda s, f: None)
    t0 = time.perf_counter()
    times = {}

    def budget(stage, frac):
        el = time.perf_counter() - t0
        if time_budget is not None and el > time_budget:
            raise MeshError(f"overlay: time budget of {time_budget:g} s used up after {el:.1f} s, "
                            f"in {stage} at {100 * frac:.0f}%")
    R0, arep = alignment(map_a, map_b, align=align, landmarks=landmarks)
    UA0 = directions(map_a)
    TA = np.asarray(map_a.triangles, np.int64)
    TB = np.asarray(map_b.triangles, np.int64)
    B = _Side(directions(map_b), TB)
    tiny = {name: _tiny_triangles(name, S) for name, S in (("B", B), ("A", _Side(UA0, TA)))}
    prog("overlay: candidates", 0.0)
    VA, VB = np.asarray(map_a.vertices, float), np.asarray(map_b.vertices, float)
    A, R, fa, out, check, attempts = _perturbed(UA0, TA, B, R0, VA, VB, prog, budget, times)
    times["total"] = time.perf_counter() - t0
    prog("overlay: checked", 1.0)
    kind = out["kind"]
    rep = dict(arep)
    rep.update({"n_a": {"vertices": len(UA0), "triangles": len(TA)},
                "n_b": {"vertices": len(B.U), "triangles": len(TB)},
                "vertices": len(kind), "triangles": len(out["triangles"]),
                "crossings": int((kind == KIND_CROSS).sum()), "candidate_pairs": int(len(fa)),
                "perturbation": attempts, "check": check, "seconds": times,
                "tiny_sphere_triangles": tiny})
    X = out.pop("X")
    return Overlay(directions=X @ R, edges_a=A.edges, edges_b=B.edges, rotation=R, report=rep, **out)


def _tiny_triangles(name, S):
    """How many of the side's sphere triangles are tiny (legal, but predicates near them may be
    unsure); MeshError if any is flipped or degenerate."""
    if (S.det <= 0).any():
        raise MeshError(f"the sphere map of {name} has {int((S.det <= 0).sum())} flipped or "
                        f"degenerate triangles; the overlay needs a fold-free map")
    return int((S.det < _TOL).sum())


def _perturbed(UA0, TA, B, R0, VA, VB, prog, budget, times):
    """The overlay under the first tiny rotation (of _AXES) whose predicates are sure and whose
    result passes the checks: (A's side, the rotation, the candidate pairs' A faces, the
    assembled mesh, its check, one report entry per rotation tried)."""
    attempts = []
    for attempt, axis in enumerate(_AXES):
        angle = _PERTURB * (1 + attempt)
        R = axis_angle(axis, angle) @ R0
        A = _Side(UA0 @ R.T, TA)
        ts = time.perf_counter()
        fa, fb = _candidates(A, B)
        times["candidates"] = time.perf_counter() - ts
        info = {"axis": axis.tolist(), "angle": angle, "near_degenerate_predicates": 0}
        attempts.append(info)
        budget("candidates", 1.0)
        prog("overlay: polygons", 0.2)
        ts = time.perf_counter()
        try:
            out = _assemble(A, B, fa, fb, VA, VB, prog, budget, info)
        except _Degenerate:
            info["rejected"] = "degenerate predicates"
            continue
        finally:
            times["polygons"] = time.perf_counter() - ts
        ts = time.perf_counter()
        check = _check(out["triangles"], len(out["kind"]), out["X"])
        times["check"] = time.perf_counter() - ts
        if check["ok"]:
            return A, R, fa, out, check, attempts
        # slivers whose float orientation is lost (crossings of nearly parallel arcs)
        info["rejected"] = f"checks failed: {check}"
    raise MeshError(f"overlay: no tiny rotation of {len(attempts)} tried gives a valid overlay: "
                    f"{attempts[-1].get('rejected')}")


def carried_edges(ov, marked, side="a"):
    """The overlay edges that lie on marked edges of A or B (seams, sharp edges).

    An overlay edge lies on mesh edge e when both its ends do: an end vertex of e, or a crossing
    on e.

    Parameters
    ----------
    ov : Overlay
    marked : (m, 2) int array
        Vertex pairs of that mesh's map.
    side : str
        'a' or 'b'.

    Returns
    -------
    (e, 2) int array
        Overlay vertex pairs.
    """
    col = 0 if side == "a" else 1
    kv = KIND_A if side == "a" else KIND_B
    E = ov.edges_a if side == "a" else ov.edges_b
    n = int(max(E.max(), np.max(marked, initial=0))) + 1
    ekey = E[:, 0] * n + E[:, 1]
    mk = np.sort(np.asarray(marked, np.int64).reshape(-1, 2), axis=1)
    is_marked = np.isin(ekey, mk[:, 0] * n + mk[:, 1])
    T = ov.triangles
    oe = unique_edges(T)                               # each undirected overlay edge once
    k0, k1 = ov.kind[oe[:, 0]], ov.kind[oe[:, 1]]
    s0, s1 = ov.source[oe[:, 0], col], ov.source[oe[:, 1], col]
    edge = np.full(len(oe), -1, np.int64)
    # both ends vertices of the mesh: the edge between them, if it is one
    both = (k0 == kv) & (k1 == kv)
    pk = np.sort(np.stack([s0[both], s1[both]], axis=1), axis=1)
    pos = np.searchsorted(ekey, pk[:, 0] * n + pk[:, 1])
    pos = np.minimum(pos, len(ekey) - 1)
    hit = ekey[pos] == pk[:, 0] * n + pk[:, 1]
    edge[np.flatnonzero(both)[hit]] = pos[hit]
    # two crossings on the same edge
    cc = (k0 == KIND_CROSS) & (k1 == KIND_CROSS) & (s0 == s1)
    edge[cc] = s0[cc]
    # a crossing and an end vertex of its edge
    for kc, kvv, sc, sv in ((k0, k1, s0, s1), (k1, k0, s1, s0)):
        m = (kc == KIND_CROSS) & (kvv == kv)
        ends = E[np.maximum(sc, 0)]
        m &= (ends[:, 0] == sv) | (ends[:, 1] == sv)
        edge[m] = sc[m]
    on = edge >= 0
    on[on] = is_marked[edge[on]]
    return oe[on]
