"""Input checks (core/mesh.py): welding closes cracks only; it never glues a closed surface to
itself (a valid mesh touching itself at a point is not refused as non-manifold)."""
import numpy as np
import pytest

import core
from core.io import read_mesh
from core import dissection
from core.mesh import check_closed_genus0, edge_triangles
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


@pytest.mark.parametrize("case", ["shuffled", "inward", "soup"])
def test_checks_edge_table_is_that_of_the_oriented_mesh(case):
    """map_surface takes the mesh's edge table from the check (with_table): after re-orienting a
    shuffled winding (and an inward one), and after welding a soup and splitting its touching
    point again, it must be the table of the triangles returned."""
    V, T = read_mesh(MESHES / "good" / "blobby_shuffled_orientation.off")
    if case == "inward":
        T = T[:, ::-1]
    if case == "soup":
        W, U, _, _ = kissing_c(2)
        V, T = W[U.ravel()], np.arange(3 * len(U)).reshape(-1, 3)
        T[::2] = T[::2, ::-1]                     # and every other triangle wound the wrong way
    Vc, Tc, info, table = check_closed_genus0(V, T, with_table=True)
    assert info["reoriented_triangles"] > 0
    if case == "soup":
        assert info["welded_vertices"] > 0 and len(Vc) == len(W)
    for got, ref in zip(table, edge_triangles(Tc)):
        assert np.array_equal(got, ref)
    edges, tri_edge, edge_tris = table
    # each edge's two triangles both hold it, at the side the table names
    for side in range(3):
        e = edges[tri_edge[:, side]]
        ab = np.sort(Tc[:, [side, (side + 1) % 3]], axis=1)
        assert np.array_equal(e, ab)
    assert (np.sort(Tc[edge_tris[:, 0]], axis=1)[:, :, None] == edges[:, None, :]).any(axis=1).all()
    assert (edge_tris[:, 0] < edge_tris[:, 1]).all()


def test_shell_disc_from_the_edge_table_releases_the_same_triangles():
    """make_shell_disc with the mesh's edge table (no sort per round) gives the labels of the
    sorting version, or the same refusal: on shells cut out of a sphere by a noisy plane (pieces,
    pinched vertices, holes)."""
    V, T = domains.icosphere(3)
    _, T, _, table = check_closed_genus0(V, T, with_table=True)
    released = refused = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        f = V @ rng.normal(size=3) + 0.25 * rng.normal(size=len(V))
        labels = np.where((f[T] > 0).all(axis=1), 3, 2)
        out = []
        for tb in (None, table):
            try:
                out.append(dissection.make_shell_disc(T, labels.copy(), 3, 2, table=tb))
            except dissection.DissectionError as e:
                out.append(str(e))
        if isinstance(out[0], str):
            assert out[1] == out[0]
            refused += 1
        else:
            assert np.array_equal(out[0], out[1])
            released += int((out[0] == 3).sum() < (labels == 3).sum())
    assert released >= 2 and refused >= 2
