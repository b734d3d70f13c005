"""core.membrane's relaxation on the sphere (newton_sphere): its tangent frames, and both of its
preconditioner paths (smoothly turning frames, and the 3-D lift where no such frames exist)."""
import numpy as np

from core import membrane, quality
from demo_scenes.domains import icosphere_with_faces
from core.linalg import unique_edges


def _frame_turn(Q, e):
    """Per edge (i, j): how far the 2x2 frame product Q_i' Q_j is from the identity."""
    M = np.einsum("kai,kaj->kij", Q[e[:, 0]], Q[e[:, 1]])
    return np.linalg.norm(M - np.eye(2), axis=(1, 2))


def test_smooth_frames_are_tangent_orthonormal_and_turn_little_between_neighbours():
    V, T = icosphere_with_faces(5000)
    P = V / np.linalg.norm(V, axis=1, keepdims=True)
    Q = membrane._smooth_frames(P)
    assert Q is not None
    u, v = Q[:, :, 0], Q[:, :, 1]
    for a, b in ((u, u), (v, v)):
        assert np.allclose((a * b).sum(1), 1, atol=1e-12)
    for a, b in ((u, v), (u, P), (v, P)):
        assert np.abs((a * b).sum(1)).max() < 1e-12
    e = unique_edges(T)
    # frame products far from the identity (a turn of about 60 degrees or more between neighbours)
    # mix the step's coordinates in the preconditioner: with the smooth frames only next to the two
    # winding points +-a, with the switching frames (_tangent_basis) on a whole ring of edges
    # (measured 24 and 124 of 7680 edges)
    jumps = lambda Q: int((_frame_turn(Q, e) > 1.0).sum())
    assert jumps(Q) <= 40
    assert jumps(membrane._tangent_basis(P)) >= 3 * jumps(Q)


def test_smooth_frames_decline_points_on_every_axis():
    P = np.concatenate([membrane._FRAME_AXES, -membrane._FRAME_AXES])
    assert membrane._smooth_frames(P) is None


def _ellipsoid_problem(axes=(2.5, 1.0, 0.6)):
    """A sphere map of an ellipsoid: start = the round sphere, rest shapes of the stretched mesh."""
    V, T = icosphere_with_faces(1000)
    P = V / np.linalg.norm(V, axis=1, keepdims=True)
    E = P * np.array(axes)
    A3 = 0.5 * np.linalg.norm(np.cross(E[T[:, 1]] - E[T[:, 0]], E[T[:, 2]] - E[T[:, 0]]), axis=1)
    B, A, _ = membrane.rest_shapes(E, T, np.sqrt(4 * np.pi / A3.sum()))
    return P, T, B, A


def _relax_ellipsoid():
    P, T, B, A = _ellipsoid_problem()
    opts = membrane.RelaxOptions(max_steps=25, tol=1e-6, reweight=10, area=64.0)
    Q, info, J = membrane.newton_sphere(P, T, B, A, options=opts)
    assert (J > 0).all()
    det = np.einsum("ij,ij->i", Q[T[:, 0]], np.cross(Q[T[:, 1]], Q[T[:, 2]]))
    assert (det > 0).all(), f"{int((det <= 0).sum())} triangles folded"
    es = [info["energy_start"]] + info["energies"]
    assert all(b <= a for a, b in zip(es, es[1:]))
    assert info["energy"] < 0.8 * info["energy_start"], info
    return info["energy"]


def test_relaxation_is_fold_free_and_lowers_the_energy_on_either_path(monkeypatch):
    """A sphere map of an ellipsoid (rest shapes of the stretched mesh, start = the round sphere):
    every accepted step keeps all triangles outward and lowers the energy, with the smooth
    frames and with the 3-D lift (no smooth frames), and both reach about the same energy."""
    e_smooth = _relax_ellipsoid()
    monkeypatch.setattr(membrane, "_smooth_frames", lambda P: None)
    e_lift = _relax_ellipsoid()
    assert abs(e_smooth - e_lift) < 0.05 * e_lift, (e_smooth, e_lift)


def test_soft_budget_stops_only_on_a_good_enough_map():
    """Past the soft budget the relaxation stops at the first step whose map passes the quality
    gate; a map that fails it keeps relaxing (here to its step limit)."""
    P, T, B, A = _ellipsoid_problem()
    seen = []

    def gate(ok):
        def good(X):
            seen.append(quality.area_p95(X, T, A))
            return ok
        return good
    opts = lambda ok: membrane.RelaxOptions(max_steps=12, tol=1e-9, soft_steps=0, good_enough=gate(ok))
    _, info, J = membrane.newton_sphere(P, T, B, A, options=opts(True))
    assert info["stopped"] == "soft budget" and info["steps"] == 1, info
    assert (J > 0).all()
    _, info, J = membrane.newton_sphere(P, T, B, A, options=opts(False))
    assert info["stopped"] == "step limit" and info["steps"] == 12, info
    assert (J > 0).all()
    # the gate judged every step past the soft budget (1 + 12), on fold-free maps
    assert len(seen) == 13 and all(np.isfinite(seen))


def test_area_p95_is_sphere_quality_s():
    P, T, B, A = _ellipsoid_problem()
    q = quality.sphere_quality(P * [2.5, 1.0, 0.6], T, P, np.zeros(3), 1.0)
    assert abs(quality.area_p95(P, T, A) - q["area_distortion_p95"]) < 1e-9


def test_map_surface_soft_budget_only_by_default():
    """With relax_time given the caller's cap holds (no early stop); by default the report names
    the soft budget in steps, and no clock is read for the map."""
    from core import map_surface
    V, T = icosphere_with_faces(1000)
    V = V * np.array([2.0, 1.0, 0.7])
    rep = map_surface(V, T, relax_time=30.0).report
    assert rep["relax"]["soft_budget"] is None and rep["time_limited"] is False
    rep = map_surface(V, T).report
    assert rep["relax"]["soft_budget"] > 0 and rep["flipped"] == 0 and rep["time_limited"] is False


def test_relax_time_that_cuts_the_relaxation_says_so():
    from core import map_surface
    V, T = icosphere_with_faces(1000)
    V = V * np.array([3.0, 1.0, 0.5])
    rep = map_surface(V, T, relax_time=1e-9).report
    assert rep["relax"]["stopped"] == "time budget" and rep["relax"]["steps"] == 1
    assert rep["time_limited"] is True and rep["flipped"] == 0


def _no_budget(monkeypatch, surface):
    """A rule of 0 floors and no slack: the soft budget is used up before the relaxation."""
    monkeypatch.setattr(surface, "RULE_FLOORS", 0.0)
    monkeypatch.setattr(surface, "SLACK_TRIANGLE_STEPS", 0.0)


def test_good_start_with_no_budget_left_is_not_relaxed(monkeypatch):
    """With the rule's budget used up, a start within the area target is the map: no
    relaxation step, and still fold-free with coverage 1; one that is not within it is relaxed
    until it is, and no further."""
    from core import map_surface, surface
    from test_embedding import _creature
    from test_surface import assert_valid_map
    V, T = _creature("quadruped_small")
    _no_budget(monkeypatch, surface)
    monkeypatch.setattr(surface, "FAIR_AREA_P95", 50.0)
    m = map_surface(V, T)
    rel = m.report["relax"]
    assert m.report["path"] == "hierarchical"
    assert rel["steps"] == 0 and rel["stopped"] == "soft budget" and rel["soft_budget"] < 0
    assert_valid_map(m, V)
    p0 = map_surface(V, T, relax=False).report["area_distortion_p95"]
    monkeypatch.setattr(surface, "FAIR_AREA_P95", 0.8 * p0)
    m = map_surface(V, T)
    rel = m.report["relax"]
    assert rel["steps"] > 0 and rel["stopped"] == "soft budget"
    assert m.report["area_distortion_p95"] <= 0.8 * p0
    assert_valid_map(m, V)


def test_soft_budget_counts_steps():
    """The soft budget is a number of steps: with a gate that always passes, the relaxation
    stops once the next step would pass it."""
    P, T, B, A = _ellipsoid_problem()
    for soft, steps in ((3, 3), (2.5, 2), (np.inf, 6)):
        opts = membrane.RelaxOptions(max_steps=6, tol=1e-9, soft_steps=soft, good_enough=lambda X: True)
        _, info, _ = membrane.newton_sphere(P, T, B, A, options=opts)
        assert info["steps"] == steps, (soft, info)
        assert info["stopped"] == ("step limit" if soft == np.inf else "soft budget")


def test_trace_reports_each_step_and_does_not_change_the_relaxation():
    # a long ellipsoid from the round sphere: crushed enough that folds cut the first two steps
    P, T, B, A = _ellipsoid_problem((8.0, 1.0, 0.25))
    run = lambda **kw: membrane.newton_sphere(P, T, B, A, options=membrane.RelaxOptions(
        max_steps=12, tol=1e-6, reweight=10, area=64.0, cg_steps=30, **kw))
    Q0, info0, _ = run()
    Q1, info1, _ = run(trace=True)
    trace = info1["trace"]
    assert np.array_equal(Q0, Q1) and info0["steps"] == info1["steps"]
    assert len(trace) == info1["steps"]
    for r in trace:
        assert 0 <= r["cg"] <= 30 and r["cg_residual"] >= 0
        assert 0 < r["step"] <= r["first_trial"] <= 1
        # the accepted step ends before the first fold along the Newton step, and lowers the energy
        assert r["fold"] is None or r["step"] < r["fold"]
        assert r["actual"] > 0 and r["predicted"] > 0
    assert any(r["fold"] is not None for r in trace), "no step was cut by a fold: the test is too easy"


def test_convergence_needs_converged_if():
    """A step below tol is convergence only where converged_if holds (map_surface: area p95 at
    most the area target): with it false the relaxation goes on, here to its step limit."""
    P, T, B, A = _ellipsoid_problem()
    opts = lambda gate: membrane.RelaxOptions(max_steps=5, tol=1e9, window=1, converged_if=gate)
    _, info, _ = membrane.newton_sphere(P, T, B, A, options=opts(lambda X: True))
    assert info["stopped"] == "converged" and info["steps"] == 1
    seen = []
    _, info, _ = membrane.newton_sphere(P, T, B, A, options=opts(lambda X: seen.append(1) or False))
    assert info["stopped"] == "step limit" and info["steps"] == 5 and len(seen) == 5


def test_hand_back_returns_a_map_not_good_enough_at_the_soft_budget():
    P, T, B, A = _ellipsoid_problem()
    opts = lambda back: membrane.RelaxOptions(max_steps=6, tol=1e-9, soft_steps=0,
                                              good_enough=lambda X: False, hand_back=back)
    _, info, _ = membrane.newton_sphere(P, T, B, A, options=opts(True))
    assert info["stopped"] == "not good enough" and info["steps"] == 1
    _, info, _ = membrane.newton_sphere(P, T, B, A, options=opts(False))
    assert info["stopped"] == "step limit" and info["steps"] == 6


def test_paper_route_relaxes_an_elongated_shape_with_the_area_term(monkeypatch):
    """A 100:1 cigar: the paper's membrane alone ran ~290 steps to its time budget while area p95
    rose from 1.15 to 1.66. An elongated tube (surface._elongated_tube) now has the area term from
    the first step; a paper map that is not one relaxes on with it at an energy plateau past the
    area target or past the rule's budget. Both end within the area target."""
    from core import map_surface, surface
    from demo_scenes import domains
    from test_surface import assert_valid_map
    V, T = domains.icosphere(4)
    V = V * np.array([1.0, 0.01, 0.01])
    monkeypatch.setattr(surface, "_elongated_tube", lambda *a: True)
    m = map_surface(V, T)
    rel = m.report["relax"]
    assert m.report["path"] == "paper" and rel["area_term_from"] == 0, rel
    assert rel["stopped"] in ("soft budget", "converged") and m.report["area_distortion_p95"] <= 1.5
    assert_valid_map(m, V)
    monkeypatch.setattr(surface, "_elongated_tube", lambda *a: False)
    m = map_surface(V, T)
    rel = m.report["relax"]
    assert m.report["path"] == "paper" and rel["area_term_from"] > 0, rel
    assert rel["stopped"] in ("soft budget", "converged") and m.report["area_distortion_p95"] <= 1.5
    assert_valid_map(m, V)


def test_relaxation_past_the_budget_stops_at_the_area_target(monkeypatch):
    """A relaxation that runs past the rule's budget (here a rule of 0 steps, the start made to
    look as if it had left room for a step) stops at its first step within the area target;
    with the caller's relax_time it goes on to convergence."""
    from core import map_surface, surface
    from test_embedding import _creature
    V, T = _creature("quadruped_small")
    _no_budget(monkeypatch, surface)
    monkeypatch.setattr(surface, "FAIR_AREA_P95", 50.0)
    monkeypatch.setattr(surface, "FIRST_STEPS", -np.inf)
    rel = map_surface(V, T).report["relax"]
    assert rel["steps"] == 1 and rel["stopped"] == "soft budget", rel
    rel = map_surface(V, T, relax_time=60.0).report["relax"]
    assert rel["steps"] > 1 and rel["stopped"] != "soft budget", rel
