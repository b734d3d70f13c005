"""map_tet_mesh: a tet mesh the user already has, mapped onto the ball on its own tets (the
boundary by the sharing test, fixed at the sphere map), and the tet mesh files (meshio)."""
import numpy as np
import pytest

import core
from core import MeshError, map_tet_mesh
from core.io import read_tet_mesh, write_ball, write_tet_mesh
from core.tetmesh import check_tet_mesh, sharing_faces
from core.tetrahedra import grid_tets, signed_volumes

meshio = pytest.importorskip("meshio")

FORMATS = [("box.msh", "gmsh22"), ("box.msh", "gmsh"), ("box.vtu", None), ("box.vtk", None),
           ("box.mesh", None)]


def warped_box(n=4):
    """A Kuhn grid of [-1, 1]^3, bent and sheared (all tets stay positive), its nodes shuffled
    so that the user's numbering is not the grid's."""
    X, T = grid_tets(n, n, n, lo=(-1, -1, -1), hi=(1, 1, 1))
    on_box = (np.abs(X) == 1).any(axis=1)
    x, y, z = X.T
    X = np.c_[x + 0.15 * np.sin(np.pi * y / 2), y * (1 + 0.2 * z), z + 0.1 * x * x]
    perm = np.random.default_rng(3).permutation(len(X))
    inv = np.argsort(perm)
    return X[perm], inv[T], on_box[perm]


@pytest.fixture(scope="module")
def box_map():
    X, T, on_box = warped_box()
    return X, T, on_box, map_tet_mesh(X, T)


def test_sharing_test_finds_the_box_surface():
    X, T, on_box = warped_box(4)
    F = sharing_faces(T)
    assert len(F) == 6 * 2 * 4 * 4                     # two triangles per grid square
    assert np.array_equal(np.unique(F), np.flatnonzero(on_box))
    # outward: the faces enclose the solid's volume with positive orientation
    a, b, c = X[F[:, 0]], X[F[:, 1]], X[F[:, 2]]
    enclosed = np.einsum("ij,ij->", a, np.cross(b, c)) / 6
    assert enclosed == pytest.approx(signed_volumes(X, T).sum(), rel=1e-12)


def test_map_keeps_the_users_mesh(box_map):
    X, T, on_box, d = box_map
    n = len(X)
    r = d.report
    assert np.array_equal(d.tet_vertices[:n], X)         # the user's nodes first, in order
    assert r["inverted_final"] == 0 and (signed_volumes(d.ball, d.tets) > 0).all()
    assert r["min_volume_ratio"] >= 1e-3
    # every boundary node at its sphere-map position, the rest strictly inside the sphere
    S = d.surface.sphere[d.surface.vertex_map]
    bidx = np.flatnonzero(on_box)
    assert np.abs(d.ball[bidx] - S).max() <= 1e-9 * d.surface.radius
    assert r["boundary_deviation"] <= 1e-9
    dist = np.linalg.norm(d.ball - d.surface.center, axis=1) / d.surface.radius
    assert np.allclose(dist[bidx], 1.0, atol=1e-12)
    assert (dist[~d.boundary] < 1 - 1e-6).all()
    assert np.array_equal(d.boundary[:n], on_box) and not d.boundary[n:].any()
    # the splits: every user tet is the union of its children, unsplit tets are the user's
    parent = r["parent"]
    assert len(parent) == len(d.tets) and np.all(np.diff(parent) >= 0)
    kids = np.bincount(parent, minlength=len(T))
    assert (kids >= 1).all() and r["split_tets"] == int((kids > 1).sum())
    assert r["new_tets"] == len(d.tets) - len(T) and r["new_nodes"] == len(d.ball) - n
    vol = np.bincount(parent, signed_volumes(d.tet_vertices, d.tets), minlength=len(T))
    assert np.allclose(vol, signed_volumes(X, T), rtol=1e-9)
    one = kids[parent] == 1
    assert np.array_equal(d.tets[one], T[parent[one]])


def test_to_ball_and_from_ball(box_map):
    X, T, _, d = box_map
    assert np.allclose(d.to_ball(X), d.ball[:len(X)], atol=1e-9)
    rng = np.random.default_rng(0)
    t = rng.integers(0, len(T), 200)
    w = rng.dirichlet(np.ones(4), 200)
    P = np.einsum("ij,ijk->ik", w, X[T[t]])              # points inside the user's tets
    Q = d.to_ball(P)
    assert np.isfinite(Q).all()
    assert (np.linalg.norm(Q - d.surface.center, axis=1) <= d.surface.radius * (1 + 1e-9)).all()
    assert np.allclose(d.from_ball(Q), P, atol=1e-9)


@pytest.mark.parametrize("name,fmt", FORMATS)
def test_file_round_trip_and_ball_written_back(tmp_path, box_map, name, fmt):
    X, T, _, d = box_map
    path = tmp_path / name
    write_tet_mesh(path, X, T, file_format=fmt, cell_data={"region": np.arange(len(T)) % 3},
                   point_data={"temperature": X[:, 2] * 10})
    src = read_tet_mesh(path)
    own = {"box.vtu": "vtu", "box.vtk": "vtk", "box.mesh": "medit"}
    assert src.file_format == (fmt or own[name])
    assert np.array_equal(src.tets, T)
    assert np.allclose(src.nodes, X, rtol=0, atol=1e-14)
    d2 = map_tet_mesh(src.nodes, src.tets)
    assert d2.report["inverted_final"] == 0
    out = tmp_path / ("ball_" + name)
    write_ball(out, d2, src)
    back = read_tet_mesh(out)
    assert back.file_format == src.file_format
    assert np.array_equal(back.tets, d2.tets)
    assert np.allclose(back.nodes, d2.ball, rtol=0, atol=1e-12)
    assert np.allclose(back.nodes[:len(X)], d2.ball[:len(X)], rtol=0, atol=1e-12)
    if not name.endswith(".mesh"):                        # Medit has no named cell data
        assert np.array_equal(back.cell_data["parent"].astype(int), d2.report["parent"])
        assert np.allclose(back.point_data["temperature"][:len(X)], X[:, 2] * 10)
        # a new node inside a user tet takes the value interpolated there (linear in z)
        new = d2.tet_vertices[len(X):]
        assert np.allclose(back.point_data["temperature"][len(X):], new[:, 2] * 10, atol=1e-9)


def test_file_without_tets_is_refused(tmp_path):
    X, T, _ = warped_box(2)
    F = sharing_faces(T)
    path = tmp_path / "skin.vtu"
    meshio.write(str(path), meshio.Mesh(X, [("triangle", F)]))
    with pytest.raises(MeshError, match=rf"no tetrahedra .* it has {len(F)} triangle"):
        read_tet_mesh(path)


def test_inverted_tet_refused_by_name():
    X, T, _ = warped_box(3)
    T = T.copy()
    T[7, [2, 3]] = T[7, [3, 2]]
    with pytest.raises(MeshError, match=rf"^1 of {len(T)} tets are inverted .*e\.g\. tets 7\)"):
        map_tet_mesh(X, T)


def test_all_negative_orientation_is_turned_around():
    X, T, _ = warped_box(3)
    K, turned = check_tet_mesh(X, T[:, [1, 0, 2, 3]])[1:]
    assert turned == len(T) and (signed_volumes(X, K) > 0).all()


def torus_tets():
    """A square ring of 8 grid cells around a hole: a solid torus."""
    X, T = grid_tets(3, 3, 1)
    c = X[T].mean(axis=1)
    hole = (np.abs(c[:, 0] - 0.5) < 1 / 6) & (np.abs(c[:, 1] - 0.5) < 1 / 6)
    return X, T[~hole]


def test_genus_one_boundary_refused_by_name():
    X, T = torus_tets()
    with pytest.raises(MeshError, match=r"boundary .*genus 1, needs genus 0"):
        map_tet_mesh(X, T)


@pytest.mark.parametrize("case,message", [
    ("unused", r"^1 unused nodes are in no tet \(e\.g\. nodes 64\)"),
    ("duplicate", r"^1 duplicate tets .*e\.g\. tets 162\)"),
    ("nan", r"^1 nodes have NaN or inf coordinates \(e\.g\. nodes 5\)"),
    ("index", r"^2 tets index nodes outside 0\.\.63 \(e\.g\. tets 0, 1\)"),
    ("flat", r"^1 of 163 tets have zero volume"),
    ("repeat", r"^1 tets repeat a node \(e\.g\. tets 4\)"),
    ("twin", r"^1 nodes coincide with another node \(e\.g\. nodes 64\)"),
    ("two parts", r"boundary .*2 separate components"),
])
def test_bad_tet_meshes_refused_with_counts(case, message):
    X, T, _ = warped_box(3)
    if case == "unused":
        X = np.vstack([X, [5.0, 5.0, 5.0]])
    elif case == "duplicate":
        T = np.vstack([T, T[11, [1, 0, 3, 2]]])
    elif case == "nan":
        X = X.copy(); X[5, 1] = np.nan
    elif case == "index":
        T = T.copy(); T[0, 0] = 64; T[1, 2] = -1
    elif case == "flat":
        a, b, c = T[0, :3]
        X = np.vstack([X, (X[a] + X[b] + X[c]) / 3])   # a node in the plane of three others
        T = np.vstack([T, [a, b, c, len(X) - 1]])
    elif case == "repeat":
        T = T.copy(); T[4, 3] = T[4, 0]
    elif case == "twin":
        X = np.vstack([X, X[9]]); T = T.copy()       # one tet of node 9 takes its twin
        k = np.flatnonzero((T == 9).any(axis=1))[0]
        T[k][T[k] == 9] = len(X) - 1
    elif case == "two parts":
        T = np.vstack([T, T + len(X)]); X = np.vstack([X, X + 5.0])
    with pytest.raises(MeshError, match=message):
        map_tet_mesh(X, T)


def test_exported_from_core():
    assert core.map_tet_mesh is map_tet_mesh and "map_tet_mesh" in core.__all__



def test_plan_path_through_the_users_mesh(box_map):
    X, T, _, d = box_map
    path = d.plan_path([-0.6, -0.5, -0.4], [0.6, 0.5, 0.5], samples=50)
    assert np.allclose(path.points[[0, -1]], [[-0.6, -0.5, -0.4], [0.6, 0.5, 0.5]])
    assert (path.clearance[1:-1] > 0).all() and np.isfinite(d.to_ball(path.points)).all()


def test_file_with_other_solid_cells_is_refused(tmp_path):
    X, T, _ = warped_box(2)
    path = tmp_path / "mixed.vtu"
    hexa = np.array([[0, 1, 2, 3, 4, 5, 6, 7]])
    meshio.write(str(path), meshio.Mesh(X, [("tetra", T), ("hexahedron", hexa)]))
    with pytest.raises(MeshError, match=r"besides its tetrahedra the file has 1 hexahedron cells"):
        read_tet_mesh(path)


def test_tetgen_mesh_of_a_real_shape(tmp_path):
    """TetGen's mesh of a blob (CGAL data), its boundary kept (-Y), through a gmsh 2.2 file."""
    tetgen = pytest.importorskip("tetgen")
    from core.io import read_mesh
    from core.mesh import check_closed_genus0
    V, T, _ = check_closed_genus0(
        *read_mesh("tests/data/meshes/good/blobby_shuffled_orientation.off"))
    nodes, elem = tetgen.TetGen(V, T.astype(np.int32)).tetrahedralize(switches="pq1.4YQ")[:2]
    write_tet_mesh(tmp_path / "blob.msh", nodes, elem, file_format="gmsh22")
    src = read_tet_mesh(tmp_path / "blob.msh")
    d = map_tet_mesh(src.nodes, src.tets)
    r = d.report
    assert r["boundary_faces"] == len(T) and r["boundary_nodes"] == len(V)
    assert r["inverted_final"] == 0 and (signed_volumes(d.ball, d.tets) > 0).all()
    assert r["min_volume_ratio"] >= 1e-3
    assert np.array_equal(d.tet_vertices[:len(src.nodes)], src.nodes)
    b = np.flatnonzero(d.boundary)
    assert b.max() < len(src.nodes)
    S = d.surface.sphere[d.surface.vertex_map]
    assert np.abs(d.ball[b] - S).max() <= 1e-9 * d.surface.radius


def test_stuck_tets_refined_until_valid():
    """TetGen's hand (bench/tetmesh.py's held-out row): slivers with four boundary corners
    under the flat wrist, which the sphere map leaves inverted. With the boundary fixed, the
    untangling stalled with one sub-tet inverted; splitting the edges from the free nodes
    near it to the boundary and starting again makes the map valid."""
    tetgen = pytest.importorskip("tetgen")
    from core.io import read_mesh
    from core.mesh import check_closed_genus0, signed_volume
    V, T, _ = check_closed_genus0(*read_mesh("tests/data/meshes/good/hand.off"))
    a = abs(signed_volume(V, T)) / (0.6 * 20_000)
    nodes, elem = tetgen.TetGen(V, T.astype(np.int32)).tetrahedralize(
        switches=f"pq1.4/15a{a:.6g}YQ")[:2]
    d = map_tet_mesh(nodes, elem)
    r = d.report
    assert r["interior"]["refined_vertices"] > 0 and "links" in r["interior"]["repair"]
    assert r["inverted_final"] == 0 and (signed_volumes(d.ball, d.tets) > 0).all()
    assert r["min_volume_ratio"] >= 1e-3
    assert np.array_equal(d.tet_vertices[:len(nodes)], nodes)
