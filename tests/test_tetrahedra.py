"""Tet meshing in a worker process (core/tetrahedra.py run_mesher, core/mesher_job.py): a refused
surface or a crash in the mesher gives MesherFailed, a deadline ends a running mesher, and a
worker kept between calls gives the same tets as a fresh one. Fake meshers stand in where the
property must not depend on how fast the machine is (one that never ends, one that aborts)."""
import sys
import time

import numpy as np
import pytest

import core
from core import tetrahedra as tt
from demo_scenes import domains as D

FAKE_TETGEN = '''
import os, time
class TetGen:
    def __init__(self, V, T):
        pass
    def tetrahedralize(self, switches):
        if "abort" in switches:
            os.abort()                        # as TetGen does on some inputs
        time.sleep(600)                       # a run that outlasts any budget
'''


@pytest.fixture
def workers(monkeypatch):
    """Fresh workers only, each one recorded; none left idle afterwards."""
    tt._stop_idle()
    made = []

    class Recorded(tt._Worker):
        def __init__(self):
            super().__init__()
            made.append(self)
    monkeypatch.setattr(tt, "_Worker", Recorded)
    yield made
    tt._stop_idle()


@pytest.fixture
def fake_tetgen(tmp_path, monkeypatch, workers):
    (tmp_path / "tetgen.py").write_text(FAKE_TETGEN)
    monkeypatch.setattr(sys, "path", [str(tmp_path)] + sys.path)    # the worker's PYTHONPATH
    return workers


def test_refused_surface_gives_mesher_failed_and_the_worker_goes_on(workers, tmp_path,
                                                                   monkeypatch):
    """TetGen's refusals come back as MesherFailed with its message; the files it leaves
    behind (skipped faces) go with the job's folder; the same worker meshes the next one."""
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))      # the worker's and jobs' folder
    V, T = D.icosphere(1)
    with pytest.raises(tt.MesherFailed, match="tetgen: RuntimeError: .*manifold"):
        tt.run_mesher("tetgen", V, T[1:], {"switches": "pq1.5/10YQ"})          # open
    with pytest.raises(tt.MesherFailed, match="self-intersections"):
        tt.run_mesher("tetgen", np.vstack([V, V + 0.3]), np.vstack([T, T + len(V)]),
                      {"switches": "pq1.5/10YQ"})
    X, tets = tt.run_mesher("tetgen", V, T, {"switches": "pq1.5/10YQ"})
    assert len(tets) > 0 and np.array_equal(X[:len(V)], V)
    assert len(workers) == 1                    # a refusal does not cost a new process
    assert [p.name for p in tmp_path.rglob("*") if p.name.startswith(("tetgen", "dm_tets"))] == []


def test_deadline_ends_a_running_mesher(fake_tetgen):
    V, T = D.icosphere(1)
    t0 = time.perf_counter()
    with pytest.raises(core.TimeBudgetExceeded, match="tetgen was stopped after"):
        tt.run_mesher("tetgen", V, T, {"switches": "pq1.5/10YQ"}, deadline=t0 + 1.0)
    assert len(fake_tetgen) == 1 and fake_tetgen[0].proc.poll() is not None   # it was ended
    assert tt._IDLE == []


def test_crash_in_the_mesher_gives_mesher_failed(fake_tetgen):
    V, T = D.icosphere(1)
    with pytest.raises(tt.MesherFailed, match=r"tetgen ended without a result \(exit code"):
        tt.run_mesher("tetgen", V, T, {"switches": "abort"}, deadline=time.perf_counter() + 300)
    assert fake_tetgen[0].proc.poll() is not None and tt._IDLE == []


def test_kept_worker_gives_the_same_tets_as_a_fresh_one(workers):
    """start_mesher's worker serves the calls that follow; its second and third runs of one
    input equal, bit for bit, the run of a worker that meshed nothing before."""
    V, T = D.icosphere(3)
    opts = {"switches": "pq1.5/10Ya0.002Q"}
    tt.start_mesher()
    runs = [tt.run_mesher("tetgen", V, T, opts) for _ in range(3)]
    assert len(workers) == 1
    tt._stop_idle()
    runs.append(tt.run_mesher("tetgen", V, T, opts))
    assert len(workers) == 2 and len(runs[0][1]) > 100
    for X, tets in runs[1:]:
        assert np.array_equal(X, runs[0][0]) and np.array_equal(tets, runs[0][1])
