"""Inside mapping (solid -> ball) and path planning: properties checked with independent code
(signed volumes, sphere radii, winding numbers, brute-force distances)."""
import os
import re
import sys

import numpy as np
import pytest

import core
from core.domain import map_interior
from core.interior import count_inverted
from core.io import read_mesh
from core.mesh import MeshError
from core.queries import closest_point_triangles, SurfaceLocator, TetLocator, winding_number
from core.tetrahedra import grid_tets, boundary_faces, signed_volumes
from demo_scenes import domains as D

MESHES = "tests/data/meshes/good/"
SHAPES = ["revolution", "maze", "maze7", "star", "hand.off", "blobby_shuffled_orientation.off", "dumbbell",
          "c_tube", "helix", "oblong.off"]
# coarse tets keep the interior solve at a second or two per shape
EDGE = {"maze": 0.12, "maze7": 0.1}


def _load(name):
    if name.endswith((".off", ".ply")):
        return read_mesh(MESHES + name)
    return D.domain(name)


_CACHE = {}

# fTetWild (the route for self-intersecting surfaces) is not deterministic, so the tests that
# take it store its tets (the map's own tet cache) and see the same interior every run.
TET_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "tets")


def _dm(name):
    if name not in _CACHE:
        V, T = _load(name)
        _CACHE[name] = core.map_domain(V, T, tet_edge_length=EDGE.get(name, 0.15))
    return _CACHE[name]


def _vol(X, tets):
    a, b, c, d = (X[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def _interior_points(dm, k=300, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.integers(0, dm.tets.shape[0], k)
    w = rng.dirichlet(np.ones(4), k)
    return np.einsum("ij,ijk->ik", w, dm.tet_vertices[dm.tets[t]])


@pytest.mark.parametrize("name", SHAPES)
def test_ball_boundary_and_no_inverted_tets(name):
    dm = _dm(name)
    s = dm.surface
    rep = dm.report
    # every tet vertex on a boundary face of the tet mesh lies on the sphere
    bF = boundary_faces(dm.tets)
    bv = np.unique(bF)
    r = np.linalg.norm(dm.ball[bv] - s.center, axis=1)
    assert np.all(np.abs(r - s.radius) < 1e-9 * s.radius)
    # boundary triangles keep their outward orientation on the sphere
    a, b, c = (dm.ball[bF[:, i]] - s.center for i in range(3))
    assert np.all(np.einsum("ij,ij->i", a, np.cross(b, c)) > 0)
    # tets are positive in the input and in the ball
    assert np.all(_vol(dm.tet_vertices, dm.tets) > 0)
    assert np.all(_vol(dm.ball, dm.tets) > 0)
    assert rep["inverted_final"] == 0
    assert isinstance(rep["inverted_start"], int) and rep["inverted_start"] >= 0
    assert rep["start"] == "springs"
    assert rep["tets"] == dm.tets.shape[0] > 100
    assert rep["min_volume_ratio"] > 0 and rep["p5_volume_ratio"] >= rep["min_volume_ratio"]
    if name in ("maze", "maze7"):      # the maze, the hardest domain: no near-flat tets
        assert rep["min_volume_ratio"] >= 1e-3
    assert rep["valid"] and rep["route"] == "conforming" and rep["conforming"]
    assert rep["min_volume_ratio"] >= 1e-3
    # the ball map extends the surface map: every input vertex is a tet vertex at its sphere
    # position, and the tet boundary is the input's triangles
    n = len(s.vertices)
    assert np.array_equal(dm.tet_vertices[:n], s.vertices) and np.array_equal(dm.ball[:n], s.sphere)
    key = lambda F: np.unique(np.sort(F, axis=1), axis=0)
    assert np.array_equal(key(bF), key(s.triangles))
    assert rep["surface_map_deviation"] <= 1e-12 and rep["surface_vertices_outside"] == 0
    for k in ("tetrahedralize", "split", "start", "queries"):
        assert rep["seconds"][k] >= 0
    # interior vertices are strictly inside the ball
    iv = np.setdiff1d(np.arange(dm.ball.shape[0]), bv)
    assert np.all(np.linalg.norm(dm.ball[iv] - s.center, axis=1) < s.radius)


@pytest.mark.parametrize("name", SHAPES)
def test_round_trip_and_outside(name):
    dm = _dm(name)
    P = _interior_points(dm)
    Q = dm.to_ball(P)
    assert np.all(np.isfinite(Q))
    assert np.all(np.linalg.norm(Q - dm.surface.center, axis=1) <= dm.surface.radius * (1 + 1e-12))
    P2 = dm.from_ball(Q)
    scale = np.ptp(dm.tet_vertices, axis=0).max()
    assert np.abs(P2 - P).max() <= 1e-9 * scale
    # tet vertices go to their ball images
    idx = np.arange(0, dm.ball.shape[0], 7)
    assert np.abs(dm.to_ball(dm.tet_vertices[idx]) - dm.ball[idx]).max() <= 1e-9 * dm.surface.radius
    far = dm.tet_vertices.max(axis=0) + scale
    assert np.all(np.isnan(dm.to_ball(far[None])))
    assert np.all(np.isnan(dm.from_ball((dm.surface.center + 1.5 * dm.surface.radius)[None])))


def _deep_pair(dm):
    """Two interior points far apart, each well inside (largest clearance among tet centroids
    in the two extreme halves along the main axis)."""
    C = dm.tet_vertices[dm.tets[::7]].mean(axis=1)   # a subsample keeps the distance query cheap
    clr = dm.clearance(C)
    axis = np.argmax(np.ptp(C, axis=0))
    lo, hi = np.percentile(C[:, axis], [25, 75])
    a = np.flatnonzero(C[:, axis] <= lo); b = np.flatnonzero(C[:, axis] >= hi)
    return C[a[np.argmax(clr[a])]], C[b[np.argmax(clr[b])]]


@pytest.mark.parametrize("name", SHAPES)
def test_path_stays_inside(name):
    dm = _dm(name)
    start, end = _deep_pair(dm)
    path = dm.plan_path(start, end, samples=120)
    assert path.points.shape == (120, 3) and path.ball_points.shape == (120, 3)
    assert np.array_equal(path.points[0], start) and np.array_equal(path.points[-1], end)
    assert np.all(path.clearance > 0)
    s = dm.surface
    assert np.all(winding_number(path.points, s.vertices, s.triangles) > 0.5)
    # clearance agrees with an independent brute-force distance on a few samples
    i = np.array([0, 30, 60, 119])
    P = np.repeat(path.points[i], len(s.triangles), axis=0)
    Tr = np.tile(s.triangles, (len(i), 1))
    Qp, _ = closest_point_triangles(P, s.vertices[Tr[:, 0]], s.vertices[Tr[:, 1]], s.vertices[Tr[:, 2]])
    brute = np.linalg.norm(Qp - P, axis=1).reshape(len(i), -1).min(axis=1)
    assert np.allclose(path.clearance[i], brute, rtol=1e-9, atol=1e-12)
    seg = np.linalg.norm(np.diff(path.points, axis=0), axis=1).sum()
    assert path.length == pytest.approx(seg) and path.length >= np.linalg.norm(end - start) * (1 - 1e-12)
    assert np.all(np.isfinite(path.curvature)) and path.curvature[0] == 0 and path.curvature[-1] == 0
    # the smooth path (the default) is inside, evenly sampled and less curved than the raw one
    assert path.smooth
    assert np.all(winding_number(path.raw_points, s.vertices, s.triangles) > 0.5)
    assert np.all(path.raw_clearance > 0)
    assert path.max_curvature < path.raw_max_curvature
    seg = np.linalg.norm(np.diff(path.points, axis=0), axis=1)
    if path.smooth_fallback == 0:
        assert seg.max() <= 1.01 * seg.min()            # equal arc length: a follower moves evenly
    raw = dm.plan_path(start, end, samples=120, smooth=False)
    assert not raw.smooth and np.array_equal(raw.points, path.raw_points)


def test_path_outside_point_raises():
    dm = _dm("star")
    inside = _interior_points(dm, 1)[0]
    outside = dm.tet_vertices.max(axis=0) * 3 + 1
    with pytest.raises(ValueError, match="start"):
        dm.plan_path(outside, inside)
    with pytest.raises(ValueError, match="end"):
        dm.plan_path(inside, outside)


def _twisted_box(n=6, degrees=150.0):
    X, tets = grid_tets(n, n, n, lo=(-0.5, -0.5, 0.0), hi=(0.5, 0.5, 1.0))
    bF = boundary_faces(tets)
    b = np.zeros(len(X), bool); b[bF.ravel()] = True
    th = np.radians(degrees) * X[:, 2]
    Xt = np.stack([np.cos(th) * X[:, 0] - np.sin(th) * X[:, 1],
                   np.sin(th) * X[:, 0] + np.cos(th) * X[:, 1], X[:, 2]], axis=1)
    return X, tets, b, Xt


def test_truss_inverts_twist_and_auto_does_not():
    # A box whose boundary is twisted by 150 degrees about its axis. A valid interior exists
    # (the twist itself), but the linear truss interpolates positions, not rotations, and
    # collapses the core: it inverts tets. 'auto' starts from the springs, which do not.
    X, tets, b, Xt = _twisted_box()
    assert count_inverted(Xt, tets) == 0            # a valid map with this boundary exists
    _, _, _, Yt, rep_t = map_interior(X, tets, b, Xt[b], interior="truss")
    assert rep_t["start"] == "truss"
    assert rep_t["inverted_start"] > 0 and rep_t["inverted_final"] == rep_t["inverted_start"]
    assert (signed_volumes(Yt, tets) <= 0).sum() == rep_t["inverted_start"]
    X2, t2, b2, Y, rep = map_interior(X, tets, b, Xt[b], interior="auto")
    assert rep["start"] == "springs" and rep["inverted_final"] == 0
    assert t2.shape == tets.shape and np.array_equal(b2, b)   # solved without refinement
    assert np.all(signed_volumes(Y, t2) > 0) and rep["min_volume_ratio"] >= 1e-3
    assert np.array_equal(Y[b], Xt[b])                 # boundary condition met exactly


def test_hyperelastic_from_identity():
    X, tets, b, Xt = _twisted_box(n=5, degrees=120.0)
    _, _, _, Y, rep = map_interior(X, tets, b, Xt[b], interior="hyperelastic")
    assert rep["hyperelastic_used"] and rep["hyperelastic"]["boundary_reached"]
    assert np.all(signed_volumes(Y, tets) > 0) and np.array_equal(Y[b], Xt[b])


def test_truss_exact_for_affine_boundary():
    # an affine boundary map is reproduced exactly by the truss (and is a valid map)
    X, tets = grid_tets(4, 4, 4)
    b = np.zeros(len(X), bool); b[boundary_faces(tets).ravel()] = True
    A = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]])
    _, _, _, Y, rep = map_interior(X, tets, b, X[b] @ A.T + 0.3, interior="auto")
    assert np.abs(Y - (X @ A.T + 0.3)).max() < 1e-6
    assert rep["inverted_start"] == 0 and not rep["hyperelastic_used"]


def test_closest_point_matches_sampling():
    rng = np.random.default_rng(3)
    A, B, C = rng.normal(size=(3, 200, 3))
    P = rng.normal(size=(200, 3)) * 2
    Q, bary = closest_point_triangles(P, A, B, C)
    assert np.allclose(bary.sum(axis=1), 1) and np.all(bary >= -1e-12)
    assert np.allclose(Q, bary[:, :1] * A + bary[:, 1:2] * B + bary[:, 2:] * C)
    w = rng.dirichlet(np.ones(3), 4000)
    S = w[None, :, :1] * A[:, None] + w[None, :, 1:2] * B[:, None] + w[None, :, 2:] * C[:, None]
    dmin = np.linalg.norm(S - P[:, None], axis=2).min(axis=1)
    assert np.all(np.linalg.norm(Q - P, axis=1) <= dmin + 1e-12)


def test_locators_on_grid():
    X, tets = grid_tets(3, 3, 3)
    loc = TetLocator(X, tets)
    rng = np.random.default_rng(0)
    P = rng.random((500, 3))
    t, bary = loc.locate(P)
    assert np.all(t >= 0)
    assert np.allclose(np.einsum("ij,ijk->ik", bary, X[tets[t]]), P)
    t2, _ = loc.locate(np.array([[1.5, 0.5, 0.5], [-0.01, 0.5, 0.5]]))
    assert np.all(t2 == -1)
    V, T = D.icosphere(2)
    sl = SurfaceLocator(V, T)
    d = sl.distance(np.array([[0, 0, 0], [0, 0, 3.0]]))
    assert d[1] == pytest.approx(2.0, abs=1e-9) and 0.9 < d[0] <= 1.0
    assert winding_number(np.array([[0, 0, 0.0], [0, 0, 3.0]]), V, T) == pytest.approx([1, 0], abs=1e-9)


def test_modes_progress_and_errors(monkeypatch):
    V, T = D.icosphere(2)
    calls = []
    dm = core.map_domain(V, T, tet_edge_length=0.2, interior="truss",
                         progress=lambda s, f: calls.append((s, f)))
    stages = {s for s, _ in calls}
    assert {"tetrahedralize", "truss", "queries"} <= stages
    assert all(0.0 <= f <= 1.0 for _, f in calls)
    assert dm.report["interior"] == "truss" and not dm.report["hyperelastic_used"]
    dm2 = core.map_domain(V, T, surface=dm.surface, tet_edge_length=0.2, interior="hyperelastic")
    assert dm2.surface is dm.surface and dm2.report["inverted_final"] == 0
    with pytest.raises(ValueError):
        core.map_domain(V, T, interior="spring")
    with pytest.raises(MeshError):
        core.map_domain(V, T[:-1], tet_edge_length=0.2)          # open surface
    with pytest.raises(ValueError, match="route"):
        core.map_domain(V, T, surface=dm.surface, route="tetwild")
    # the conforming route needs no fTetWild; the fallback says when it is missing
    monkeypatch.setitem(sys.modules, "pytetwild", None)          # import now fails
    assert core.map_domain(V, T, surface=dm.surface, tet_edge_length=0.2).report["valid"]
    with pytest.raises(ImportError, match="pytetwild"):
        core.map_domain(V, T, surface=dm.surface, tet_edge_length=0.2, route="fTetWild")


def test_tet_without_free_vertex_is_split():
    # a corner tet (three boundary faces, all six edges on the boundary) glued to a tet with a
    # free apex: the corner tet has no free vertex, so the boundary condition alone fixes it.
    # The split must give it one (face split of its interior face) and keep volume/boundary.
    from core.tetrahedra import split_fixed
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, 0.6, 0.6]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    tets = np.array([t if signed_volumes(X, t[None])[0] > 0 else t[[0, 1, 3, 2]] for t in tets])
    b = np.array([True, True, True, True, False])
    bF = boundary_faces(tets)
    assert b[tets].all(axis=1).sum() == 1
    s = split_fixed(X, tets, b)
    assert s.faces >= 1 and not s.boundary[s.tets].all(axis=1).any()   # every tet has a free vertex
    v = signed_volumes(s.X, s.tets)
    assert np.all(v > 0) and v.sum() == pytest.approx(signed_volumes(X, tets).sum())
    key = lambda F: {tuple(f) for f in np.sort(F, axis=1)}
    assert key(boundary_faces(s.tets)) == key(bF)                  # the boundary is untouched
    # each output tet lies in its parent, and the parents' volumes are split exactly
    assert np.allclose(np.bincount(s.parent, v), signed_volumes(X, tets))
    assert np.array_equal(s.X[:len(X)], X) and np.array_equal(s.boundary[:len(X)], b)


def test_fixed_interior_splits_and_never_moves_the_boundary():
    # the twisted box with its corner tets (four boundary vertices) and an interior edge
    # between two boundary vertices: fixed_interior splits them, keeps every boundary node at
    # its target, and ends valid; parents and the split count describe the new tets
    from core.interior import fixed_interior
    X, tets, b, Xt = _twisted_box(n=4, degrees=90.0)
    assert b[tets].all(axis=1).any()
    I = fixed_interior(X, tets, b, Xt[b])
    n = len(X)
    assert np.array_equal(I.vertices[:n], X) and np.array_equal(I.boundary[:n], b)
    assert not I.boundary[n:].any()
    assert np.array_equal(I.ball[np.flatnonzero(I.boundary)], Xt[b])     # exactly, never moved
    assert I.report.inverted == 0 and count_inverted(I.ball, I.tets) == 0
    assert I.report.min_volume_ratio >= 1e-3 and I.report.valid
    assert not I.boundary[I.tets].all(axis=1).any()
    v = signed_volumes(I.vertices, I.tets)
    assert np.all(v > 0) and np.allclose(np.bincount(I.parent, v, len(tets)), signed_volumes(X, tets))
    assert I.n_split == int((np.bincount(I.parent, minlength=len(tets)) > 1).sum()) > 0
    with pytest.raises(ValueError, match="targets"):
        fixed_interior(X, tets, b, Xt[b][:-1])


def test_repair_moves_misplaced_vertex_and_refines_locally():
    # the centre of a 2x2x2 box (its only free vertex) put outside a squashed box: the repair
    # must find its valid place (the squashed box is convex, so one exists)
    from core.interior import repair_interior, refine_around
    X, tets = grid_tets(2, 2, 2, lo=(-1, -1, -1), hi=(1, 1, 1))
    b = np.zeros(len(X), bool); b[boundary_faces(tets).ravel()] = True
    Yt = X.copy()
    Yt[:, 2] = np.where(X[:, 2] > 0, 0.2 * X[:, 2], X[:, 2])
    Y = X.copy(); Y[b] = Yt[b]; Y[~b] = [0.0, 0.0, 0.6]         # centre outside: inverted
    assert count_inverted(Y, tets) > 0
    X2, t2, b2, Y2, info = repair_interior(X, tets, b, Y)
    assert info["untangled"] and count_inverted(Y2, t2) == 0
    assert np.array_equal(Y2[b2], Yt[b])
    # the refinement used where untangling stalls: new free vertices around the inverted tets,
    # every tet split so that volumes add up in the rest mesh and in the ball alike
    X3, t3, b3, Y3, nnew = refine_around(X, tets, b, Y)
    assert nnew > 0 and len(X3) == len(X) + nnew and not b3[len(X):].any()
    assert np.all(signed_volumes(X3, t3) > 0)
    assert signed_volumes(X3, t3).sum() == pytest.approx(signed_volumes(X, tets).sum())
    assert signed_volumes(Y3, t3).sum() == pytest.approx(signed_volumes(Y, tets).sum())
    assert np.array_equal(Y3[b3], Y[b])


def test_time_budget_raises_clearly():
    # the twisted box needs a repair; a budget that is already spent must stop it with an
    # error that says where it stopped and how many tets were left, not return a silent result
    from core.interior import repair_interior
    from core.truss import truss_map
    import time
    X, tets, b, Xt = _twisted_box()
    Y = truss_map(X, tets, b, Xt[b])
    n_inv = count_inverted(Y, tets)
    assert n_inv > 0
    with pytest.raises(core.TimeBudgetExceeded, match=f"{n_inv} of {len(tets)} tets still inverted"):
        repair_interior(X, tets, b, Y, deadline=time.perf_counter())


_SAME_TETS = """
import hashlib, sys
import numpy as np
from core import tetrahedra as tt
from core.interior import fixed_interior
z = np.load(sys.argv[1])
X, tets = tt.conforming_tets(z["V"], z["T"], max_volume=float(z["a"]))
b = np.zeros(len(X), bool); b[:len(z["V"])] = True
I = fixed_interior(X, tets, b, z["S"])
h = hashlib.sha1()
for a in (I.vertices, I.tets, I.ball, I.parent):
    h.update(np.ascontiguousarray(a).tobytes())
print(len(I.tets), I.report.inverted, h.hexdigest())
"""


def test_same_tets_and_ball_in_two_processes(tmp_path):
    # the conforming route is deterministic: two fresh processes give the same tets, the same
    # ball positions and the same parents, bit for bit (no cache involved)
    import subprocess
    V, T = read_mesh(MESHES + "hand.off")
    m = core.map_surface(V, T)
    a = (0.1 * np.linalg.norm(np.ptp(m.vertices, axis=0))) ** 3 / (6 * np.sqrt(2))
    np.savez(tmp_path / "in.npz", V=m.vertices, T=m.triangles, S=m.sphere, a=a)
    (tmp_path / "run.py").write_text(_SAME_TETS)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root)
    out = [subprocess.run([sys.executable, str(tmp_path / "run.py"), str(tmp_path / "in.npz")],
                          capture_output=True, text=True, env=env, check=True).stdout.split()
           for _ in range(2)]
    assert out[0] == out[1] and int(out[0][0]) > 1000 and out[0][1] == "0"


def test_ftetwild_tets_are_cached(tmp_path):
    # fTetWild is not deterministic (not even on one thread), so its tets are kept by input and
    # options: in memory, and in a cache folder across processes (the memory is cleared here
    # to stand for a new process). Everything after it is deterministic: two runs give the
    # same tets and the same ball positions, bit for bit.
    from core import tetrahedra
    V, T = D.domain("maze7")
    tetrahedra._MEMO.clear()
    a = core.map_domain(V, T, tet_edge_length=0.15, tet_cache_dir=str(tmp_path), route="fTetWild")
    assert a.report["route"] == "fTetWild" and not a.report["conforming"]
    assert not a.report["tets_from_cache"] and len(list(tmp_path.glob("tets-*.npz"))) == 1
    tetrahedra._MEMO.clear()
    b = core.map_domain(V, T, surface=a.surface, tet_edge_length=0.15, tet_cache_dir=str(tmp_path),
                        route="fTetWild")
    c = core.map_domain(V, T, surface=a.surface, tet_edge_length=0.15, route="fTetWild")
    assert b.report["tets_from_cache"] and c.report["tets_from_cache"]
    for d in (b, c):
        assert np.array_equal(a.tets, d.tets) and np.array_equal(a.tet_vertices, d.tet_vertices)
        assert np.array_equal(a.ball, d.ball)


def test_tet_cache_key_names_input_options_and_ftetwild_version(monkeypatch):
    # a cache written by another fTetWild release (or for other options) must not be read back
    from core import tetrahedra
    V, T = D.domain("maze7")
    opts = dict(edge_length_fac=0.15, num_threads=1)
    k = tetrahedra.cache_key(V, T, opts)
    assert k == tetrahedra.cache_key(V.copy(), T.copy(), dict(opts))
    assert k != tetrahedra.cache_key(V, T, dict(opts, edge_length_fac=0.16))
    assert k != tetrahedra.cache_key(V[:, [1, 0, 2]], T, opts)
    monkeypatch.setattr(tetrahedra, "_tetwild_version", lambda: "0.0-other")
    assert k != tetrahedra.cache_key(V, T, opts)


def test_noisy_sphere_within_budget_or_clear_error():
    # an ico-sphere with 60 % radial noise: spiky, far from star-shaped locally. It must end
    # with a valid map inside its time budget, or stop with an error that names the budget
    import time
    V, T = D.icosphere(3)
    V = V * (1 + 0.6 * np.random.default_rng(0).random(len(V)))[:, None]
    try:
        dm = core.map_domain(V, T, tet_edge_length=0.1, time_budget=60.0)
    except core.TimeBudgetExceeded as e:
        assert "time budget of 60 s ran out" in str(e)
        return
    assert dm.report["valid"] and dm.report["inverted_final"] == 0
    assert count_inverted(dm.ball, dm.tets) == 0 and dm.report["min_volume_ratio"] >= 1e-3


def _creature(name):
    with np.load(os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "creatures",
                              name + ".npz")) as z:
        return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)


def test_creature_interior_valid():
    # a Skin-modifier quadruped: its surface intersects itself, so it takes fTetWild, and the
    # report says why. fTetWild's boundary, transferred onto the sphere, folds where the
    # surface map squeezes thin legs; it is unfolded and slides on the sphere where needed:
    # 0 inverted, no near-flat tet, a fold-free boundary
    V, T = _creature("quadruped_small")
    dm = core.map_domain(V, T, tet_edge_length=0.08, tet_cache_dir=TET_CACHE)
    rep, s = dm.report, dm.surface
    assert rep["route"] == "fTetWild" and not rep["conforming"]
    assert re.search(r"intersects itself \(\d+ pairs of triangles cross\)", rep["conforming_reason"])
    assert rep["boundary_flipped_before_repair"] > 0 and rep["inverted_start"] > 0
    assert rep["valid"] and rep["inverted_final"] == 0
    assert np.all(_vol(dm.ball, dm.tets) > 0) and np.all(_vol(dm.tet_vertices, dm.tets) > 0)
    assert rep["min_volume_ratio"] >= 1e-3
    bF = boundary_faces(dm.tets)
    bv = np.unique(bF)
    assert np.all(np.abs(np.linalg.norm(dm.ball[bv] - s.center, axis=1) - s.radius) < 1e-9 * s.radius)
    a, b, c = (dm.ball[bF[:, i]] - s.center for i in range(3))
    assert np.all(np.einsum("ij,ij->i", a, np.cross(b, c)) > 0)
    iv = np.setdiff1d(np.arange(dm.ball.shape[0]), bv)
    assert np.all(np.linalg.norm(dm.ball[iv] - s.center, axis=1) < s.radius)
    # how far the ball's boundary left the transferred surface map is reported, not hidden
    assert 0 < rep["boundary_slide"] < 2.0 and rep["boundary_slide_p95"] <= rep["boundary_slide"]
    assert np.isfinite(rep["surface_map_deviation"])
    # queries work through the repaired interior
    P = _interior_points(dm, 200)
    assert np.abs(dm.from_ball(dm.to_ball(P)) - P).max() <= 1e-9 * np.ptp(dm.tet_vertices, axis=0).max()


def test_unfold_sphere_repairs_folds_locally():
    # the boundary of a tet mesh of the ball, on the sphere, with a few vertices pushed across
    # their neighbours (folded triangles, as a crushed surface map leaves after the transfer):
    # the unfolding must end with no flipped triangle, every vertex exactly on the sphere, and
    # vertices far from the folds untouched
    from core.domain import unfold_sphere
    from core.interior import _sphere_flips
    V, T = D.icosphere(3)
    X, tets, _ = core.tetrahedra.tetrahedralize(V, T, edge_length=0.15, simplify=False,
                                               epsilon=3e-3, cache_dir=TET_CACHE)
    bF = boundary_faces(tets)
    b = np.zeros(len(X), bool); b[bF.ravel()] = True
    c, R = np.zeros(3), 1.0
    S = np.zeros_like(X); S[b] = X[b] / np.linalg.norm(X[b], axis=1, keepdims=True)
    assert not _sphere_flips(S, bF, c).any()
    rng = np.random.default_rng(1)
    bad = rng.choice(np.flatnonzero(b), 6, replace=False)
    for v in bad:                      # across the farthest neighbour: its fan folds
        nb = np.unique(bF[(bF == v).any(axis=1)]); nb = nb[nb != v]
        far = nb[np.argmax(np.linalg.norm(S[nb] - S[v], axis=1))]
        p = S[v] + 1.6 * (S[far] - S[v])
        S[v] = p / np.linalg.norm(p)
    n_flip = int(_sphere_flips(S, bF, c).sum())
    assert n_flip > 0
    S2, moved, info = unfold_sphere(S.copy(), bF, X, c, R, b)
    assert info["flipped"] == n_flip and info["flipped_after"] == 0
    assert not _sphere_flips(S2, bF, c).any()
    assert np.allclose(np.linalg.norm(S2[b], axis=1), 1.0, atol=1e-12)
    assert 0 < moved < b.sum()
    d = np.linalg.norm(S2 - S, axis=1)
    far = b.copy()
    for v in bad:
        far &= np.linalg.norm(S - S[v], axis=1) > 0.8
    assert far.any() and d[far].max() == 0.0


@pytest.mark.parametrize("eps", [None, 1e-3])
def test_barrier_hessian_closed_form_matches_numeric_projection(eps):
    """The closed-form PSD projection of the barrier's per-tet Hessian equals the projection of
    a finite-difference Hessian by numeric eigendecomposition (one tet, rest = unit corner, so
    the 9 coordinates of vertices 1..3 are F's columns), for stretched, near-flat and, with the
    untangling's eps, inverted tets."""
    from core.volume import BarrierEnergy
    rng = np.random.default_rng(3)
    X = np.vstack([np.zeros(3), np.eye(3)])
    tet = np.array([[0, 1, 2, 3]])
    free = np.array([False, True, True, True])
    Fs = [np.eye(3), np.diag([3.0, 0.5, 0.2]), np.diag([1.0, 1.0, 1e-2]),
          *(np.eye(3) + 0.6 * rng.standard_normal((3, 3)) for _ in range(6))]
    if eps is not None:
        Fs.append(np.diag([1.0, 1.0, -0.3]))
    checked = 0
    for F in Fs:
        if eps is None and np.linalg.det(F) <= 0:
            continue
        E = BarrierEnergy(X, tet, free)
        E.eps = eps
        Y = np.vstack([np.zeros(3), F.T])            # vertex j+1 = column j of F
        g, H = E.grad_hess(Y, project=False)
        _, Hp = E.grad_hess(Y, project=True)
        h = 1e-6
        Hfd = np.zeros((9, 9))
        for k in range(9):
            d = np.zeros((4, 3)); d[1 + k // 3, k % 3] = h
            Hfd[:, k] = (E.grad_hess(Y + d, hessian=False)[0] - E.grad_hess(Y - d, hessian=False)[0])[3:] / (2 * h)
        Hfd = 0.5 * (Hfd + Hfd.T)
        scale = np.abs(Hfd).max()
        assert np.abs(H[0, 3:, 3:] - Hfd).max() < 1e-3 * scale     # FD: ~1e-4 near J = 0
        w, Q = np.linalg.eigh(Hfd)
        ref = (Q * np.maximum(w, 0.0)) @ Q.T
        assert np.abs(Hp[0, 3:, 3:] - ref).max() < 1e-3 * scale
        assert np.linalg.eigvalsh(Hp[0]).min() > -1e-9 * scale
        checked += 1
    assert checked >= 8


def test_rotation_svd_reconstructs_with_rotations():
    """F = U diag(s) V^T with U, V rotations and |s| the singular values, also for repeated,
    crushed (one or two directions), and inverted F."""
    from core.volume import rotation_svd, det3
    rng = np.random.default_rng(0)
    F = np.eye(3) + 0.5 * rng.standard_normal((200, 3, 3))
    F[:10] = np.eye(3)
    F[10:20] = np.diag([1.0, 1.0, 1e-7]) @ F[10:20]
    F[20:30] = np.diag([1.0, 1e-8, 1e-9]) @ F[20:30]
    F[30:40] = np.diag([1.0, 1.0, -1.0]) @ F[30:40]
    U, s, Vt = rotation_svd(F)
    assert np.abs(U @ (s[:, :, None] * Vt) - F).max() < 1e-12
    assert np.abs(U.transpose(0, 2, 1) @ U - np.eye(3)).max() < 1e-12
    assert np.abs(Vt @ Vt.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12
    assert det3(U).min() > 0 and det3(Vt).min() > 0
    assert np.abs(np.abs(s) - np.linalg.svd(F, compute_uv=False)).max() < 1e-12


def test_kernel_moves_centre_a_vertex_in_its_star():
    """A free vertex pushed out of its star (inverting tets around it) goes back inside its
    star's kernel, found by linear programming: 0 inverted after, only free vertices move, a
    vertex with an empty kernel stays."""
    from core.interior import kernel_moves
    X, tets = grid_tets(3, 3, 3)
    b = np.zeros(len(X), bool); b[boundary_faces(tets).ravel()] = True
    free = np.flatnonzero(~b)
    Y = X.copy()
    Y[free[0]] += [0.4, 0.05, 0.0]                 # across its neighbours' faces
    n0 = count_inverted(Y, tets)
    assert n0 > 0
    Y2, moved = kernel_moves(Y, tets, ~b)
    assert moved >= 1 and count_inverted(Y2, tets) == 0
    assert np.array_equal(Y2[b], Y[b])
    # a boundary vertex pushed inside is not movable: nothing is made worse
    Y3 = X.copy()
    v = np.flatnonzero(b & (np.abs(X - 0.5).max(axis=1) < 0.5 + 1e-9) & (X[:, 2] == 0.0))[0]
    Y3[v, 2] = 0.6
    n3 = count_inverted(Y3, tets)
    Y4, _ = kernel_moves(Y3, tets, ~b)
    assert 0 < count_inverted(Y4, tets) <= n3 and np.array_equal(Y4[b], Y3[b])


def test_rescaled_untangle_clears_a_tet_at_the_eps_floor():
    """A real coarse maze7 draw whose repair ended with one tet at J ~ -1e-9 (its neighbourhood
    crushed to ~1e-3 of its volume share): kernel moves cannot clear it; the untangle with the
    neighbourhood's own rest scale does, moving no boundary vertex and inverting nothing else."""
    from core.interior import kernel_moves, rescaled_untangle
    d = np.load(os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "eps_floor_tet.npz"))
    X, tets, Y = d["X"], d["tets"].astype(np.int64), d["Y"]
    b = np.zeros(len(X), bool); b[boundary_faces(tets).ravel()] = True
    assert count_inverted(Y, tets) == 1
    Yk, _ = kernel_moves(Y, tets, ~b)
    assert count_inverted(Yk, tets) == 1
    Yr, kept = rescaled_untangle(X, tets, b, Y)
    assert kept >= 1 and count_inverted(Yr, tets) == 0
    assert np.array_equal(Yr[b], Y[b])


def test_edge_removal_flips_a_ring_that_no_vertex_move_fixes():
    """An octahedron cut into 4 tets around its axis a-b: with a and b moved sideways past the
    equator's square (and every vertex fixed) the ring inverts; the 4-4 flip to the other
    diagonal of the square is positive in the rest mesh and in the map, keeps the boundary
    faces and fills the same volume."""
    from core.interior import remove_edges
    X = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    tets = np.array([[0, 1, 2 + i, 2 + (i + 1) % 4] for i in range(4)])
    neg = signed_volumes(X, tets) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    Y = X.copy(); Y[[0, 1], 0] = 1.5
    assert count_inverted(Y, tets) > 0
    t2, flips = remove_edges(X, tets, Y)
    assert flips == 1 and count_inverted(Y, t2) == 0 and count_inverted(X, t2) == 0
    assert not ((t2 == 0).any(axis=1) & (t2 == 1).any(axis=1)).any()       # the axis is gone
    key = lambda F: sorted(map(tuple, np.sort(F, axis=1)))
    assert key(boundary_faces(t2)) == key(boundary_faces(tets))
    assert np.isclose(signed_volumes(X, t2).sum(), signed_volumes(X, tets).sum())


def test_ball_map_extends_the_surface_map_on_a_real_mesh():
    # Spot the cow (Keenan Crane): every input vertex maps to its sphere position, and a point
    # 0.2% of the diagonal inside the surface (below each sampled vertex, along its normal)
    # maps into the ball and comes back
    V, T = read_mesh(MESHES + "spot.ply")
    dm = core.map_domain(V, T, tet_edge_length=0.1)
    s = dm.surface
    assert dm.report["route"] == "conforming" and dm.report["valid"]
    assert np.abs(dm.to_ball(s.vertices) - s.sphere).max() <= 1e-12 * s.radius
    a, b, c = (s.vertices[s.triangles[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)
    vn = np.zeros_like(s.vertices)
    for i in range(3):
        np.add.at(vn, s.triangles[:, i], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    diag = np.linalg.norm(np.ptp(s.vertices, axis=0))
    P = (s.vertices - 0.002 * diag * vn)[::7]
    P = P[winding_number(P, s.vertices, s.triangles) > 0.5]
    assert len(P) > 300
    Q = dm.to_ball(P)
    assert np.all(np.isfinite(Q))
    assert np.all(np.linalg.norm(Q - s.center, axis=1) < s.radius)
    assert np.abs(dm.from_ball(Q) - P).max() <= 1e-9 * diag
    out = (s.vertices + 0.002 * diag * vn)[::7]
    out = out[winding_number(out, s.vertices, s.triangles) < 0.5]
    assert len(out) > 300 and np.all(np.isnan(dm.to_ball(out)))


def _dented_sphere():
    """A sphere whose top cap is pushed down through its bottom: closed, genus 0, and
    self-intersecting."""
    V, T = D.icosphere(3)
    V = V.copy()
    top = V[:, 2] > 0.2
    V[top, 2] = 0.2 - 3.1 * (V[top, 2] - 0.2)
    V[top, 0] += 0.013
    return V, T


def test_self_intersecting_surface_takes_ftetwild_and_says_why():
    from core.queries import self_intersections
    V, T = _dented_sphere()
    n_pairs = len(self_intersections(V, T))
    assert n_pairs > 50
    dm = core.map_domain(V, T, tet_edge_length=0.1, tet_cache_dir=TET_CACHE)
    rep = dm.report
    assert rep["route"] == "fTetWild" and rep["conforming"] is False
    assert f"the surface intersects itself ({n_pairs} pairs of triangles cross)" in rep["conforming_reason"]
    assert rep["valid"] and count_inverted(dm.ball, dm.tets) == 0
    # a surface without crossings has none
    assert len(self_intersections(*D.icosphere(3))) == 0


def test_self_intersecting_surface_never_reaches_tetgen(monkeypatch):
    # TetGen can take the whole budget on a self-intersecting surface before refusing it: the
    # crossing check runs first and sends it straight to fTetWild
    from core import tetrahedra as tt

    def no_tetgen(*a, **k):
        raise AssertionError("TetGen was run on a self-intersecting surface")
    monkeypatch.setattr(tt, "finish_conforming", no_tetgen)   # never waited for
    dm = core.map_domain(*_dented_sphere(), tet_edge_length=0.1, tet_cache_dir=TET_CACHE)
    assert dm.report["route"] == "fTetWild" and dm.report["valid"]
    assert "intersects itself" in dm.report["conforming_reason"]


def _inverted_interior(monkeypatch, counts):
    """fixed_interior as it is, but reporting the given inverted counts, call after call."""
    import dataclasses
    import core.domain as cd
    real, calls = cd.fixed_interior, []

    def fake(*a, **k):
        I = real(*a, **k)
        calls.append(counts[min(len(calls), len(counts) - 1)])
        return dataclasses.replace(I, report=dataclasses.replace(I.report, inverted=calls[-1]))
    monkeypatch.setattr(cd, "fixed_interior", fake)
    return calls


def test_finer_retries_stop_when_the_inverted_count_does_not_halve(monkeypatch):
    import core.domain as cd
    calls = _inverted_interior(monkeypatch, [245, 240, 0])
    s = core.map_surface(*D.icosphere(2))
    b = cd._conforming_ball(s, 0.2, "auto", cd._Budget(None), None)
    assert calls == [245, 240] and b.report["conforming_attempts"] == 2
    assert "fell only from 245 to 240" in b.report["conforming_retry_stopped"]
    assert not b.report["time_limited"]


def test_budget_message_names_the_stage_where_the_time_went(monkeypatch):
    # the conforming attempt (slow TetGen, interior left inverted) takes most of the budget,
    # then the fallback runs out: the message must blame the conforming attempt, with seconds
    import time
    from core import tetrahedra as tt
    _inverted_interior(monkeypatch, [9])
    real = tt.finish_conforming           # every TetGen run, prefetched or not, ends here

    def slow_tetgen(*a, **k):
        time.sleep(1.0)
        return real(*a, **k)

    def stopped_tetwild(*a, deadline=None, **k):
        time.sleep(max(0.0, deadline - time.perf_counter()) + 0.01)
        raise core.TimeBudgetExceeded("fTetWild was stopped after 0.5 s")
    monkeypatch.setattr(tt, "finish_conforming", slow_tetgen)
    monkeypatch.setattr(tt, "tetrahedralize", stopped_tetwild)
    V, T = D.icosphere(2)
    s = core.map_surface(V, T)
    with pytest.raises(core.TimeBudgetExceeded) as e:
        core.map_domain(V, T, surface=s, tet_edge_length=0.2, time_budget=1.8)
    msg = str(e.value)
    assert "most of it went to the conforming attempt" in msg
    assert re.search(r"TetGen \(tet size 0\.2\) 1\.\d s", msg)
    assert re.search(r"interior solve \(tet size 0\.2\) \d+\.\d s", msg)
    assert "tet size 0.1" not in msg          # no finer retry: it could not fit the budget


def test_slow_conforming_interior_leaves_the_fallback_its_time(monkeypatch, tmp_path):
    # a conforming interior that would run past FIRST_SHARE of the budget is stopped there and
    # fTetWild takes the rest: a valid map that says it was cut by the clock, not an error
    import time
    import core.domain as cd
    from core.tetrahedra import have_pytetwild
    if not have_pytetwild():
        pytest.skip("the fallback needs pytetwild")

    def slow(*a, deadline=None, **k):
        time.sleep(max(0.0, deadline - time.perf_counter()) + 0.01)
        raise core.TimeBudgetExceeded("the repair was stopped")
    monkeypatch.setattr(cd, "fixed_interior", slow)
    monkeypatch.setattr(cd, "FIRST_SHARE", 0.05)
    V, T = D.icosphere(2)
    dm = core.map_domain(V, T, tet_edge_length=0.2, time_budget=60.0, tet_cache_dir=str(tmp_path))
    rep = dm.report
    assert rep["route"] == "fTetWild" and rep["valid"] and rep["time_limited"]
    assert "did not end within 0.05 of the time budget (3.0 s)" in rep["conforming_reason"]


def test_untangle_stops_when_eps_is_held_and_nothing_moves():
    # one free vertex inside an octahedron whose two apexes swapped sides: no position makes
    # its eight tets positive, the regularized minimum sits still once eps reaches its floor,
    # and the untangling ends on idle rounds rather than running out its stall count
    from core import volume
    from core.tetrahedra import signed_volumes
    P = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                  [0, 0, -1]], float)
    tets = np.array([(0, 1, 3, 5), (0, 3, 2, 5), (0, 2, 4, 5), (0, 4, 1, 5), (0, 3, 1, 6),
                     (0, 2, 3, 6), (0, 4, 2, 6), (0, 1, 4, 6)])
    Y = P.copy()
    Y[5], Y[6] = (0, 0, -0.5), (0, 0, 0.5)
    E = volume.BarrierEnergy(P, tets, np.arange(7) == 0)
    Y2, info = volume.untangle(E, Y, stall=10)
    assert info["stalled"] and not info["untangled"] and info["inverted"] == 8
    assert info["rounds"] <= 2 + volume.IDLE_ROUNDS < 10
    assert np.array_equal(Y2[1:], Y[1:]) and (signed_volumes(Y2, tets) <= 0).all()
