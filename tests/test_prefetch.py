"""Conforming tets begun before the surface map (core.prefetch): the same map, stoppable."""
import os
import time

import numpy as np
import pytest

import core
from core import prefetch
from core.io import read_mesh
from core.mesh import TimeBudgetExceeded

MESHES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "meshes", "good")
pytest.importorskip("tetgen")


def _hand():
    return read_mesh(os.path.join(MESHES, "hand.off"))


def test_prefetched_tets_give_the_same_map(monkeypatch):
    # map_domain begins TetGen before mapping the surface (or, given the surface, before its
    # crossing check); the tets it takes are those of the welded surface, so the map is the one
    # made without a prefetch, bit for bit
    V, T = _hand()
    prefetch.cancel_all()
    one = core.map_domain(V, T, tet_edge_length=0.15)
    assert not prefetch._PENDING                          # taken, not left running
    m = core.map_surface(V, T)
    two = core.map_domain(V, T, surface=m, tet_edge_length=0.15)
    assert not prefetch._PENDING
    monkeypatch.setattr(prefetch, "prefetch_tets", lambda *a, **k: None)
    three = core.map_domain(V, T, surface=m, tet_edge_length=0.15)
    assert one.report["route"] == "conforming" and one.report["valid"]
    for d in (two, three):
        assert np.array_equal(one.tets, d.tets) and np.array_equal(one.ball, d.ball)
        assert np.array_equal(one.tet_vertices, d.tet_vertices)


def test_prefetch_is_taken_only_for_its_surface_and_size():
    V, T = _hand()
    m = core.map_surface(V, T)
    assert core.prefetch_tets(V, T, 0.15)
    vol = prefetch.max_volume(m.vertices, 0.15)
    assert prefetch.take_tets(m.vertices, m.triangles, 2 * vol) is None      # another size
    X, tets = prefetch.take_tets(m.vertices, m.triangles, vol)
    assert np.array_equal(X[:len(m.vertices)], m.vertices) and tets.shape[1] == 4
    assert prefetch.take_tets(m.vertices, m.triangles, vol) is None          # taken once


def test_prefetch_past_the_deadline_is_stopped(monkeypatch):
    V, T = _hand()
    m = core.map_surface(V, T)
    assert core.prefetch_tets(V, T, 0.02)                 # fine tets: TetGen takes a while
    vol = prefetch.max_volume(m.vertices, 0.02)
    with pytest.raises(TimeBudgetExceeded, match="TetGen"):
        prefetch.take_tets(m.vertices, m.triangles, vol, deadline=time.perf_counter())
    # a progress callback that raises (the user cancels) stops it as well; it is called at
    # once when the heartbeat is 0 (the tets cannot be ready microseconds after they began)
    from core import tetrahedra as tt
    monkeypatch.setattr(tt, "HEARTBEAT", 0.0)
    key = core.prefetch_tets(V, T, 0.02)
    pending = prefetch._PENDING[key]

    def cancel(stage, fraction):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        prefetch.take_tets(m.vertices, m.triangles, vol, progress=cancel)
    assert pending.cancelled and key not in prefetch._PENDING


def test_prefetch_of_bad_input_begins_nothing():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    assert core.prefetch_tets(V, np.array([[0, 1, 2], [0, 1, 3]])) is None   # open
    assert not prefetch._PENDING


def test_map_domain_leaves_no_prefetch_running(monkeypatch):
    # when the tets begun are not taken (here: the route fails), map_domain cancels them, so
    # no TetGen keeps running for a map that has ended
    import core.domain as cd
    begun = []
    real = prefetch.prefetch_tets

    def spy(*a, **k):
        key = real(*a, **k)
        begun.append(prefetch._PENDING[key])
        return key

    def fail(*a, **k):
        raise RuntimeError("no route")

    monkeypatch.setattr(prefetch, "prefetch_tets", spy)
    monkeypatch.setattr(cd, "_route", fail)
    V, T = _hand()
    with pytest.raises(RuntimeError, match="no route"):
        core.map_domain(V, T, tet_edge_length=0.02)
    assert len(begun) == 1 and begun[0].cancelled and not prefetch._PENDING
