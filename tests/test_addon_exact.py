"""The exact morph in Blender: dmap.morph_exact builds a new object from the overlay."""
import os

import numpy as np
import pytest

import bpy  # noqa: E402  (a requirement: a missing bpy must fail, not skip)
import conftest_bpy as H  # noqa: E402
from conftest_bpy import clean  # noqa: E402,F401  (autouse: each test starts from an empty scene)

DM = H.load_addon()
api = DM.addon.api
core = DM.core
MESHES = os.path.join(os.path.dirname(__file__), "data", "meshes", "good")


def activate(obj):
    bpy.context.view_layer.objects.active = obj
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)


def coords(obj):
    a = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", a)
    return a.reshape(-1, 3).astype(np.float64)


def tris(obj):
    T, _ = H.loop_tris(obj)
    return T


def diag(V):
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def same_surface(X, TX, V, TV, tol):
    d1 = core.morph.point_mesh_distance(X, V, TV).max()
    d2 = core.morph.point_mesh_distance(V, X, TX).max()
    assert d1 <= tol and d2 <= tol, (d1, d2, tol)


def uv_area(uv, L):
    a, b, c = uv[L[:, 0]], uv[L[:, 1]], uv[L[:, 2]]
    return 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def edge_set(obj, mask):
    E = np.empty(2 * len(obj.data.edges), dtype=np.int32)
    obj.data.edges.foreach_get("vertices", E)
    return E.reshape(-1, 2)[mask]


def seg_length(V, E):
    return float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).sum())


def test_exact_morph_cube_to_ico_carries_everything():
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.active_object
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.subdivide(number_cuts=3)
    bpy.ops.object.mode_set(mode='OBJECT')
    me = cube.data
    # seams on the cube's feature edges (both ends on two faces' planes), sharp on one face's border
    co = coords(cube)
    E = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", E)
    E = E.reshape(-1, 2)
    feat = ((np.abs(np.abs(co[E]) - 1) < 1e-6).all(axis=1).sum(axis=1) >= 2)
    me.edges.foreach_set("use_seam", feat)
    top = (np.abs(co[E][:, :, 2] - 1) < 1e-6).all(axis=1) & feat
    att = me.attributes.new("sharp_edge", 'BOOLEAN', 'EDGE')
    att.data.foreach_set("value", top)
    for name in ("red", "blue"):
        me.materials.append(bpy.data.materials.new(name))
    cen = np.empty(3 * len(me.polygons), dtype=np.float32)
    me.polygons.foreach_get("center", cen)
    mat = (cen.reshape(-1, 3)[:, 0] > 0).astype(np.int32)
    me.polygons.foreach_set("material_index", mat)
    cube.rotation_euler = (0.2, 0.4, 0.1)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, location=(3, 0, 0))
    ico = bpy.context.active_object
    ico.data.materials.append(bpy.data.materials.new("green"))
    activate(cube)
    before_a, before_b = H.mesh_state(cube), H.mesh_state(ico)
    n_obj = len(bpy.data.objects)
    assert bpy.ops.dmap.morph_exact.poll()
    assert bpy.ops.dmap.morph_exact(target=ico.name, two_step=True) == {'FINISHED'}
    assert H.mesh_state(cube) == before_a and H.mesh_state(ico) == before_b      # untouched
    new = bpy.data.objects[f"{cube.name} to {ico.name}"]
    assert len(bpy.data.objects) == n_obj + 1
    assert [k.name for k in new.data.shape_keys.key_blocks] == \
        ["Basis", f"DM Morph:{ico.name} sphere", f"DM Morph:{ico.name}"]
    assert not new.data.validate(verbose=True)                                    # nothing to fix
    np.testing.assert_allclose(np.array(new.matrix_world), np.array(cube.matrix_world))
    # Basis is the cube exactly (up to float32 storage), every cube vertex is a vertex of it
    X, TX = coords(new), tris(new)
    Va, Ta = coords(cube), tris(cube)
    same_surface(X, TX, Va, Ta, 1e-6 * diag(Va))
    assert core.morph.point_mesh_distance(Va, X, np.stack([np.arange(len(X))] * 3, 1)).max() < 1e-6
    # the key is the ico sphere as modelled, in its object space (not turned, not moved)
    Xb = H.key_coords(new, f"DM Morph:{ico.name}")
    Vb, Tb = coords(ico), tris(ico)
    same_surface(Xb, TX, Vb, Tb, 1e-6 * diag(Vb))
    # the overlay the add-on used (deterministic): per-face data comes from the right faces
    sa, ra = api.get_mapping(cube)
    sb, rb = api.get_mapping(ico)
    ov = core.overlay(ra["surface"], rb["surface"])
    assert len(ov.triangles) == len(new.data.polygons)
    mat_new = np.empty(len(new.data.polygons), dtype=np.int32)
    new.data.polygons.foreach_get("material_index", mat_new)
    np.testing.assert_array_equal(mat_new, mat[sa.tri_polygon[ov.face_a]])
    assert [m.name for m in new.data.materials] == ["red", "blue"]
    mb = np.empty(len(new.data.polygons), dtype=np.int32)
    new.data.attributes["dm_material_b"].data.foreach_get("value", mb)
    assert (mb == 0).all()
    # UV maps: A's and B's (prefixed); A's layout tiled exactly: UV area per cube quad is kept
    assert [u.name for u in new.data.uv_layers] == ["UVMap", f"{ico.name} UVMap"]
    _, Ln = H.loop_tris(new)
    _, La = H.loop_tris(cube)

    def uvs(obj, name):
        a = np.empty(2 * len(obj.data.loops), dtype=np.float32)
        obj.data.uv_layers[name].data.foreach_get("uv", a)
        return a.reshape(-1, 2).astype(np.float64)
    area_new = np.bincount(sa.tri_polygon[ov.face_a], uv_area(uvs(new, "UVMap"), Ln), minlength=len(me.polygons))
    area_a = np.bincount(sa.tri_polygon, uv_area(uvs(cube, "UVMap"), La), minlength=len(me.polygons))
    np.testing.assert_allclose(area_new, area_a, rtol=1e-4, atol=1e-9)
    assert uv_area(uvs(new, f"{ico.name} UVMap"), Ln).sum() > 0
    # seams and sharp edges: carried onto the same lines, with the same total length
    seam_new = np.zeros(len(new.data.edges), dtype=bool)
    new.data.edges.foreach_get("use_seam", seam_new)
    assert seg_length(X, edge_set(new, seam_new)) == pytest.approx(seg_length(Va, E[feat]), rel=1e-5)
    sh = np.zeros(len(new.data.edges), dtype=bool)
    new.data.attributes["sharp_edge"].data.foreach_get("value", sh)
    assert seg_length(X, edge_set(new, sh)) == pytest.approx(seg_length(Va, E[top]), rel=1e-5)
    mid = 0.5 * (X[edge_set(new, sh)[:, 0]] + X[edge_set(new, sh)[:, 1]])
    assert (np.abs(mid[:, 2] - 1) < 1e-5).all()
    # Animate Morph works on the new object
    activate(new)
    assert bpy.ops.dmap.animate_morph(target=ico.name, two_step=True, frame_start=1, frame_end=81) == {'FINISHED'}
    bpy.context.scene.frame_set(41)
    assert new.data.shape_keys.key_blocks[f"DM Morph:{ico.name}"].value == pytest.approx(1.0)
    # re-running replaces our own object, it does not pile up copies
    activate(cube)
    assert bpy.ops.dmap.morph_exact(target=ico.name, space='WORLD') == {'FINISHED'}
    assert len(bpy.data.objects) == n_obj + 1
    new = bpy.data.objects[f"{cube.name} to {ico.name}"]
    assert [k.name for k in new.data.shape_keys.key_blocks] == ["Basis", f"DM Morph:{ico.name}"]
    # 'In Place': the key is the ico sphere where it stands
    Xw = H.key_coords(new, f"DM Morph:{ico.name}")
    Mn, Mi = np.array(new.matrix_world), np.array(ico.matrix_world)
    same_surface(Xw @ Mn[:3, :3].T + Mn[:3, 3], tris(new), Vb @ Mi[:3, :3].T + Mi[:3, 3], Tb, 1e-5 * diag(Vb))
    assert 'UNDO' in bpy.types.DMAP_OT_morph_exact.bl_options


def test_exact_morph_errors_create_nothing():
    bpy.ops.mesh.primitive_torus_add(location=(3, 0, 0))
    tor = bpy.context.active_object
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
    src = bpy.context.active_object
    before = H.mesh_state(src)
    n_obj, n_me = len(bpy.data.objects), len(bpy.data.meshes)
    with pytest.raises(RuntimeError, match="target 'Torus'.*genus 1"):
        bpy.ops.dmap.morph_exact(target=tor.name)
    with pytest.raises(RuntimeError, match="not found"):
        bpy.ops.dmap.morph_exact(target="nope")
    # a user's object already has the name: refused, not overwritten
    bpy.ops.mesh.primitive_uv_sphere_add(location=(0, 3, 0))
    other = bpy.context.active_object
    bpy.data.objects.new(f"{src.name} to {other.name}", None).location = (9, 9, 9)
    n_obj, n_me = len(bpy.data.objects), len(bpy.data.meshes)
    activate(src)
    with pytest.raises(RuntimeError, match="exists and is not a Domain Mapper exact morph"):
        bpy.ops.dmap.morph_exact(target=other.name)
    assert len(bpy.data.objects) == n_obj and len(bpy.data.meshes) == n_me
    assert H.mesh_state(src) == before
    activate(None)
    assert not bpy.ops.dmap.morph_exact.poll()


def test_sphere_to_cube_keeps_the_corners():
    """The exact morph's last key has the cube's 8 corners; the in-place key (the sphere's own
    vertices on the cube) cuts them off."""
    bpy.ops.mesh.primitive_cube_add(location=(3, 0, 0))
    cube = bpy.context.active_object
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.subdivide(number_cuts=2)
    bpy.ops.object.mode_set(mode='OBJECT')
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3)
    ico = bpy.context.active_object
    assert bpy.ops.dmap.morph_exact(target=cube.name) == {'FINISHED'}
    assert bpy.ops.dmap.morph_to_target(target=cube.name) == {'FINISHED'}
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    new = bpy.data.objects[f"{ico.name} to {cube.name}"]
    Xb = H.key_coords(new, f"DM Morph:{cube.name}")
    assert np.linalg.norm(Xb[:, None] - corners[None], axis=2).min(axis=0).max() < 1e-6
    P = H.key_coords(ico, f"DM Morph:{cube.name}")
    assert core.morph.point_mesh_distance(corners, P, tris(ico)).max() > 1e-2


def test_failure_while_writing_leaves_nothing(monkeypatch):
    bpy.ops.mesh.primitive_cube_add(location=(3, 0, 0))
    cube = bpy.context.active_object
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
    ico = bpy.context.active_object
    n_obj, n_me = len(bpy.data.objects), len(bpy.data.meshes)
    md = DM.addon.mesh_data

    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(md, "write_shape_key", boom)     # fails after the object was made
    with pytest.raises(RuntimeError, match="disk full"):
        bpy.ops.dmap.morph_exact(target=cube.name)
    assert len(bpy.data.objects) == n_obj and len(bpy.data.meshes) == n_me
    assert f"{ico.name} to {cube.name}" not in bpy.data.objects


@pytest.mark.parametrize("pair", ["paper", "shared"])
def test_exact_morph_validates_on_real_pairs(pair):
    from demo_scenes import blend_demo, domains
    from core.io import read_mesh
    if pair == "paper":
        a = blend_demo.object_from_arrays("star", *domains.star(3))
        b = blend_demo.object_from_arrays("maze", *domains.maze(), location=(3.0, 0.0, 0.0))
    else:
        a = blend_demo.object_from_arrays("hand", *read_mesh(os.path.join(MESHES, "hand.off")))
        b = blend_demo.object_from_arrays("spot", *read_mesh(os.path.join(MESHES, "spot.ply")),
                                          location=(3.0, 0.0, 0.0))
    activate(a)
    assert bpy.ops.dmap.morph_exact(target=b.name) == {'FINISHED'}
    new = bpy.data.objects[f"{a.name} to {b.name}"]
    assert not new.data.validate(verbose=True)
    X, TX = coords(new), tris(new)
    same_surface(X, TX, coords(a), tris(a), 1e-6 * diag(coords(a)))
    same_surface(H.key_coords(new, f"DM Morph:{b.name}"), TX, coords(b), tris(b), 1e-6 * diag(coords(b)))


def _harness(task):
    return H.modal_harness(bpy.types.DMAP_OT_morph_exact, task, ("_done", "_cleanup", "_on_step", "_finish"))


def test_modal_exact_morph_in_a_worker_without_window():
    """invoke()'s path: the overlay runs in a worker process, modal() polls it; the result is the
    same object as the synchronous execute() makes; Esc ends the worker and makes nothing."""
    import time
    import types
    from demo_scenes import blend_demo, domains
    a = blend_demo.object_from_arrays("star", *domains.star(3))
    b = blend_demo.object_from_arrays("maze", *domains.maze(), location=(3.0, 0.0, 0.0))
    cls, op, ctx = _harness(api.ExactTask(a, b, two_step=True))
    timer = types.SimpleNamespace(type='TIMER')
    t0 = time.perf_counter()
    while (r := cls.modal(op, ctx, timer)) == {'RUNNING_MODAL'}:
        assert time.perf_counter() - t0 < 120
        time.sleep(0.05)
    assert r == {'FINISHED'}, op.reports
    assert any(c[0] == "progress_update" for c in ctx.window_manager.calls)
    assert ("status_text_set", (None,)) in ctx.workspace.calls
    new = bpy.data.objects[f"{a.name} to {b.name}"]
    X = coords(new)
    Xb = H.key_coords(new, f"DM Morph:{b.name}")
    n_poly = len(new.data.polygons)
    activate(a)
    assert bpy.ops.dmap.morph_exact(target=b.name, two_step=True) == {'FINISHED'}   # synchronous
    new = bpy.data.objects[f"{a.name} to {b.name}"]
    assert len(new.data.polygons) == n_poly
    np.testing.assert_array_equal(coords(new), X)
    np.testing.assert_array_equal(H.key_coords(new, f"DM Morph:{b.name}"), Xb)
    # Esc: worker ended, nothing made; a mesh edited meanwhile: refused, nothing made
    n_obj = len(bpy.data.objects)
    cls, op, ctx = _harness(api.ExactTask(b, a))
    assert cls.modal(op, ctx, types.SimpleNamespace(type='MOUSEMOVE')) == {'PASS_THROUGH'}
    assert cls.modal(op, ctx, types.SimpleNamespace(type='ESC')) == {'CANCELLED'}
    assert not op._task.job.alive
    assert any("cancelled" in m for _, m in op.reports)
    cls, op, ctx = _harness(api.ExactTask(b, a))
    b.data.vertices[0].co.x += 0.01
    while (r := cls.modal(op, ctx, timer)) == {'RUNNING_MODAL'}:
        time.sleep(0.05)
    assert r == {'CANCELLED'} and any("changed" in m for _, m in op.reports)
    assert len(bpy.data.objects) == n_obj
