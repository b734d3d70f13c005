"""Boundary map: fold-free, covering, on the sphere of eq. (1), valid atlas, clear refusals.

The checks below recompute orientation, coverage and radius themselves rather than trusting the
report, so a wrong report cannot make them pass.
"""
import json
import time
from pathlib import Path

import numpy as np
import pytest

import core
from core import dissection
from core.io import read_mesh
from demo_scenes import domains

MESHES = Path(__file__).parent / "data" / "meshes"
GOOD = sorted(p for p in (MESHES / "good").iterdir() if p.suffix in (".off", ".ply") and p.name != "bunny.off")
BAD = sorted(p for p in (MESHES / "bad").iterdir() if p.suffix == ".off")


def _areas(V, T):
    return 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)


def assert_valid_map(m, V_input, area_ratio=1.0, check_uv=True):
    P, T, c, r = m.sphere, m.triangles, m.center, m.radius
    Vw = m.vertices
    # every triangle faces outward on the sphere, none degenerate
    a, b, d = (P[T[:, i]] - c for i in range(3))
    det = np.einsum("ij,ij->i", a, np.cross(b, d)) / r ** 3
    assert (det > 1e-12).all(), f"{int((det <= 1e-12).sum())} flipped triangles"
    assert (_areas(P, T) > 1e-12 * r * r).all()
    # coverage: the signed solid angles sum to 4 pi (degree 1)
    au, bu, du = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (a, b, d))
    num = np.einsum("ij,ij->i", au, np.cross(bu, du))
    den = 1 + (au * bu).sum(1) + (bu * du).sum(1) + (du * au).sum(1)
    assert abs(2 * np.arctan2(num, den).sum() / (4 * np.pi) - 1) < 1e-9
    # on the sphere of eq. (1): 4 pi r^2 = lambda A
    A = _areas(Vw, T).sum()
    assert np.isclose(r, np.sqrt(area_ratio * A / (4 * np.pi)), rtol=1e-12)
    assert np.allclose(np.linalg.norm(P - c, axis=1), r, rtol=1e-9, atol=0)
    rep = m.report
    assert rep["flipped"] == 0 and rep["degenerate"] == 0 and abs(rep["coverage"] - 1) < 1e-9
    # labels cover every triangle, and the shell is a topological disc
    assert m.labels.shape == (len(T),) and set(np.unique(m.labels)) <= {0, 1, 2, 3}
    shell = T[m.labels == core.SHELL]
    if len(shell):
        e = np.sort(np.concatenate([shell[:, [0, 1]], shell[:, [1, 2]], shell[:, [2, 0]]]), axis=1)
        ue, cnt = np.unique(e, axis=0, return_counts=True)
        assert np.unique(shell).size - len(ue) + len(shell) == 1, "shell Euler characteristic != 1"
        bnd = ue[cnt == 1]
        assert np.all(np.bincount(bnd.ravel())[np.unique(bnd)] == 2), "shell boundary is not a simple loop"
    if check_uv:
        uv = m.uv
        assert uv.shape == (len(T), 3, 2)
        assert uv.min() >= 0 and uv.max() <= 1
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        assert (area > 0).all(), f"{int((area <= 0).sum())} UV triangles with non-positive area"
        assert rep["uv_flipped"] == 0
        assert np.ptp(uv[:, :, 0], axis=1).max() < 0.5, "UV triangle wider than half the atlas"
        # the seam is the path: its corners sit at u = 0 right of it and u = 1 left of it
        side = dissection.path_sides(T, m.path)
        u = uv[:, :, 0]
        assert (side != 0).any() and np.allclose(u[side > 0], 1) and np.allclose(u[side < 0], 0)
        # and the atlas is v = phi / pi per corner
        assert np.allclose(uv[:, :, 1], m.phi[T] / np.pi)
    # the path is the theta = 0 meridian from S to N along mesh edges, a simple path
    path = np.asarray(m.path)
    assert path[0] == m.south and path[-1] == m.north and len(path) >= 3
    assert np.unique(path).size == path.size
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    key = set((e[:, 0] * len(P) + e[:, 1]).tolist())
    pe = np.sort(np.stack([path[:-1], path[1:]], axis=1), axis=1)
    assert all(k in key for k in (pe[:, 0] * len(P) + pe[:, 1]).tolist()), "a path step is not a mesh edge"
    assert np.allclose(m.theta[path[1:-1]], 0)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_icospheres(k):
    V, T = domains.icosphere(k)
    m = core.map_surface(V, T)
    assert_valid_map(m, V)
    # a sphere maps (nearly) onto itself once relaxed
    assert m.report["angle_distortion_mean_deg"] < 1.0


@pytest.mark.parametrize("name", sorted(domains.PAPER_DOMAINS))
def test_paper_domains(name):
    V, T = domains.domain(name)
    m = core.map_surface(V, T)
    assert_valid_map(m, V)
    r = m.report
    # targets: p95 |log area ratio| <= 1.5, mean |d angle| <= 15 deg. The star's creases cost
    # angle under the near-isochoric membrane, so it is held to 20.
    assert r["area_distortion_p95"] <= 1.5
    assert r["angle_distortion_mean_deg"] <= (20 if name == "star" else 15)
    # the relaxed map is no worse than the paper's lat-long chart
    assert r["area_distortion_p95"] <= r["paper_map"]["area_distortion_p95"] + 1e-9
    assert r["paper_map"]["flipped"] == 0 and r["paper_map"]["coverage"] == pytest.approx(1)


@pytest.mark.parametrize("name", ["c_tube", "dumbbell", "helix"])
def test_far_from_star_shaped(name):
    V, T = domains.domain(name)
    m = core.map_surface(V, T)
    assert_valid_map(m, V)


@pytest.mark.parametrize("path", GOOD, ids=lambda p: p.name)
def test_shared_good_meshes(path):
    V, T = read_mesh(path)
    m = core.map_surface(V, T)
    assert_valid_map(m, V)
    if "shuffled" in path.name:
        assert m.report["reoriented_triangles"] > 0


def test_relax_off_is_the_paper_map():
    V, T = domains.domain("maze")
    m = core.map_surface(V, T, relax=False)
    assert_valid_map(m, V)
    assert m.report["relaxed"] is False
    # without relaxation the sphere is exactly the lat-long chart
    fr = m.frame
    local = (m.sphere - m.center) @ fr.T / m.radius
    phi = np.arccos(np.clip(-local[:, 2], -1, 1))
    assert np.allclose(phi, m.phi, atol=1e-9)



def test_paper_chart_membrane_decompresses_the_tutte_start():
    # measured: with the barrier's exact curvature the maze's chart stopped at the 15-step cap
    # with area p95 1.63 (the Tutte start's energy only halved per step); with a third of it for
    # crushed triangles the same steps reach 0.71
    V, T = domains.domain("maze")
    m = core.map_surface(V, T, relax=False)
    assert_valid_map(m, V)
    assert m.report["path"] == "paper"
    assert m.report["paper_map"]["area_distortion_p95"] < 1.0

def _bump_disc(n=21, height=8.0):
    """A square grid disc whose middle rises as a tall, narrow column: most of its rest area sits
    in a few grid cells, which a Tutte embedding onto the square crowds."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = height * np.exp(-((u - 0.5) ** 2 + (v - 0.5) ** 2) / 0.005)
    X3 = np.stack([u.ravel(), v.ravel(), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    T = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    rim = np.flatnonzero((u.ravel() % 1 == 0) | (v.ravel() % 1 == 0))
    return X3, T, rim


def test_reweighted_tutte_start_opens_a_crowded_column_and_stays_bijective():
    from core import membrane
    X3, T, rim = _bump_disc()
    X, _ = membrane.tutte(len(X3), T, rim, X3[rim, :2], X3)
    X2 = membrane.tutte_reweighted(X, T, rim, X3)
    rest = _areas(X3, T)
    worst = []
    for Y in (X, X2):
        e1, e2 = Y[T[:, 1]] - Y[T[:, 0]], Y[T[:, 2]] - Y[T[:, 0]]
        a = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        assert (a > 0).all()                          # bijective onto the square
        assert np.array_equal(Y[rim], X3[rim, :2])    # the boundary stays where it was put
        worst.append(((a / a.sum()) / (rest / rest.sum())).min())
    # measured: the most crowded triangle's area share 0.011 -> 0.065 of its rest share
    assert worst[1] > 3 * worst[0]


def test_second_reweighting_round_opens_a_still_crowded_start_further(monkeypatch):
    # one round leaves this column at max stretch 2.7; with the threshold below that, the second
    # round runs on the first round's weights (measured: worst area share 0.065 -> 0.13)
    from core import membrane
    X3, T, rim = _bump_disc()
    X, _ = membrane.tutte(len(X3), T, rim, X3[rim, :2], X3)
    monkeypatch.setattr(membrane, "REWEIGHT_ABOVE", 1.0)
    rest = _areas(X3, T)
    worst, stretch = [], []
    for rounds in (1, 2):
        Y = membrane.tutte_reweighted(X, T, rim, X3, rounds=rounds)
        e1, e2 = Y[T[:, 1]] - Y[T[:, 0]], Y[T[:, 2]] - Y[T[:, 0]]
        a = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        assert (a > 0).all()
        assert np.array_equal(Y[rim], X3[rim, :2])
        worst.append(((a / a.sum()) / (rest / rest.sum())).min())
        stretch.append(membrane._area_stretch(Y, T, X3, len(X3)).max())
    assert worst[1] > 1.5 * worst[0] and stretch[1] < stretch[0]
    # an uncrowded start is left alone: the round count does not matter then
    monkeypatch.setattr(membrane, "REWEIGHT_ABOVE", 4.0)
    Y1 = membrane.tutte_reweighted(X, T, rim, X3, rounds=1)
    assert np.array_equal(membrane.tutte_reweighted(X, T, rim, X3, rounds=3), Y1)


def test_paper_chart_of_a_sphere_is_nearly_isometric():
    # the membrane measures strain in the sphere's metric (eq. 1 pulled back to the plane), so the
    # chart of a round mesh is close to an isometry before any relaxation. A round mesh has no
    # principal axis: its poles are on z, not where rounding in a BLAS kernel puts them
    from demo_scenes.domains import icosphere_with_faces
    V, T = icosphere_with_faces(1000, exact=True)
    m = core.map_surface(V, T, relax=False)
    assert_valid_map(m, V)
    assert m.report["path"] == "paper"
    assert abs(m.frame[2] @ [0, 0, 1]) > 1 - 1e-9
    assert m.report["paper_map"]["area_distortion_p95"] < 0.12
    assert m.report["paper_map"]["angle_distortion_mean_deg"] < 3.0


BAD_EXPECT = {
    "double_torus_genus2.off": ["genus 2", "genus 0"],
    "torus_quad_genus1.off": ["genus 1"],
    "elephant_with_holes_open.off": ["open", "106 holes"],
    "open_cube.off": ["open", "1 hole"],
    "bones_26_components.off": ["26", "components"],
    "degenerate_triangles.off": ["open", "1 hole", "4 zero-area triangles"],
}


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_shared_bad_meshes_refused(path):
    V, T = read_mesh(path)
    with pytest.raises(core.MeshError) as ei:
        core.map_surface(V, T)
    for word in BAD_EXPECT[path.name]:
        assert word in str(ei.value), str(ei.value)


def _tet():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    T = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return V, T


def _octa():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    T = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return V, T


@pytest.mark.parametrize("mesh", [_tet, _octa], ids=["tetrahedron", "octahedron"])
def test_very_coarse_meshes_map(mesh):
    V, T = mesh()
    m = core.map_surface(V, T)
    assert_valid_map(m, V)
    # too coarse to dissect: the fold-free start maps them directly (no subdivided copies)
    assert m.report["path"] == "hierarchical" and m.report["paper_map"]["dissected"] is False
    assert m.report["subdivided_for_layout"] == 0


@pytest.mark.parametrize("s", [1e-6, 1e6])
def test_scale_invariance(s):
    V, T = domains.domain("star")
    m1 = core.map_surface(V, T)
    ms = core.map_surface(V * s, T)
    assert_valid_map(ms, V * s)
    # same quality as at size 1 (the pole choice may break a symmetric tie differently)
    for k in ("angle_distortion_mean_deg", "area_distortion_p95"):
        assert ms.report[k] == pytest.approx(m1.report[k], rel=0.05, abs=0.05)


def test_area_ratio_axis_poles_progress():
    V, T = domains.domain("revolution")
    calls = []
    m = core.map_surface(V, T, area_ratio=2.0, axis="y", progress=lambda s, f: calls.append((s, f)))
    assert_valid_map(m, V, area_ratio=2.0)
    assert m.vertices[m.south, 1] == V[:, 1].min() and m.vertices[m.north, 1] == V[:, 1].max()
    assert calls and all(0.0 <= f <= 1.0 for _, f in calls) and calls[-1] == ("done", 1.0)
    s, n = 5, 300
    mp = core.map_surface(V, T, poles=(s, n))
    assert mp.south == s and mp.north == n
    assert_valid_map(mp, V)
    with pytest.raises(core.MeshError, match="poles"):
        core.map_surface(V, T, poles=(3, 3))


def test_welds_unwelded_soup_and_reorients_inward():
    V, T = domains.icosphere(2)
    soup = V[T.ravel()]                      # every triangle with its own three vertices (STL)
    Ts = np.arange(len(soup)).reshape(-1, 3)[:, ::-1]   # and wound inward
    m = core.map_surface(soup, Ts)
    assert m.report["welded_vertices"] == len(soup) - len(V)
    assert m.report["reoriented_triangles"] == len(T)
    assert m.vertex_map.shape == (len(soup),)
    assert np.allclose(m.vertices[m.vertex_map], soup)
    assert_valid_map(m, soup)


def test_zero_area_triangle_inside_closed_mesh():
    V, T = domains.icosphere(2)
    # split edge (a, b) of triangle (a, b, c) at its midpoint m and flip m-c to a-b: this leaves
    # the flat triangle (a, m, b) of zero area inside an otherwise valid closed mesh
    a, b, c = T[0]
    other = np.flatnonzero(((T == a) | (T == b)).sum(axis=1) == 2)
    other = other[other != 0][0]
    d = [v for v in T[other] if v not in (a, b)][0]
    mid = len(V)
    V2 = np.vstack([V, 0.5 * (V[a] + V[b])])
    # triangle (a,b,c) stays; (b,a,d) becomes (b,m,d) + (m,a,d); add (a,m,b) ... closed again
    T2 = np.vstack([np.delete(T, [other], axis=0), [[b, mid, d], [mid, a, d]]])
    # now edge a-b has only triangle (a,b,c); close it with the zero-area triangle (b, a, m)
    T2 = np.vstack([T2, [[b, a, mid]]])
    m = core.map_surface(V2, T2)
    assert m.report["degenerate_input_triangles"] == 1
    assert_valid_map(m, V2)


def _two_tets_sharing_a_vertex():
    V, T = _tet()
    V2 = np.vstack([V, V[1:] * -1.0])
    T2 = np.vstack([T, np.where(T == 0, 0, T + 3)[:, ::-1]])
    return V2, T2


@pytest.mark.parametrize("V, T, words", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), ["empty"]),
    (np.ones((4, 2)), np.array([[0, 1, 2]]), ["(n, 3)"]),
    (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]), _tet()[1], ["NaN", "1 vert"]),
    (_tet()[0], np.array([[0, 1, 2, 3]]), ["(m, 3)"]),
    (_tet()[0], _tet()[1] + 1, ["outside", "3 triangles"]),
    (_tet()[0], _tet()[1].astype(float) + 0.5, ["integer"]),
    (np.vstack([_tet()[0], [[5, 5, 5]]]), _tet()[1], ["1 loose vert"]),
    (_tet()[0], np.vstack([_tet()[1], _tet()[1][:1]]), ["duplicate faces"]),
    (*_two_tets_sharing_a_vertex(), ["non-manifold", "vertices"]),
])
def test_bad_arrays_refused(V, T, words):
    with pytest.raises(core.MeshError) as ei:
        core.map_surface(V, T)
    for w in words:
        assert w in str(ei.value), str(ei.value)


def test_non_manifold_edge_refused():
    V, T = _tet()
    # a third triangle on edge (0, 1), closed off by a second tetrahedron on the same edge
    V2 = np.vstack([V, [[0.5, -1, 0.3], [0.5, -1, -0.3]]])
    T2 = np.vstack([T, [[0, 1, 4], [1, 5, 4], [0, 4, 5], [0, 5, 1]]])
    with pytest.raises(core.MeshError, match="more than two triangles"):
        core.map_surface(V2, T2)


def test_mesh_error_is_value_error():
    assert issubclass(core.MeshError, ValueError)


def _cone_with_ngon_base(k=32):
    """Blender's cone primitive after loop triangulation: apex, a ring, and the base n-gon split
    into a fan of thin triangles from one ring vertex (no centre vertex)."""
    a = 2 * np.pi * np.arange(k) / k
    V = np.vstack([np.c_[np.cos(a), np.sin(a), -np.ones(k)], [[0, 0, 1.0]]])
    side = np.c_[np.arange(k), (np.arange(k) + 1) % k, np.full(k, k)]
    base = np.c_[np.zeros(k - 2, int), np.arange(2, k), np.arange(1, k - 1)]
    return V, np.vstack([side, base])


@pytest.mark.parametrize("axis", [None, "z", "x"])
def test_cone_with_fan_base(axis):
    V, T = _cone_with_ngon_base()
    m = core.map_surface(V, T, axis=axis)
    assert_valid_map(m, V)


@pytest.mark.parametrize("name, min_folded, max_moved", [("hand.off", 1, None), ("oblong.off", 5, None)])
def test_chart_with_a_few_folds_is_repaired_locally(name, min_folded, max_moved):
    # measured: the paper's chart of hand.off folds a chord triangle or two on the sphere, the
    # oblong's 7 in an inverted patch of long chart triangles, which kernel moves cannot untangle
    # (the patch's rings wind twice round their kernels, coverage 2). The gnomonic Floater map of
    # the folded patch's hemisphere repairs both (surface._repair tries it first; kernel moves,
    # atlas.repair_folds, are its fallback and have their own test below). Both keep the paper
    # route, fold-free on the sphere and in the atlas.
    V, T = read_mesh(MESHES / "good" / name)
    for relax in (False, True):
        m = core.map_surface(V, T, relax=relax)
        assert_valid_map(m, V)
        rep = m.report
        assert rep["path"] == "paper+repair" and rep["uv_flipped"] == 0
        pm = rep["paper_map"]    # honest: the paper's own chart folded
        assert pm["folded_or_crushed"] >= min_folded and pm["flipped"] > 0
        assert "repaired locally" in pm["failure"]
        assert 0 < pm["repaired_vertices"] <= (max_moved or len(m.vertices) - 1)


def test_repair_folds_moves_only_what_folds_and_fails_cleanly():
    from core import atlas, quality
    V, T = domains.icosphere_with_faces(1000, exact=True)
    P = V / np.linalg.norm(V, axis=1, keepdims=True)
    assert (quality.chord_orientation(P, T) > 0).all()
    # push two non-adjacent vertices across their rings: their stars fold
    Q = P.copy()
    nb = {int(x) for x in T[(T == 0).any(axis=1)].ravel()}
    far = next(v for v in range(1, len(P)) if v not in nb and P[v] @ P[0] < 0.5)
    for v in (0, far):
        ring = np.unique(T[(T == v).any(axis=1)])
        Q[v] = Q[ring[ring != v][0]] * 2 - Q[v]
        Q[v] /= np.linalg.norm(Q[v])
    folded = quality.chord_orientation(Q, T) <= 1e-11
    assert folded.sum() >= 2
    R = atlas.repair_folds(Q, T, np.array([5]), 1e-11)
    assert R is not None and (quality.chord_orientation(R, T) > 1e-11).all()
    assert np.allclose(np.linalg.norm(R, axis=1), 1)
    moved = np.flatnonzero((R != Q).any(axis=1))
    assert set(moved.tolist()) <= set(np.unique(T[folded]).tolist())
    # a fold among fixed vertices only cannot be repaired: None, for the caller's fallback
    assert atlas.repair_folds(Q, T, np.unique(T[folded]), 1e-11) is None


def test_untangle_gnomonic_repairs_a_mirrored_cap_and_keeps_the_rest():
    from core import atlas, quality
    V, T = domains.icosphere_with_faces(1000, exact=True)
    P = V / np.linalg.norm(V, axis=1, keepdims=True)
    # mirror a cap of radius 0.35 rad about a great circle through its centre: every triangle
    # inside is inverted, the ones on its rim are tangled
    c = P[0]
    cap = P @ c > np.cos(0.35)
    e1 = np.cross(c, np.eye(3)[np.argmin(np.abs(c))]); e1 /= np.linalg.norm(e1)
    Q = P.copy()
    Q[cap] -= 2 * np.outer(Q[cap] @ e1, e1)
    folded = quality.chord_orientation(Q, T) <= 1e-11
    assert folded.sum() > 20
    far = np.flatnonzero(P @ c < 0.4)
    R = atlas.untangle_gnomonic(Q, T, far[:1], 1e-11)
    assert R is not None and (quality.chord_orientation(R, T) > 1e-11).all()
    assert np.allclose(np.linalg.norm(R, axis=1), 1)
    assert abs(quality.solid_angles(R, T).sum() / (4 * np.pi) - 1) < 1e-9
    assert np.array_equal(R[far], Q[far])     # beyond the patch's hemisphere nothing moves
    # every fixed vertex that would have to move: None, for the caller's fallback
    assert atlas.untangle_gnomonic(Q, T, np.flatnonzero(cap), 1e-11) is None


@pytest.mark.parametrize("name, seed", [("oblong", 3), ("hand", 1)])
def test_repaired_chart_keeps_a_fold_free_atlas(name, seed):
    # measured: jittered by 0.2% of their size, the repaired sphere's own lat-long folds 5 (oblong)
    # and 1-3 (hand) UV triangles; the atlas then stays the paper's fold-free chart instead of the
    # map taking the fold-free start
    V, T = read_mesh(MESHES / "good" / f"{name}.off")
    V = V + np.random.default_rng(seed).normal(scale=2e-3 * np.ptp(V, axis=0).max(), size=V.shape)
    m = core.map_surface(V, T, relax=False)
    assert_valid_map(m, V)
    assert m.report["path"] == "paper+repair" and m.report["paper_map"]["folded_or_crushed"] > 0


def test_slivers_get_an_equilateral_rest_shape_and_the_map_converges():
    """5% of the hand's triangles split in three round a point 1e-9 (relative) off an edge's
    midpoint: 1e-10-area slivers, as a T-junction repair leaves them. They kept near-singular rest
    shapes (membrane.REST_SLIVER was 1e-10): the relaxation ran ~400 steps to its hard budget and
    raised area p95 from the chart's 1.95 to 3.44. Now it converges (measured 11 steps, p95 0.77)."""
    V, T = read_mesh(str(MESHES / "good" / "hand.off"))[:2]
    V, T = np.asarray(V, float), np.asarray(T, np.int64)
    pick = np.random.default_rng(3).random(len(T)) < 0.05
    a, b, c = T[pick].T
    mid = 0.5 * (V[a] + V[b])
    P = mid + 1e-9 * ((V[a] + V[b] + V[c]) / 3 - mid)
    k = len(V) + np.arange(pick.sum())
    T2 = np.concatenate([T[~pick], np.stack([a, b, k], 1), np.stack([b, c, k], 1), np.stack([c, a, k], 1)])
    V2 = np.vstack([V, P])
    m = core.map_surface(V2, T2)
    assert m.report["relax"]["stopped"] == "converged", m.report["relax"]
    assert m.report["area_distortion_p95"] <= 1.5
    assert_valid_map(m, V2)


def test_elongated_tube_is_charted_at_its_graph_diameter_first():
    """A thin helix, an elongated tube: its poles are the ends of a graph diameter from
    the start (the principal axis's extremes lie off the tube's ends), where the chart does not
    crush, and relaxed with the area term it is the map."""
    V, T = domains.helix(turns=3, n_along=300, radius=0.06, n_around=10)
    m = core.map_surface(V, T)
    r = m.report
    assert r["path"] == "paper" and r["crush_retry"] is None, r["crush_retry"]
    assert {m.south, m.north} == set(core.surface._pole_pairs(
        m.vertices, m.triangles, None, None, dissection.adjacency(len(V), T, V)[0])[-1])
    assert r["area_distortion_p95"] <= core.surface.FAIR_AREA_P95
    assert_valid_map(m, V)


def test_chart_crushed_off_the_ends_is_retried_at_a_graph_diameter(monkeypatch):
    """The same helix taken for a shape that is not elongated (surface.ELONGATED out of reach): the
    paper's first pole pair lies off the tube's ends and its Tutte start crushes a few per cent of
    the triangles (CRUSH_RETRY); the retry at the ends of a graph diameter makes the map."""
    monkeypatch.setattr(core.surface, "ELONGATED", 1e12)
    V, T = domains.helix(turns=3, n_along=300, radius=0.06, n_around=10)
    m = core.map_surface(V, T)
    r = m.report
    assert r["path"] == "paper" and "crushes" in r["crush_retry"], r["crush_retry"]
    assert {m.south, m.north} == set(core.surface._pole_pairs(
        m.vertices, m.triangles, None, None, dissection.adjacency(len(V), T, V)[0])[-1])
    assert r["area_distortion_p95"] <= core.surface.FAIR_AREA_P95
    assert_valid_map(m, V)


def test_relaxation_that_ends_past_the_area_target_keeps_a_fair_start(monkeypatch):
    """From a start within the area target, a relaxation ending past it (the thin coil's: area
    p95 1.37 -> 1.71) returns the start, and says so."""
    from core import membrane, quality, surface
    V, T = domains.icosphere(3)
    P0 = V / np.linalg.norm(V, axis=1, keepdims=True)
    B, Ar, _ = membrane.rest_shapes(V, T, 1.0)
    worse = P0.copy()
    worse[:len(V) // 3] *= np.array([1.0, 1.0, 0.05])      # squash a cap: far past the target
    worse /= np.linalg.norm(worse, axis=1, keepdims=True)
    assert quality.area_p95(P0, T, Ar) <= surface.FAIR_AREA_P95 < quality.area_p95(worse, T, Ar)

    def fake(P, *a, **k):
        return worse, dict(steps=3, stopped="converged", seconds=0.0, energies=[]), None
    monkeypatch.setattr(membrane, "newton_sphere", fake)
    P, info = surface._relax(P0, T, B, Ar, (1.0, 0.1), "hierarchical", 64.0, 64.0,
                             surface.relax_budget(len(T), 0.0), lambda s, f: None)
    assert P is P0 and info["start_kept"]


def test_paper_relaxation_from_a_fair_start_keeps_to_its_soft_budget(monkeypatch):
    """The paper-membrane relaxation of a start within the area target that converges outside it
    hands over to the area term only for the soft budget left: with its budget spent, the start is
    the map (no area-term run), and with a step left, the area run gets at most that."""
    from core import membrane, quality, surface
    V, T = domains.icosphere(3)
    P0 = V / np.linalg.norm(V, axis=1, keepdims=True)
    B, Ar, _ = membrane.rest_shapes(V, T, 1.0)
    worse = P0.copy()
    worse[:len(V) // 3] *= np.array([1.0, 1.0, 0.05])
    worse /= np.linalg.norm(worse, axis=1, keepdims=True)
    assert quality.area_p95(P0, T, Ar) <= surface.FAIR_AREA_P95 < quality.area_p95(worse, T, Ar)
    calls = []

    def fake(P, T_, B_, A_, material, opts, **k):
        calls.append(opts)
        return worse, dict(steps=3, stopped="converged", seconds=0.0, energies=[], energy_start=1.0), None
    monkeypatch.setattr(membrane, "newton_sphere", fake)
    spent = surface.RelaxBudget(soft_steps=3.5, max_steps=30)
    P, info = surface._relax(P0, T, B, Ar, (1.0, 0.1), "paper", 64.0, None, spent, lambda s, f: None)
    assert P is P0 and info["start_kept"] and len(calls) == 1 and calls[0].area == 0
    calls.clear()
    P, info = surface._relax(P0, T, B, Ar, (1.0, 0.1), "paper", 64.0, None,
                             surface.RelaxBudget(soft_steps=5.5, max_steps=30), lambda s, f: None)
    assert len(calls) == 2 and calls[1].area > 0 and calls[1].max_steps == 2
    assert P is P0 and info["start_kept"]       # the area run's map is still outside the target


def _planar_tube(C, r, k):
    """A closed tube of k-gon rings around the planar (z = 0) centre line C, with a one-vertex tip
    at radius r beyond each end (the last two vertices; each end ring fans to its tip)."""
    tg = np.gradient(C, axis=0)
    tg /= np.linalg.norm(tg, axis=1, keepdims=True)
    up = np.broadcast_to([0.0, 0.0, 1.0], C.shape)
    return _swept_tube(C, r, k, frames=(np.cross(tg, up), up))


def test_poles_at_one_position_map():
    # a C-shaped tube whose two tips are moved to one point: distinct vertices at one position,
    # the ends of its graph diameter (where the crush retry puts the poles on a finer C). The pole
    # frame's axis S -> N was 0/0: every sphere position NaN, reported as a paper map, 0 flips
    r = 0.1
    t = np.linspace(r, 2 * np.pi - r, 60)
    V, T = _planar_tube(np.stack([np.cos(t), np.sin(t), 0 * t], 1), r, 8)
    V[-2:] = V[-2:].mean(axis=0)
    m = core.map_surface(V, T, poles=(len(V) - 2, len(V) - 1))
    assert np.isfinite(m.sphere).all()
    assert_valid_map(m, V)


def test_tube_bend_collapsed_to_a_point_maps():
    # a U-tube whose bend radius is the tube's radius: the bend's inner side is one point (edges
    # of length ~1e-17, 36 zero-area triangles). Tutte's 1/length weights made the Laplacian
    # numerically singular (cholespy: "Matrix is not positive definite!"), and the zero-area
    # triangles' area ratios of ~1e17 made the area p95 read 34 for a map at 0.2
    r, legs = 0.1, 10
    s = np.linspace(0, np.pi, 21)
    x = np.linspace(1, 0, legs)[:-1]
    C = np.vstack([np.stack([x, np.full(legs - 1, -r), 0 * x], 1),
                   np.stack([-r * np.sin(s), -r * np.cos(s), 0 * s], 1),
                   np.stack([x[::-1], np.full(legs - 1, r), 0 * x], 1)])
    V, T = _planar_tube(C, r, 8)
    m = core.map_surface(V, T)
    assert m.report["degenerate_input_triangles"] == 36
    assert_valid_map(m, V)
    assert m.report["area_distortion_p95"] <= 1.5


def test_poles_index_the_input_vertices_of_a_welded_mesh():
    # an unwelded input (an STL soup, a Blender mesh with split vertices): the user's poles are
    # input indices. They were taken as welded indices: refused as out of range ("0..161" for a
    # 960-vertex input) or, when in range, silently other vertices
    V, T = domains.icosphere(2)
    soup, Ts = V[T.ravel()], np.arange(3 * len(T)).reshape(-1, 3)
    s, n = int(np.argmin(soup[:, 2])), int(np.argmax(soup[:, 0]))
    m = core.map_surface(soup, Ts, poles=(s, n))
    assert m.vertex_map[s] == m.south and m.vertex_map[n] == m.north
    assert np.array_equal(m.vertices[m.south], soup[s]) and np.array_equal(m.vertices[m.north], soup[n])
    assert_valid_map(m, soup)
    twin = int(np.flatnonzero((soup == soup[s]).all(axis=1))[1])     # another corner at S
    for poles, words in (((s, twin), "one vertex"), ((1.5, 3), "vertex indices"), ((0, len(soup)), "0..959")):
        with pytest.raises(core.MeshError, match=words):
            core.map_surface(soup, Ts, poles=poles)


def test_branch_tips_tell_a_tube_from_a_shape_with_limbs():
    """dissection.branch_tips from a graph diameter's end: 1 on a coiled tube (the crush retry is
    then tried whatever the first chart crushes), one per limb at least on a creature."""
    def tips(V, T):
        A = dissection.adjacency(len(V), T, V)[0]
        far = int(np.argmax(dissection.bfs_distance(A, 0)))
        return dissection.branch_tips(A, int(np.argmax(dissection.bfs_distance(A, far))))
    assert tips(*domains.helix(turns=3, n_along=300, radius=0.06, n_around=10)) == 1
    with np.load(Path(__file__).parent / "data" / "creatures" / "quadruped_small.npz") as z:
        assert tips(z["vertices"], z["triangles"]) >= 5      # four legs and a head at least


def test_elongated_tube_is_a_long_tube_not_a_round_shape_or_a_creature():
    from core.linalg import triangle_areas
    from core.surface import _diameter, _elongated_tube

    def elongated(V, T):
        A = dissection.adjacency(len(V), T, V)[0]
        return _elongated_tube(A, _diameter(A, 0), float(triangle_areas(V, T).sum()))
    assert not elongated(*domains.icosphere(3))
    assert elongated(*domains.helix(turns=3, n_along=300, radius=0.06, n_around=10))
    with np.load(Path(__file__).parent / "data" / "creatures" / "quadruped_small.npz") as z:
        assert not elongated(z["vertices"], z["triangles"])


def _swept_tube(C, r, k, frames=None):
    """A closed tube of k-gon rings round the centre line C, a one-vertex tip at r beyond each end
    (the last two vertices; each end ring fans to its tip). The rings' vertex j sits at angle
    2 pi j / k in the ring's frame (n, b): `frames`, else parallel-transport frames (vertex j then
    stays on one column that does not turn round the tube; then outward-facing)."""
    tg = np.gradient(C, axis=0)
    tg /= np.linalg.norm(tg, axis=1, keepdims=True)
    own = frames is None
    if own:
        n = [np.cross(tg[0], np.eye(3)[np.argmin(np.abs(tg[0]))])]
        for t in tg[1:]:
            v = n[-1] - (n[-1] @ t) * t
            n.append(v / np.linalg.norm(v))
        n = np.array(n)
        n[0] /= np.linalg.norm(n[0])
        frames = (n, np.cross(tg, n))
    n, b = frames
    a = 2 * np.pi * np.arange(k) / k
    rings = C[:, None] + r * (np.cos(a)[None, :, None] * n[:, None] + np.sin(a)[None, :, None] * b[:, None])
    V = np.vstack([rings.reshape(-1, 3), C[0] - r * tg[0], C[-1] + r * tg[-1]])
    i, j = np.arange(len(C) - 1)[:, None] * k, np.arange(k)[None, :]
    a0, a1 = i + j, i + (j + 1) % k
    T = np.vstack([np.stack([a0, a1, a1 + k], -1).reshape(-1, 3),
                   np.stack([a0, a1 + k, a0 + k], -1).reshape(-1, 3)])
    j, last = j[0], (len(C) - 1) * k
    T = np.vstack([T, np.stack([np.full(k, len(V) - 2), (j + 1) % k, j], 1),
                   np.stack([np.full(k, len(V) - 1), last + j, last + (j + 1) % k], 1)])
    if own:      # outward-facing
        vol = np.einsum("ij,ij->i", V[T[:, 0]], np.cross(V[T[:, 1]], V[T[:, 2]])).sum()
        T = T if vol > 0 else T[:, ::-1].copy()
    return V, T


def test_thin_coil_chart_that_folds_from_its_twist_is_untwisted():
    """A thin coil (3 turns, tube radius 0.01, 12 around, 300 rings): the paper's chart
    folds on the sphere (its seam winds round the tube, so its rings twist against each other and
    wide chord triangles fold where the great circles sag). Untwisted (atlas.untwist_theta) the
    start has no fold, and it relaxes, with the area weight following the tube's stretch, to area
    p95 <= 1 (measured 0.84 in 4 steps; the local repair of the twisted chart gave 1.16 in 21)."""
    t = np.linspace(0, 6 * np.pi, 300)
    V, T = _swept_tube(np.stack([np.cos(t), np.sin(t), 0.35 * t / (2 * np.pi)], 1), 0.01, 12)
    m = core.map_surface(V, T)
    r = m.report
    assert r["paper_map"]["folded_or_crushed"] > 0 and r["untwisted_folded"][0] == 0, r["paper_map"]
    assert r["path"] == "paper+untwist" and r["relax"]["stopped"] == "converged", r["relax"]
    assert r["area_distortion_p95"] <= 1.0
    assert_valid_map(m, V)


def test_frenet_swept_coil_is_untwisted_along_its_columns():
    """A coil swept with Frenet frames (demo_scenes.domains.helix, like Blender's Screw modifier: its
    columns turn round the tube relative to parallel transport), 4 turns, radius 0.02, 8 around,
    with the user's poles on its end rings (the principal axis's extremes): the chart folds; the
    harmonic untwist follows the tube's geometry, not the columns, and leaves more folds than the
    columns mode, whose few are repaired locally. Before: the fold-free start, 135 steps to the
    time budget and area p95 2.2. (At its graph diameter's ends, map_surface's own poles for an
    elongated tube, the seam runs along a column and the chart does not fold.)"""
    V, T = domains.helix(turns=4, n_along=300, radius=0.02, n_around=8)
    poles = core.surface._pole_pairs(V, T, None, None, dissection.adjacency(len(V), T, V)[0])[0]
    m = core.map_surface(V, T, poles=poles)
    r = m.report
    harmonic, columns = r["untwisted_folded"]
    assert 0 < columns < harmonic, r["untwisted_folded"]
    assert r["path"] == "paper+untwist" and r["paper_map"]["repaired_vertices"] > 0
    assert r["area_distortion_p95"] <= core.surface.FAIR_AREA_P95
    assert_valid_map(m, V)


def test_coil_with_jittered_rings_is_untwisted_along_its_columns():
    """A thin coil (4 turns, radius 0.03, 12 around, 400 rings) whose vertices are moved round the
    tube by up to 0.3 of a ring edge: the rings are no longer aligned, the harmonic untwist folds
    thousands of triangles, the columns mode a few, which are repaired locally; the map then meets
    area target (without the columns mode: the fold-free start, to its time budget at p95 2.1)."""
    t = np.linspace(0, 8 * np.pi, 400)
    C = np.stack([np.cos(t), np.sin(t), 0.35 * t / (2 * np.pi)], 1)
    V, T = _swept_tube(C, 0.03, 12)
    tg = np.gradient(C, axis=0)
    tg /= np.linalg.norm(tg, axis=1, keepdims=True)
    ring = np.arange(len(V) - 2) // 12
    side = np.cross(tg[ring], V[:-2] - C[ring])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    jitter = np.random.default_rng(1).uniform(-1, 1, len(V) - 2) * 0.3 * (2 * np.pi * 0.03 / 12)
    V[:-2] += jitter[:, None] * side
    m = core.map_surface(V, T)
    r = m.report
    harmonic, columns = r["untwisted_folded"]
    assert columns < harmonic, r["untwisted_folded"]
    assert r["path"] == "paper+untwist" and r["area_distortion_p95"] <= 1.0
    assert_valid_map(m, V)


REPRO = r"""
import hashlib, json, sys
sys.path[:0] = [ROOT, ROOT + "/tests"]
import numpy as np
from core import map_surface, surface
from core.io import read_mesh
from core.linalg import unique_edges
from test_embedding import _creature


def subdivide(V, T):
    # midpoint 1-to-4 split: more than 5000 vertices, so BLAS would thread the relaxation's dots
    e = unique_edges(T)
    key = {(int(a), int(b)): len(V) + i for i, (a, b) in enumerate(e)}
    mid = lambda a, b: np.array([key[(min(x, y), max(x, y))] for x, y in zip(a, b)])
    a, b, c = T.T
    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    T4 = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.vstack([V, 0.5 * (V[e[:, 0]] + V[e[:, 1]])]), T4


def plain(x):
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items() if k != "seconds"}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


out = []
saved = surface.SLACK_TRIANGLE_STEPS, surface.FIRST_STEPS
fandisk = read_mesh(ROOT + "/tests/data/meshes/good/fandisk.off")
for (V, T), binding in ((subdivide(*_creature("octopus_small")), True), (fandisk, False)):
    if binding:      # the step budget binds: the soft budget's stop is exercised too
        surface.SLACK_TRIANGLE_STEPS, surface.FIRST_STEPS = 0.0, -np.inf
    m = map_surface(V, T)
    surface.SLACK_TRIANGLE_STEPS, surface.FIRST_STEPS = saved
    h = hashlib.sha256()
    for a in (m.sphere, m.uv, m.labels, m.phi, m.theta, m.path):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(json.dumps(plain(m.report), sort_keys=True).encode())
    out.append((h.hexdigest(), m.report["path"], m.report["relax"]["steps"], m.report["relax"]["stopped"]))
print(json.dumps(out))
"""


def _map_in_a_fresh_process(threads):
    import os
    import subprocess
    import sys
    root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads))
    r = subprocess.run([sys.executable, "-c", f"ROOT = {root!r}\n" + REPRO], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip().splitlines()[-1]


def test_same_input_same_map_in_fresh_processes_under_load_and_any_thread_count():
    """The map is a function of the input and the options: two fresh processes, one beside a busy
    process and with other BLAS thread counts, give the same sphere, uv, labels and report
    (timings aside) bit for bit, on both routes, with the step budget binding."""
    import subprocess
    import sys
    first = _map_in_a_fresh_process(1)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        second = _map_in_a_fresh_process(2)
    finally:
        busy.kill()
        busy.wait()
    assert first == second
    (_, route, steps, stopped), (_, route2, _, _) = json.loads(first)
    assert route == "hierarchical" and steps == 1 and stopped == "soft budget", first
    assert route2 == "paper", first
