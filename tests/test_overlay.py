"""Exact morph by the common refinement of two sphere maps (core/overlay.py).

Every property is recomputed here from the returned arrays, independently of the overlay's own
report: the t=0 mesh is A (Hausdorff both ways, every A vertex present, area per A face), the
t=1 mesh is B (with its sharp corners), and the overlay is a closed manifold sphere with no flipped
triangle and total solid angle 4 pi.
"""
import os

import numpy as np
import pytest

import core
from core.io import read_mesh
from core.mesh import MeshError
from core.morph import morph_targets, point_mesh_distance
from core.overlay import KIND_A, KIND_B, carried_edges, overlay
from demo_scenes import domains as D

MESHES = os.path.join(os.path.dirname(__file__), "data", "meshes", "good")


def cube(n=6):
    """Closed triangulated cube [-1,1]^3 with an n x n grid per face (sharp corners and edges)."""
    g = np.linspace(-1.0, 1.0, n + 1)
    u, v = np.meshgrid(g, g, indexing="ij")
    u, v = u.ravel(), v.ravel()
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    q = (i * (n + 1) + j).ravel()
    quads = np.stack([q, q + n + 1, q + n + 2, q + 1], axis=1)
    Vs, Ts = [], []
    for ax in range(3):
        for s in (-1.0, 1.0):
            P = np.empty((len(u), 3))
            P[:, ax] = s
            P[:, (ax + 1) % 3], P[:, (ax + 2) % 3] = u, v
            tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
            if s < 0:
                tri = tri[:, ::-1]
            Ts.append(tri + sum(len(x) for x in Vs))
            Vs.append(P)
    V, T = np.concatenate(Vs), np.concatenate(Ts)
    Vu, inv = np.unique(np.round(V, 9), axis=0, return_inverse=True)
    return Vu, inv.ravel()[T]


_CACHE = {}


def _map(name):
    if name not in _CACHE:
        builders = {"star": lambda: D.star(3), "maze": lambda: D.maze(), "cube": lambda: cube(6),
                    "sphere": lambda: D.icosphere(3), "hand": lambda: read_mesh(os.path.join(MESHES, "hand.off"))}
        _CACHE[name] = core.map_surface(*builders[name](), relax=True)
    return _CACHE[name]


def _diag(V):
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def _area(V, T):
    return 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)


def _samples(V, T, per=4, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.random((len(T), per, 3)) ** 2
    w /= w.sum(axis=2, keepdims=True)
    return np.einsum("fsc,fcd->fsd", w, V[T]).reshape(-1, 3)


def _matches(X, T, V, F, tol):
    """Hausdorff(mesh (X,T), mesh (V,F)) <= tol both ways, on vertices and samples of each."""
    d1 = point_mesh_distance(np.concatenate([X, _samples(X, T)]), V, F).max()
    d2 = point_mesh_distance(np.concatenate([V, _samples(V, F)]), X, T).max()
    assert d1 <= tol and d2 <= tol, (d1, d2, tol)


def _check_sphere_mesh(ov):
    T = ov.triangles
    k = len(ov.vertices_a)
    he = np.stack([T, np.roll(T, -1, axis=1)], axis=2).reshape(-1, 2)
    fwd = he[:, 0] * k + he[:, 1]
    assert len(np.unique(fwd)) == len(fwd)                               # manifold, oriented
    assert np.isin(he[:, 1] * k + he[:, 0], fwd).all()                   # closed
    assert len(np.unique(T)) == k
    assert k - len(fwd) // 2 + len(T) == 2                               # Euler characteristic
    X = ov.directions
    a, b, c = X[T[:, 0]], X[T[:, 1]], X[T[:, 2]]
    det = np.einsum("ij,ij->i", a, np.cross(b - a, c - a))
    assert (det > 0).all(), int((det <= 0).sum())                          # no flip, no degenerate
    om = 2 * np.arctan2(np.einsum("ij,ij->i", a, np.cross(b, c)),
                        1 + np.einsum("ij,ij->i", a, b) + np.einsum("ij,ij->i", b, c) + np.einsum("ij,ij->i", c, a))
    assert abs(om.sum() - 4 * np.pi) < 1e-9


PAIRS = [("star", "maze"), ("cube", "sphere"), ("sphere", "cube"), ("hand", "star")]


@pytest.mark.parametrize("a,b", PAIRS)
def test_overlay_is_exactly_a_then_exactly_b(a, b):
    A, B = _map(a), _map(b)
    ov = overlay(A, B)
    _check_sphere_mesh(ov)
    assert ov.report["check"]["ok"]
    VA, VB = np.asarray(A.vertices), np.asarray(B.vertices)
    # t = 0 is A and t = 1 is B: every vertex of each (B's sharp corners too) is an overlay vertex
    # bit for bit, the surfaces coincide, and the overlay tiles each of its faces exactly once
    for kind, col, V, T, X, face in ((KIND_A, 0, VA, A.triangles, ov.vertices_a, ov.face_a),
                                     (KIND_B, 1, VB, B.triangles, ov.vertices_b, ov.face_b)):
        own = ov.kind == kind
        np.testing.assert_array_equal(np.sort(ov.source[own, col]), np.arange(len(V)))
        np.testing.assert_array_equal(X[own], V[ov.source[own, col]])
        _matches(X, ov.triangles, V, T, 1e-9 * _diag(V))
        per_face = np.bincount(face, _area(X, ov.triangles), minlength=len(T))
        np.testing.assert_allclose(per_face, _area(V, np.asarray(T)), rtol=1e-7, atol=1e-14)
    # barycentrics agree with the positions
    np.testing.assert_allclose(np.einsum("ki,kij->kj", ov.bary_b, VB[np.asarray(B.triangles)[ov.vface_b]]),
                               ov.vertices_b, atol=1e-12 * _diag(VB))
    np.testing.assert_allclose(np.einsum("tki,tij->tkj", ov.corner_bary_a, VA[np.asarray(A.triangles)[ov.face_a]]),
                               ov.vertices_a[ov.triangles], atol=1e-12 * _diag(VA))


def test_cube_corners_kept_where_the_sampling_morph_cuts_them():
    """sphere -> cube: the overlay's t=1 mesh has the cube's 8 corners; morph_targets (A's
    vertices placed on B) misses them by a visible amount."""
    A, B = _map("sphere"), _map("cube")
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    ov = overlay(A, B)
    assert point_mesh_distance(corners, ov.vertices_b, ov.triangles).max() < 1e-12
    P = morph_targets(A, B)
    assert point_mesh_distance(corners, P, np.asarray(A.triangles)).max() > 1e-3


def test_identical_maps_need_the_tiny_rotation():
    """Overlaying a map with itself: every vertex and edge coincide, the symbolic degeneracy the
    tiny deterministic rotation resolves; it is reported."""
    A = _map("star")
    ov = overlay(A, A, align="none")
    _check_sphere_mesh(ov)
    per = ov.report["perturbation"]
    assert per[-1]["angle"] > 0 and per[-1]["near_degenerate_predicates"] == 0
    _matches(ov.vertices_b, ov.triangles, np.asarray(A.vertices), A.triangles, 1e-9 * _diag(A.vertices))
    # deterministic
    ov2 = overlay(A, A, align="none")
    np.testing.assert_array_equal(ov.triangles, ov2.triangles)


def test_self_overlay_with_tiny_polygons_needs_one_rotation():
    """A map on itself (poles alignment): near-coincident vertices leave polygons ~1e-8 across.
    Their corners must be ordered from tangent differences; ordering them from raw unit vectors
    misordered a few (flipped triangles, duplicated edges) and forced retries with other tiny
    rotations (maze: 3 tries; fandisk: no try succeeded)."""
    A = _map("maze")
    ov = overlay(A, A)
    _check_sphere_mesh(ov)
    assert len(ov.report["perturbation"]) == 1, ov.report["perturbation"]


def test_unresolved_degeneracy_is_detected(monkeypatch):
    """Without the tiny rotation, a map overlaid on itself has every vertex on the other's
    vertices: the predicates are exactly zero, which must be caught, not turned into a mesh."""
    import importlib
    O = importlib.import_module("core.overlay")    # (core.overlay is the function)
    monkeypatch.setattr(O, "_PERTURB", 0.0)
    A = _map("star")
    with pytest.raises(MeshError, match="no tiny rotation of 4 tried.*degenerate predicates"):
        overlay(A, A, align="none")


def test_landmarks_and_progress():
    A, B = _map("star"), _map("maze")
    seen = []
    ov = overlay(A, B, landmarks=[(int(A.south), int(B.south)), (int(A.north), int(B.north)), (5, 40)],
                 progress=lambda s, f: seen.append((s, f)))
    assert ov.report["align"] == "landmarks"
    assert seen[0][1] == 0.0 and seen[-1][1] == 1.0
    _check_sphere_mesh(ov)
    with pytest.raises(MeshError, match="time budget of 0 s used up .* in candidates"):
        overlay(A, B, time_budget=0.0)


def test_carried_edges_lie_on_the_marked_edges():
    A, B = _map("cube"), _map("sphere")
    ov = overlay(A, B)
    E = ov.edges_a
    VA = np.asarray(A.vertices)
    # the cube's 12 feature edges: both ends on two faces' planes
    on = (np.abs(np.abs(VA[E]) - 1) < 1e-9)                      # (e, 2 ends, 3 axes)
    sharp = E[(on[:, 0] & on[:, 1]).sum(axis=1) >= 2]
    oe = carried_edges(ov, sharp, side="a")
    P = ov.vertices_a
    # each carried piece lies on a feature line and together they cover the feature lines
    mid = 0.5 * (P[oe[:, 0]] + P[oe[:, 1]])
    assert ((np.abs(np.abs(mid) - 1) < 1e-9).sum(axis=1) >= 2).all()
    length = lambda X, e: np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1).sum()   # noqa: E731
    assert length(P, oe) == pytest.approx(length(VA, sharp), rel=1e-9)
    assert length(VA, sharp) == pytest.approx(12 * 2.0, rel=1e-9)


def test_folded_map_is_refused():
    import dataclasses
    A, B = _map("star"), _map("maze")
    S = np.asarray(A.sphere).copy()
    T = np.asarray(A.triangles)
    S[T[0, 0]], S[T[0, 1]] = S[T[0, 1]].copy(), S[T[0, 0]].copy()    # flips the faces around them
    bad = dataclasses.replace(A, sphere=S)
    with pytest.raises(MeshError, match="sphere map of A has [0-9]+ flipped"):
        overlay(bad, B)
