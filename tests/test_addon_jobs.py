"""The worker-process job runner (addon/jobs.py), driven directly without a window."""
import time

import numpy as np
import pytest

import bpy  # noqa: F401,E402  (a requirement: fail, not skip, without it)
import conftest_bpy as H  # noqa: E402

DM = H.load_addon()
jobs = DM.addon.jobs
core = DM.core


def icosphere_arrays(level=2):
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(level):
        edges = {}
        def mid(a, b):
            k = (min(a, b), max(a, b))
            if k not in edges:
                edges[k] = len(V) + len(edges)
            return edges[k]
        newF = []
        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            newF += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        M = np.array([(V[a] + V[b]) / 2 for (a, b), _ in sorted(edges.items(), key=lambda kv: kv[1])])
        V = np.vstack([V, M])
        F = np.array(newF)
    return V / np.linalg.norm(V, axis=1, keepdims=True), F


def test_map_job_matches_synchronous_run():
    V, T = icosphere_arrays()
    job = jobs.start("map", {"vertices": V, "triangles": T, "options": {}}, core_module=core)
    assert job.pid is not None
    stages = set()
    t0 = time.perf_counter()
    while True:
        stage, frac, done, payload = job.poll()
        stages.add(stage)
        assert 0.0 <= frac <= 1.0
        if done:
            break
        assert time.perf_counter() - t0 < 120
        time.sleep(0.02)
    assert not isinstance(payload, jobs.JobError), payload
    sm = payload["surface"]
    assert isinstance(sm, core.SurfaceMap)
    ref = core.map_surface(V, T)
    np.testing.assert_allclose(sm.sphere, ref.sphere, atol=1e-12)
    np.testing.assert_array_equal(sm.labels, ref.labels)
    assert sm.report["flipped"] == 0
    assert not job.alive and frac == 1.0


def test_cancel_terminates_worker():
    job = jobs.start("sleep", {"steps": 400, "dt": 0.05})
    t0 = time.perf_counter()
    while job.poll()[1] <= 0.0:        # wait for the first progress message from the child
        assert time.perf_counter() - t0 < 60, "no progress from the worker"
        time.sleep(0.02)
    assert job.poll()[0] == "sleeping" and job.alive
    job.cancel()
    assert not job.alive
    stage, frac, done, payload = job.poll()
    assert done and stage == "cancelled" and isinstance(payload, jobs.JobError)
    assert payload.kind == "Cancelled"


def test_worker_errors_come_back():
    job = jobs.start("fail", {"message": "boom 42"})
    stage, frac, done, payload = job.wait(timeout=60)
    assert done and isinstance(payload, jobs.JobError)
    assert payload.kind == "MeshError" and "boom 42" in str(payload)
    # a real core error: an octahedron with one face twice
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    T = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5],
                  [0, 3, 5], [0, 3, 5]])
    job = jobs.start("map", {"vertices": V, "triangles": T, "options": {}}, core_module=core)
    _, _, done, payload = job.wait(timeout=60)
    assert isinstance(payload, jobs.JobError) and "duplicate faces" in payload.message


def test_worker_module_does_not_import_bpy():
    import ast
    import os
    for name in ("worker.py", "jobs.py"):
        src = open(os.path.join(H.ROOT, "addon", name)).read()
        mods = set()
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.Import):
                mods |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods.add(node.module.split(".")[0])
        assert "bpy" not in mods and "threading" not in mods


def _fresh():
    import bpy
    H.reset()
    DM.addon.cache.clear()
    H.load_addon()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3)
    return bpy.context.active_object


def test_map_task_like_the_modal_operator():
    api = DM.addon.api
    obj = _fresh()
    before = H.mesh_state(obj)
    task = api.MapTask(obj, {"cap_layers": 2})
    assert H.mesh_state(obj) == before            # nothing written while running
    t0 = time.perf_counter()
    while not task.step()[2]:
        assert time.perf_counter() - t0 < 120
        time.sleep(0.02)
    obj2, rep = task.finish()
    assert obj2 == obj and rep["surface"]["flipped"] == 0
    S = H.key_coords(obj, "DM Sphere")
    ref = core.map_surface(api.MeshArrays(obj).vertices, api.MeshArrays(obj).triangles, cap_layers=2)
    np.testing.assert_allclose(S, ref.sphere[ref.vertex_map], atol=1e-5)


def test_map_task_cancel_and_changed_mesh_leave_object_untouched():
    import bpy
    api = DM.addon.api
    obj = _fresh()
    before = H.mesh_state(obj)
    task = api.MapTask(obj, {})
    task.cancel()
    assert task.step()[2] and not task.job.alive
    with pytest.raises(api.MapError, match="cancelled"):
        task.finish()
    assert H.mesh_state(obj) == before
    # the user edits the mesh while the worker runs: nothing is written
    task = api.MapTask(obj, {})
    obj.data.vertices[0].co.x += 0.01
    before = H.mesh_state(obj)
    task.job.wait(timeout=120)
    task.step()
    with pytest.raises(api.MapError, match="changed"):
        task.finish()
    assert H.mesh_state(obj) == before
    # a worker error (genus 1) reaches the user
    bpy.ops.mesh.primitive_torus_add()
    tor = bpy.context.active_object
    before = H.mesh_state(tor)
    task = api.MapTask(tor, {})
    task.job.wait(timeout=120)
    task.step()
    with pytest.raises(api.MapError, match="genus 1"):
        task.finish()
    assert H.mesh_state(tor) == before


def _modal_harness(task):
    import bpy
    return H.modal_harness(bpy.types.DMAP_OT_map_domain, task,
                           ("_after_write", "_notes", "_error", "_cleanup", "_on_step", "_redraw", "_finish"),
                           carry="NONE", carry_collection="")


def test_modal_operator_loop_without_window():
    import types
    ops_mod = DM.addon.operators
    api = DM.addon.api
    obj = _fresh()
    cls, op, ctx = _modal_harness(api.MapTask(obj, {}))
    timer = types.SimpleNamespace(type='TIMER')
    t0 = time.perf_counter()
    while True:
        r = cls.modal(op, ctx, timer)
        if r != {'RUNNING_MODAL'}:
            break
        assert api.object_uid(obj) in ops_mod.RUNNING
        assert time.perf_counter() - t0 < 120
        time.sleep(0.05)
    assert r == {'FINISHED'}, op.reports
    assert api.object_uid(obj) not in ops_mod.RUNNING
    assert any(c[0] == "status_text_set" and c[1][0] and "Domain Mapper" in c[1][0] for c in ctx.workspace.calls)
    assert ("status_text_set", (None,)) in ctx.workspace.calls
    assert any(c[0] == "progress_update" for c in ctx.window_manager.calls)
    assert "DM Sphere" in obj.data.shape_keys.key_blocks
    # Esc cancels: worker ended, object untouched
    obj2 = _fresh()
    before = H.mesh_state(obj2)
    cls, op, ctx = _modal_harness(api.MapTask(obj2, {}))
    assert cls.modal(op, ctx, types.SimpleNamespace(type='MOUSEMOVE')) == {'PASS_THROUGH'}
    assert cls.modal(op, ctx, types.SimpleNamespace(type='ESC')) == {'CANCELLED'}
    assert not op._task.job.alive
    assert H.mesh_state(obj2) == before
    assert any("cancelled" in m for _, m in op.reports)
