"""Morphing between two objects through the common sphere (docs/method.md, step 13).

Coverage-gap bounds are per pair, as fractions of the target's bounding-box diagonal, set about
1.5x above the value measured when the bound was written (see each case) so they catch a
regression in the morph or the map without tracking noise.
"""
import dataclasses
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import core
from core.io import read_mesh
from core.morph import (closest_point_on_triangles, locate_on_sphere, morph, morph_targets,
                        point_mesh_distance)
from demo_scenes import domains as D

MESHES = os.path.join(os.path.dirname(__file__), "data", "meshes", "good")


def _diag(V):
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


_CACHE = {}


def _map(name):
    """SurfaceMap of a named mesh, built once per test run (the surface pipeline is the slow part)."""
    if name not in _CACHE:
        builders = {
            "star": lambda: D.star(3),
            "star_fine": lambda: D.star(4),
            "revolution": lambda: D.revolution(),
            "revolution_fine": lambda: D.revolution(96, 80),
            "maze": lambda: D.maze(),
            "icosphere_coarse": lambda: D.icosphere(1),
            "icosphere_fine": lambda: D.icosphere(4),
            "spot": lambda: read_mesh(os.path.join(MESHES, "spot.ply")),
        }
        V, T = builders[name]()
        _CACHE[name] = core.map_surface(V, T, relax=True)
    return _CACHE[name]


# (source, target, bound on coverage_gap_max). Measured with the paper pipeline (relax=True):
# star_fine->revolution 0.0081, icosphere_fine->spot 0.0106, revolution_fine->star 0.0054,
# star_fine->maze 0.0277 (2.5k-vertex source on the maze's sharp pocket rims; a 10k star source
# gives 0.0145 but its map alone takes minutes).
PAIRS = [
    ("star_fine", "revolution", 0.012),
    ("icosphere_fine", "spot", 0.016),
    ("revolution_fine", "star", 0.008),
    ("star_fine", "maze", 0.042),
]


@pytest.mark.parametrize("src,dst,bound", PAIRS)
def test_targets_on_surface_and_coverage(src, dst, bound):
    s, t = _map(src), _map(dst)
    r = morph(s, t)
    P = r.points
    assert P.shape == (len(s.vertices), 3)
    assert np.isfinite(P).all()
    diag = _diag(t.vertices)
    # Independent of the hit triangle: exact distance to the whole target mesh.
    d = point_mesh_distance(P, t.vertices, t.triangles)
    assert d.max() <= 1e-9 * diag
    assert r.report["on_surface_max"] <= 1e-9
    assert r.report["location"]["missed"] == 0
    gap = r.report["coverage_gap_max"]
    assert 0 < r.report["coverage_gap_mean"] <= gap < bound, (src, dst, gap)
    # The reported gap is the distance from target vertices to the morphed source mesh.
    g = point_mesh_distance(t.vertices, P, s.triangles)
    assert np.isclose(g.max() / diag, gap)
    np.testing.assert_array_equal(morph_targets(s, t), P)


def test_coverage_gap_grows_for_a_coarse_source():
    t = _map("spot")
    coarse = morph(_map("icosphere_coarse"), t).report["coverage_gap_max"]
    fine = morph(_map("icosphere_fine"), t).report["coverage_gap_max"]
    assert fine < 0.5 * coarse


def test_core_export_and_shape():
    s, t = _map("star"), _map("revolution")
    P = core.morph_targets(s, t)
    assert P.shape == (len(s.vertices), 3)
    assert P.dtype == np.float64


def test_deterministic():
    s, t = _map("star_fine"), _map("maze")
    a, b = morph(s, t), morph(s, t)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.triangle, b.triangle)
    assert a.report["coverage_gap_max"] == b.report["coverage_gap_max"]
    L = [(0, 5), (100, 200), (300, 17)]
    np.testing.assert_array_equal(morph_targets(s, t, landmarks=L), morph_targets(s, t, landmarks=L))


@pytest.mark.parametrize("name", ["star", "revolution", "maze", "spot"])
def test_identity_morph(name):
    # The map is fold-free, so each vertex's ray meets only the triangles around that vertex.
    s = _map(name)
    r = morph(s, s)
    assert r.report["location"]["flipped_sphere_triangles"] == 0
    np.testing.assert_allclose(r.rotation, np.eye(3), atol=1e-12)
    assert np.abs(r.points - s.vertices).max() <= 1e-9 * _diag(s.vertices)
    assert r.report["coverage_gap_max"] <= 1e-9


# ---------------------------------------------------------------------------------- alignment

Q = Rotation.from_rotvec([0.7, -1.1, 0.4]).as_matrix()
SHIFT = np.array([0.3, -2.0, 1.0])


def _rotated_copy(sm, *, new_poles=None):
    """The same surface map, rigidly moved by Q and SHIFT; optionally with other poles (so that
    'poles' alignment pairs the wrong points)."""
    c = Q @ sm.center + SHIFT
    kw = dict(vertices=sm.vertices @ Q.T + SHIFT, center=c,
              sphere=(sm.sphere - sm.center) @ Q.T + c, frame=sm.frame @ Q.T)
    if new_poles is not None:
        S, N = new_poles
        kw.update(south=S, north=N, path=np.array([S, N]))
    return dataclasses.replace(sm, **kw)


def test_poles_alignment_recovers_a_rigid_motion():
    s = _map("star_fine")
    t = _rotated_copy(s)
    r = morph(s, t)
    np.testing.assert_allclose(r.rotation, Q, atol=1e-9)
    assert np.abs(r.points - t.vertices).max() <= 1e-9 * _diag(t.vertices)


def _other_poles(sm):
    U = sm.sphere - sm.center
    S = (int(sm.south) + len(U) // 3) % len(U)
    N = int(np.argmin(U @ U[S]))
    assert {S, N}.isdisjoint({int(sm.south), int(sm.north)})
    return S, N


def test_landmarks_beat_poles_alignment():
    s = _map("star_fine")
    t = _rotated_copy(s, new_poles=_other_poles(s))
    L = [(i, i) for i in range(0, len(s.vertices), 211)]
    poles = morph(s, t)
    lm = morph(s, t, landmarks=L)
    rep = lm.report["landmarks"]
    idx = np.array(L)
    d_poles = np.linalg.norm(poles.points[idx[:, 0]] - t.vertices[idx[:, 1]], axis=1)
    d_lm = np.linalg.norm(lm.points[idx[:, 0]] - t.vertices[idx[:, 1]], axis=1)
    diag = _diag(t.vertices)
    assert d_poles.mean() > 0.1 * diag          # the wrong poles really mis-align
    assert d_lm.max() <= 1e-9 * diag            # the landmarks recover the true motion
    np.testing.assert_allclose(lm.rotation, Q, atol=1e-9)
    assert rep["before"]["deg_rms"] > 10 and rep["after"]["deg_rms"] < 1e-6
    np.testing.assert_allclose(rep["surface_distance"], d_lm / diag, atol=1e-15)
    assert rep["before"]["chord"].shape == (len(L),)


def test_landmark_refinement_on_inexact_pairs():
    # Pairs that no rotation matches: Kabsch minimises the chords, the refinement the angles.
    s = _map("star_fine")
    t = _rotated_copy(s, new_poles=_other_poles(s))
    n = len(s.vertices)
    L = [(i, (i + 7) % n) for i in range(0, n, 97)]
    rep = morph(s, t, landmarks=L).report["landmarks"]
    assert rep["method"] == "kabsch+geodesic"
    assert rep["after"]["deg_rms"] <= rep["kabsch"]["deg_rms"] + 1e-12
    assert rep["kabsch"]["chord_rms"] <= rep["after"]["chord_rms"] + 1e-12
    assert rep["after"]["deg_rms"] < rep["before"]["deg_rms"]


def test_single_landmark_spins_about_the_poles():
    s = _map("star_fine")
    t = _rotated_copy(s)
    # Moving the target's theta = 0 meridian (path reduced to the poles, so the meridian comes from
    # theta) spins the 'poles' alignment about the axis; one landmark must undo the spin.
    t2 = dataclasses.replace(t, theta=np.mod(t.theta + 1.2, 2 * np.pi),
                             path=np.array([t.south, t.north]))
    i = int(np.argmax(np.abs(s.phi - np.pi / 2) < 0.3))   # a landmark away from the poles
    rep = morph(s, t2, landmarks=[(i, i)]).report["landmarks"]
    assert rep["method"] == "poles+landmark spin"
    assert rep["before"]["deg"][0] > 10
    assert rep["after"]["deg"][0] < 1e-6
    np.testing.assert_allclose(morph(s, t2, landmarks=[(i, i)]).rotation, Q, atol=1e-6)


def test_landmark_fit_is_a_proper_rotation():
    # Mirrored pairs: the best orthogonal fit is a reflection, which the guard must refuse.
    s = _map("star_fine")
    M = np.diag([1.0, 1.0, -1.0])
    t = dataclasses.replace(s, sphere=(s.sphere - s.center) @ M + s.center)
    L = [(i, i) for i in range(0, len(s.vertices), 113)]
    r = morph(s, t, landmarks=L)
    assert np.isclose(np.linalg.det(r.rotation), 1.0)
    np.testing.assert_allclose(r.rotation @ r.rotation.T, np.eye(3), atol=1e-12)
    assert r.report["landmarks"]["after"]["deg_max"] > 1.0     # a mirror cannot be matched


def test_landmark_index_checked():
    s = _map("star")
    with pytest.raises(ValueError):
        morph(s, s, landmarks=[(0, len(s.vertices))])


# ---------------------------------------------------------------------------------- primitives

def test_locate_matches_brute_force():
    V, T = D.icosphere(3)
    rng = np.random.default_rng(3)
    Q_ = rng.normal(size=(500, 3))
    tri, bary, stats = locate_on_sphere(Q_, V, T)
    assert stats["missed"] == 0
    M = np.stack([V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]], axis=2)
    C = np.einsum("mij,nj->nmi", np.linalg.inv(M), Q_ / np.linalg.norm(Q_, axis=1)[:, None])
    brute = np.argmax(C.min(axis=2), axis=1)
    np.testing.assert_array_equal(tri, brute)
    hit = np.einsum("ni,nij->nj", bary, V[T[tri]])
    # The hit point lies on the ray.
    u = Q_ / np.linalg.norm(Q_, axis=1)[:, None]
    assert np.abs(np.cross(hit, u)).max() < 1e-12
    assert (bary >= 0).all() and np.allclose(bary.sum(axis=1), 1)


def test_point_mesh_distance_matches_brute_force():
    V, T = D.star(2)
    rng = np.random.default_rng(5)
    X = rng.normal(size=(200, 3)) * 0.8
    d = point_mesh_distance(X, V, T, k=1)
    rows = np.repeat(np.arange(len(X)), len(T))
    t = np.tile(np.arange(len(T)), len(X))
    cp = closest_point_on_triangles(X[rows], V[T[t, 0]], V[T[t, 1]], V[T[t, 2]])
    brute = np.linalg.norm(X[rows] - cp, axis=1).reshape(len(X), -1).min(axis=1)
    np.testing.assert_allclose(d, brute, atol=1e-14)


def test_closest_point_on_triangle_cases():
    A = np.zeros((4, 3))
    B = np.array([[1.0, 0, 0]] * 4)
    C = np.array([[0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0], [2.0, 0, 0]])   # last one degenerate
    X = np.array([[0.2, 0.2, 3.0],    # above the face
                  [2.0, -1.0, 0.0],   # beyond vertex B
                  [-1.0, 0.5, 1.0],   # beside edge CA
                  [1.5, 1.0, 0.0]])   # near the degenerate segment
    cp = closest_point_on_triangles(X, A, B, C)
    np.testing.assert_allclose(cp, [[0.2, 0.2, 0], [1, 0, 0], [0, 0.5, 0], [1.5, 0, 0]], atol=1e-15)
    # Never farther than any sample of the triangle.
    rng = np.random.default_rng(0)
    A, B, C = rng.normal(size=(3, 300, 3))
    P = rng.normal(size=(300, 3)) * 2
    cp = closest_point_on_triangles(P, A, B, C)
    u = rng.random((2000, 2))
    u[u.sum(1) > 1] = 1 - u[u.sum(1) > 1]
    S = A[:, None] + u[None, :, :1] * (B - A)[:, None] + u[None, :, 1:] * (C - A)[:, None]
    assert (np.linalg.norm(cp - P, axis=1) <= np.linalg.norm(S - P[:, None], axis=2).min(1) + 1e-12).all()


def test_two_step_frames_star_to_maze():
    """A -> sphere -> B in A's frame: A's own sphere, then the target rigidly moved onto A's sphere
    frame (to_source_frame). The intermediate must not be the rotated image on B's sphere."""
    from core.morph import to_source_frame
    s, t = _map("star"), _map("maze")
    r = morph(s, t, report=False)
    cA, cB = np.asarray(s.center), np.asarray(t.center)
    u = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)          # noqa: E731
    own = u(np.asarray(s.sphere) - cA)
    np.testing.assert_allclose(r.source_points, to_source_frame(r.points, r.rotation, s, t))
    # second half: small per-vertex turn about A's sphere centre
    swing = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", own, u(r.source_points - cA)), -1, 1)))
    assert swing.mean() < 30.0, swing.mean()
    # rigid: undoing it puts every point back on the target surface, pairwise distances kept
    back = cB + (r.source_points - cA) @ r.rotation.T
    np.testing.assert_allclose(back, r.points, atol=1e-12 * _diag(t.vertices))
    d = point_mesh_distance(back, t.vertices, t.triangles)
    assert d.max() <= 1e-9 * _diag(t.vertices)
    i = np.arange(0, len(back), 7)
    np.testing.assert_allclose(np.linalg.norm(r.source_points[i, None] - r.source_points[None, i], axis=2),
                               np.linalg.norm(r.points[i, None] - r.points[None, i], axis=2), atol=1e-12)
