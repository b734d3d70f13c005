"""The fold-free sphere start: core.embedding alone, and map_surface on creatures whose
paper chart is crushed. Orientation and coverage are recomputed here, not read from reports."""
from pathlib import Path

import numpy as np
import pytest

import core
from core import embedding
from core.io import read_mesh
from core.mesh import check_closed_genus0
from demo_scenes import domains

from test_surface import assert_valid_map, _tet, _octa, _cone_with_ngon_base

DATA = Path(__file__).parent / "data"


def _creature(name):
    with np.load(DATA / "creatures" / f"{name}.npz") as z:
        return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)


def _cube():
    V, T = read_mesh(DATA / "meshes" / "good" / "cube_quad.off")
    return V, T


def _assert_embedding(P, T):
    det = np.einsum("ij,ij->i", P[T[:, 0]], np.cross(P[T[:, 1]], P[T[:, 2]]))
    assert np.allclose(np.linalg.norm(P, axis=1), 1, atol=1e-12)
    assert (det > 0).all(), f"{int((det <= 0).sum())} of {len(T)} triangles folded"
    a, b, c = (P[T[:, i]] for i in range(3))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = 1 + (a * b).sum(1) + (b * c).sum(1) + (c * a).sum(1)
    assert abs(2 * np.arctan2(num, den).sum() / (4 * np.pi) - 1) < 1e-9


@pytest.mark.parametrize("mesh", ["hand.off", "spot.ply", "blobby_shuffled_orientation.off"])
def test_embedding_of_shared_meshes(mesh):
    V, T, _ = check_closed_genus0(*read_mesh(DATA / "meshes" / "good" / mesh))
    P, info = embedding.embed(T, len(V), V)
    _assert_embedding(P, T)
    assert info["folded"] == 0 and info["levels"] > 5


@pytest.mark.parametrize("mesh", [_tet, _octa, _cube, _cone_with_ngon_base,
                                  lambda: domains.icosphere(1)],
                         ids=["tetrahedron", "octahedron", "cube", "cone", "icosphere"])
def test_embedding_of_coarse_meshes(mesh):
    V, T, _ = check_closed_genus0(*mesh())
    for Vg in (None, V):        # topology alone, and with the coarse-level membrane steps
        P, _ = embedding.embed(T, len(V), Vg)
        _assert_embedding(P, T)


@pytest.mark.parametrize("geometry", [False, True], ids=["topology", "nearest-neighbour"])
def test_simplify_reaches_a_tetrahedron_through_valid_meshes(geometry):
    V, T = _creature("quadruped_small")
    V, T, _ = check_closed_genus0(V, T)
    levels, T4 = embedding.simplify(T, len(V), V=V if geometry else None)
    assert len(T4) == 4 and np.unique(T4).size == 4
    removed = np.concatenate([v for v, _, _ in levels])
    assert removed.size == np.unique(removed).size == len(V) - 4
    for v, u, Tk in levels[::3]:
        # every level is a closed manifold triangulation of the sphere (Euler characteristic 2)
        e = np.sort(np.concatenate([Tk[:, [0, 1]], Tk[:, [1, 2]], Tk[:, [2, 0]]]), axis=1)
        ue, cnt = np.unique(e, axis=0, return_counts=True)
        assert (cnt == 2).all()
        assert np.unique(Tk).size - len(ue) + len(Tk) == 2


@pytest.mark.parametrize("name", ["quadruped_small", "octopus_small"])
def test_creature_with_crushed_chart_maps_fold_free(name):
    V, T = _creature(name)
    calls = []
    m = core.map_surface(V, T, progress=lambda s, f: calls.append((s, f)))
    rep = m.report
    start = [f for s, f in calls if s == "fold-free start"]
    assert start and start == sorted(start) and 0 <= start[0] and start[-1] == 1.0
    assert calls[-1] == ("done", 1.0)
    # the paper's chart is crushed on these limbs, and says so
    assert rep["path"] == "hierarchical"
    pm = rep["paper_map"]
    assert (pm["dissected"] and pm["folded_or_crushed"] > 0) or not pm["dissected"]
    assert pm["failure"]
    # the atlas too is fold-free, with its seam on the path's mesh edges (assert_valid_map)
    assert_valid_map(m, V)
    assert rep["untangled_triangles"] == 0 and rep["subdivided_for_layout"] == 0
    assert rep["atlas"]["seam_phi_monotone"] and rep["atlas"]["seam_edges"] == len(m.path) - 1
    # the parts are named around the map's own poles and seam: the caps hold the poles' stars, the
    # seam is in the peel (or a cap), and the shell (a disc: assert_valid_map) is most of the surface
    counts = np.bincount(m.labels, minlength=4)
    assert counts[core.SHELL] > 0.5 * len(T) and (counts > 0).all(), counts
    for pole, cap in ((m.south, core.SOUTH_CAP), (m.north, core.NORTH_CAP)):
        assert (m.labels[(m.triangles == pole).any(axis=1)] == cap).all()
    inner = np.zeros(len(m.vertices), dtype=bool); inner[m.path[1:-1]] = True
    assert (m.labels[inner[m.triangles].any(axis=1)] != core.SHELL).all()


def test_area_term_keeps_area_on_thin_limbs():
    """The relaxation's area term (map_surface relax_area, on by default on the hierarchical route):
    the quadruped's limbs and neck shrink on the sphere under the paper's membrane alone, and the
    map stays fold-free with it. Mesh orientation and coverage are recomputed (assert_valid_map)."""
    V, T = _creature("quadruped_small")
    m = core.map_surface(V, T)
    assert m.report["path"] == "hierarchical"
    assert_valid_map(m, V)
    assert m.report["area_distortion_p95"] < 0.8, m.report["area_distortion_p95"]
    old = core.map_surface(V, T, relax_area=0)
    assert old.report["area_distortion_p95"] > 1.0, old.report["area_distortion_p95"]
    with pytest.raises(core.MeshError, match="relax_area"):
        core.map_surface(V, T, relax_area=-1)


def test_area_term_gradient_matches_the_energy():
    """The chord-area term's gradient (membrane._sphere_terms with kappa) against central
    differences of its energy, on a crushed fold-free start (a creature's sphere embedding)."""
    from core import membrane
    V, T, _ = check_closed_genus0(*_creature("quadruped_small"))
    P, _ = embedding.embed(T, len(V), V)
    B, A, _ = membrane.rest_shapes(V, T, np.sqrt(4 * np.pi / _areas(V, T).sum()))
    D = np.random.default_rng(0).normal(size=P.shape) * 1e-7
    e, g, _ = membrane._sphere_terms(P, T, B, A, 1.0, 0.1, kappa=64.0)
    ep = membrane._sphere_terms(P + D, T, B, A, 1.0, 0.1, grad=False, kappa=64.0)[0]
    em = membrane._sphere_terms(P - D, T, B, A, 1.0, 0.1, grad=False, kappa=64.0)[0]
    e0 = membrane._sphere_terms(P, T, B, A, 1.0, 0.1, grad=False)[0]
    assert e > e0                                   # the term adds energy away from area balance
    assert np.isclose((ep - em) / 2, (g * D).sum(), rtol=1e-5)


def _areas(V, T):
    return 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)


def _energy(P, T, B, Ar):
    from core import membrane
    return membrane._sphere_terms(P, T, B, Ar, 1.0, 0.1, grad=False)[0]


def test_local_membrane_moves_lower_the_energy_and_never_fold():
    """Gauss-Seidel sweeps of local membrane minima (embedding._smooth) from a topology-only start
    (equilateral rest shapes) toward the creature's own rest shapes: every sweep lowers the
    energy and no triangle folds (the step is capped exactly at det = 0)."""
    V, T = _creature("quadruped_small")
    V, T, _ = check_closed_genus0(V, T)
    P, _ = embedding.embed(T, len(V), None)
    ar = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1) / 2
    B, Ar = embedding._level_rest(V, T, ar)
    assert np.allclose(Ar, ar * 4 * np.pi / ar.sum())
    A = embedding._adjacency(len(V), T)
    energies = [_energy(P, T, B, Ar)]
    for _ in range(3):
        P = embedding._smooth(P, T, B, Ar, A, np.arange(len(V)), (1.0, 0.1), sweeps=1)
        _assert_embedding(P, T)
        energies.append(_energy(P, T, B, Ar))
    assert all(b < a for a, b in zip(energies, energies[1:])), energies
    assert energies[-1] < 0.7 * energies[0], energies
    # the active-set sweeps (only vertices whose star energy still fell by > 1%) keep both
    Q = embedding._smooth(P, T, B, Ar, A, np.arange(len(V)), (1.0, 0.1), sweeps=3, tol=1e-2)
    _assert_embedding(Q, T)
    assert _energy(Q, T, B, Ar) < energies[-1]
    # and a vertex's star energy never rises: the per-vertex gain of one colour class is >= 0
    cls = embedding._colour_classes(A, np.arange(len(V)))[0]
    mark = np.zeros(len(V), dtype=bool); mark[cls] = True
    gain = np.full(len(V), -1.0)
    embedding._membrane_move(Q.copy(), embedding._corner_rows(T, B, Ar, mark), (1.0, 0.1), 1, gain)
    assert (gain[cls] >= 0).all() and (gain[~mark] == -1).all() and (gain[cls] > 0).any()
    # with the area term (kappa (log J)^2, as embed's levels use it): still fold-free, and the
    # energy it adds to the membrane's falls sweep by sweep
    def with_area(X):
        from core import membrane
        e, _, J = membrane._sphere_terms(X, T, B, Ar, 1.0, 0.1, grad=False)
        return e + float((Ar * 64.0 * (J + 1 / J - 2)).sum())
    energies = [with_area(Q)]
    for _ in range(3):
        Q = embedding._smooth(Q, T, B, Ar, A, np.arange(len(V)), (1.0, 0.1), sweeps=1, kappa=64.0)
        _assert_embedding(Q, T)
        energies.append(with_area(Q))
    assert all(b < a for a, b in zip(energies, energies[1:])), energies


def test_stages_move_the_vertices_exactly_as_colour_by_colour():
    """A later sweep moves a scattered subset of each colour; embedding._stages regroups them
    into fewer independent sets. Each vertex must still see its neighbours as the colour order
    leaves them, so the moves are the same to the bit as one call per colour."""
    V, T = _creature("quadruped_small")
    V, T, _ = check_closed_genus0(V, T)
    n = len(V)
    P, _ = embedding.embed(T, n, None)
    ar = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1) / 2
    B, Ar = embedding._level_rest(V, T, ar)
    A = embedding._adjacency(n, T)
    classes = embedding._colour_classes(A, np.arange(n))
    rows = embedding._corner_rows(T, B, Ar, np.ones(n, dtype=bool))

    def rows_of(verts):
        mark = np.zeros(n, dtype=bool); mark[verts] = True
        sel = np.flatnonzero(mark[rows[0]])
        return tuple(r[sel] for r in rows)
    active = np.random.default_rng(3).random(n) < 0.2
    by_colour = P.copy()
    calls = 0
    for cls in classes:
        sub = cls[active[cls]]
        if sub.size:
            by_colour = embedding._membrane_move(by_colour, rows_of(sub), (1.0, 0.1), 1, kappa=64.0)
            calls += 1
    stages = embedding._stages(A, classes, active)
    assert np.array_equal(np.sort(np.concatenate(stages)), np.flatnonzero(active))
    assert len(stages) < calls, (len(stages), calls)
    staged = P.copy()
    for sub in stages:
        x = np.zeros(n); x[sub] = 1
        assert (A @ x)[sub].max() == 0, "two vertices of one stage are neighbours"
        staged = embedding._membrane_move(staged, rows_of(sub), (1.0, 0.1), 1, kappa=64.0)
    assert not np.array_equal(staged, P)
    assert np.array_equal(staged, by_colour)


def test_colour_classes_are_independent_sets_covering_the_vertices():
    """The local moves are flip-free only if no triangle holds two moving vertices."""
    V, T = _creature("octopus_small")
    V, T, _ = check_closed_genus0(V, T)
    A = embedding._adjacency(len(V), T)
    some = np.arange(0, len(V), 3)
    for verts in (np.arange(len(V)), some):
        classes = embedding._colour_classes(A, verts)
        together = np.concatenate(classes)
        assert np.array_equal(np.sort(together), verts)
        for cls in classes:
            x = np.zeros(len(V)); x[cls] = 1
            assert (A @ x)[cls].max() == 0, "two vertices of one class are neighbours"
    # greedy colours: far fewer sets than the largest degree + 1 allows
    assert len(embedding._colour_classes(A, np.arange(len(V)))) <= 9


def test_level_masses_keep_the_whole_area_on_every_level():
    V, T = _creature("octopus_small")
    V, T, _ = check_closed_genus0(V, T)
    levels, _ = embedding.simplify(T, len(V), V=V)
    ar = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1) / 2
    masses = embedding._level_masses(T, levels, ar)
    assert len(masses) == len(levels) and np.array_equal(masses[0], ar)
    for (_, _, Tk), mk in zip(levels, masses):
        assert mk.shape == (len(Tk),) and (mk > 0).all() and abs(mk.sum() / ar.sum() - 1) < 1e-9
    # a coarse triangle stands for far more than its own 3D area where limbs were collapsed
    Tc, mc = levels[-1][2], masses[-1]
    own = np.linalg.norm(np.cross(V[Tc[:, 1]] - V[Tc[:, 0]], V[Tc[:, 2]] - V[Tc[:, 0]]), axis=1) / 2
    assert own.sum() < 0.5 * mc.sum()


def _coarse_area_spread(V, T, levels):
    """Per level with 20 to n/6 live vertices: p95 / median of the area each vertex stands for
    (a third of its triangles' level masses)."""
    ar = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1) / 2
    out = []
    for (_, _, Tk), mk in zip(levels, embedding._level_masses(T, levels, ar)):
        vs = np.unique(Tk)
        if 20 <= vs.size <= len(V) / 6:
            st = np.bincount(Tk.ravel(), np.repeat(mk / 3, 3), minlength=len(V))[vs]
            out.append(np.percentile(st, 95) / np.median(st))
    return np.array(out)


def test_coarse_levels_spend_their_vertices_on_area():
    """simplify's area cap: a vertex standing for more than the median area waits, so a Skin
    creature's finely cut limbs are decimated before its coarsely cut body and every coarse
    level's vertices stand for similar areas (without the cap the body is a strip of a few
    vertices that stand for far more)."""
    V, T, _ = check_closed_genus0(*_creature("quadruped_small"))
    levels, T4 = embedding.simplify(T, len(V), V=V)
    assert len(np.unique(T4)) == 4
    spread = _coarse_area_spread(V, T, levels)
    assert spread.size >= 5 and spread.max() < 3.0, spread
    uncapped = _coarse_area_spread(V, T, embedding.simplify(T, len(V), V=V, area_cap=0)[0])
    assert uncapped.max() > 5.0, uncapped


@pytest.mark.parametrize("name", ["quadruped_small", "octopus_small"])
def test_start_is_near_the_rest_shape(name):
    """The fold-free start is close to the relaxed map: its membrane energy is within 2.5x of the
    relaxation's end (a start from topology-only collapses and area-only smoothing is 4-6x). The
    paper's membrane alone (relax_area=0): the default area term adds energy the start was never
    built to lower."""
    V, T = _creature(name)
    m = core.map_surface(V, T, relax_area=0)
    rel = m.report["relax"]
    assert m.report["path"] == "hierarchical" and m.report["flipped"] == 0
    assert rel["energy_start"] <= 2.5 * rel["energy"], rel


def test_paper_path_is_kept_when_the_chart_is_fold_free():
    V, T = domains.domain("star")
    m = core.map_surface(V, T)
    assert m.report["path"] == "paper" and m.report["paper_map"]["folded_or_crushed"] == 0
    assert m.report["paper_map"]["failure"] is None


def test_embed_options_are_its_tuning():
    """EmbedOptions holds embed's tuning: the defaults are the default map bit for bit, a changed
    field changes what embed does (no whole-level steps), the map stays fold-free, and the
    options cannot be changed in place."""
    import dataclasses
    V, T, _ = check_closed_genus0(*_creature("quadruped_small"))
    P, info = embedding.embed(T, len(V), V)
    Q, _ = embedding.embed(T, len(V), V, options=embedding.EmbedOptions())
    assert np.array_equal(P, Q) and info["relaxed_levels"]
    opts = dataclasses.replace(embedding.EmbedOptions(), relax_max=0)
    R, info_r = embedding.embed(T, len(V), V, options=opts)
    assert info_r["relaxed_levels"] == [] and info_r["relax_steps"] == 0
    _assert_embedding(R, T)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.sweeps = 1
