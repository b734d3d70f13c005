"""Input checks (core/mesh.py): welding closes cracks only; it never glues a closed surface to
itself (issue 8: two valid meshes touching themselves at a point were refused as non-manifold)."""
import numpy as np
import pytest

import core
from core.io import read_mesh
from core.mesh import check_closed_genus0
from demo_scenes import domains
from test_surface import MESHES, assert_valid_map


def kissing_c(sub=3):
    """A closed genus-0 capsule bent into a C until its two tips meet: the tip vertices are two
    distinct vertices at exactly the same position (the surface touches itself at one point)."""
    V, T = domains.icosphere(sub)
    V = V * np.array([3.0, 0.5, 0.5])
    a, b = int(np.argmin(V[:, 0])), int(np.argmax(V[:, 0]))
    th = np.pi * V[:, 0] / 3.0                     # x in [-3, 3] -> angle in [-pi, pi]
    R = 1.5 + V[:, 1]
    W = np.stack([R * np.cos(th), R * np.sin(th), V[:, 2]], axis=1)
    W[b] = W[a]                                    # sin(pi) != sin(-pi) in floating point
    return W, T, a, b


def test_closed_mesh_touching_itself_at_a_point_maps():
    V, T, a, b = kissing_c()
    assert np.array_equal(V[a], V[b]) and a != b
    m = core.map_surface(V, T)
    assert m.report["welded_vertices"] == 0
    assert len(m.vertices) == len(V) and m.vertex_map[a] != m.vertex_map[b]
    assert_valid_map(m, V)
    # the two coincident input vertices have distinct images on the sphere
    assert np.linalg.norm(m.sphere[a] - m.sphere[b]) > 0.1 * m.radius


def test_open_seam_is_welded_but_a_touching_point_is_not():
    # the C, plus one triangle whose three vertices are duplicated (an unwelded seam): only the
    # duplicated boundary vertices are welded, the touching tips stay two vertices
    V, T, a, b = kissing_c(2)
    t = T[5]
    V2 = np.vstack([V, V[t]])
    T2 = T.copy()
    T2[5] = len(V) + np.arange(3)
    Vw, Tw, info = check_closed_genus0(V2, T2)
    assert info["welded_vertices"] == 3
    assert len(Vw) == len(V)
    assert info["vertex_map"][a] != info["vertex_map"][b]


def test_elephant_still_refused_with_its_holes():
    V, T = read_mesh(MESHES / "bad" / "elephant_with_holes_open.off")
    with pytest.raises(core.MeshError, match="open surface: 106 holes"):
        check_closed_genus0(V, T)


def test_two_vertices_across_an_edge_at_one_position_map():
    # vertex b, opposite vertex a across the edge (c, d), moved onto a: the triangles (a, c, d) and
    # (b, d, c) coincide face to face. Welding a and b would put (a, c) and (a, d) in 4 triangles.
    V, T = domains.icosphere(2)
    a, c, d = T[0]
    other = np.flatnonzero((T == c).any(axis=1) & (T == d).any(axis=1))
    other = other[other != 0][0]
    b = [v for v in T[other] if v not in (c, d)][0]
    V = V.copy()
    V[b] = V[a]
    m = core.map_surface(V, T)
    assert m.report["welded_vertices"] == 0
    assert_valid_map(m, V)
    assert np.linalg.norm(m.sphere[a] - m.sphere[b]) > 1e-3 * m.radius


def test_two_spheres_sharing_one_vertex_are_refused_naming_it():
    """The C's tips glued into one vertex: every edge has two triangles, but the vertex has two
    separate fans of triangles (non-manifold), and the message names it."""
    V, T, a, b = kissing_c(2)
    T = np.where(T == b, a, T)
    T = T - (T > b)                       # vertex b is gone
    V = np.delete(V, b, axis=0)
    a = a - (a > b)
    with pytest.raises(core.MeshError, match=rf"non-manifold: 1 vertices where separate sheets touch \(e.g. vertices \[?{a}"):
        check_closed_genus0(V, T)


def test_triangle_soup_touching_itself_at_a_point_maps():
    """The C as an unwelded export (every corner its own vertex): welding closes it, and the weld
    that glued its two tips into one non-manifold vertex is undone (one vertex per fan)."""
    V, T, a, b = kissing_c(2)
    S = V[T.ravel()]
    U = np.arange(3 * len(T)).reshape(-1, 3)
    Vw, Tw, info = check_closed_genus0(S, U)
    assert len(Vw) == len(V) and len(Tw) == len(T)
    assert info["welded_vertices"] == len(S) - len(V)
    vm = info["vertex_map"]
    tip_a, tip_b = np.flatnonzero((T == a).ravel()), np.flatnonzero((T == b).ravel())
    # the soup corners of each tip share one vertex, and the two tips stay apart
    assert len(set(vm[tip_a])) == 1 and len(set(vm[tip_b])) == 1 and vm[tip_a[0]] != vm[tip_b[0]]
    m = core.map_surface(S, U)
    assert_valid_map(m, S)
    ia, ib = m.vertex_map[tip_a[0]], m.vertex_map[tip_b[0]]
    assert np.linalg.norm(m.sphere[ia] - m.sphere[ib]) > 0.1 * m.radius


def test_glued_tips_stay_refused_when_a_seam_is_welded_elsewhere():
    """A vertex non-manifold as given is the input's, not the weld's: still refused by name."""
    V, T, a, b = kissing_c(2)
    T = np.where(T == b, a, T)
    T = T - (T > b)
    V = np.delete(V, b, axis=0)
    a = a - (a > b)
    t = int(np.flatnonzero((T == a).any(axis=1))[0])    # an unwelded seam at the glued vertex
    V2 = np.vstack([V, V[T[t]]])
    T2 = T.copy()
    T2[t] = len(V) + np.arange(3)
    with pytest.raises(core.MeshError, match=r"non-manifold: 1 vertices where separate sheets touch"):
        check_closed_genus0(V2, T2)
