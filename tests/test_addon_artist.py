"""The add-on as an artist uses it: the panel's buttons, shape-key values, stale results, modifiers,
mirrored targets, relative paths, seams on quads and n-gons, and shared or clashing data."""
import os
import time
import types
import warnings

import numpy as np
import pytest

import bpy  # noqa: E402  (a requirement: a missing bpy must fail, not skip)
import conftest_bpy as H  # noqa: E402
from conftest_bpy import clean  # noqa: E402,F401  (autouse: each test starts from an empty scene)

DM = H.load_addon()
api = DM.addon.api
core = DM.core
TET = 0.15          # coarse tets: the interior tests stay fast


def ico(subdivisions=2, **kw):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=subdivisions, **kw)
    return bpy.context.active_object


def cube(cuts=2, **kw):
    bpy.ops.mesh.primitive_cube_add(**kw)
    obj = bpy.context.active_object
    if cuts:
        bpy.ops.object.mode_set(mode='EDIT')
        bpy.ops.mesh.subdivide(number_cuts=cuts)
        bpy.ops.object.mode_set(mode='OBJECT')
    return obj


def activate(obj, *others):
    bpy.context.view_layer.objects.active = obj
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj or o in others)


def value_at(obj, name, frame):
    bpy.context.scene.frame_set(frame)
    return obj.data.shape_keys.key_blocks[name].value


def evaluated_coords(obj):
    dg = bpy.context.evaluated_depsgraph_get()
    me = obj.evaluated_get(dg).to_mesh()
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    obj.evaluated_get(dg).to_mesh_clear()
    return co.reshape(-1, 3).astype(np.float64)


def signed_volume(P, T):
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


class Layout:
    """A UILayout stand-in that keeps the properties the panel sets on each operator button."""

    def __init__(self, ops=None, labels=None):
        self.ops = {} if ops is None else ops
        self.labels = [] if labels is None else labels

    def operator(self, idname, **kw):
        self.ops[idname] = types.SimpleNamespace()
        return self.ops[idname]

    def label(self, text="", **kw):
        self.labels.append(text)

    def __getattr__(self, name):
        return lambda *a, **k: Layout(self.ops, self.labels)


def draw_panel():
    lay = Layout()
    DM.addon.panel.DMAP_PT_panel.draw(types.SimpleNamespace(layout=lay), bpy.context)
    return lay


def press(lay, idname):
    """Run the operator with the properties the panel's button carries."""
    return getattr(bpy.ops.dmap, idname.split(".")[1])(**vars(lay.ops[idname]))


# 1 -------------------------------------------------------------------------------------------

def test_new_keys_start_at_zero_and_user_keys_keep_their_values():
    obj = ico()
    obj.shape_key_add(name="Basis")
    mine = obj.shape_key_add(name="Mine", from_mix=False)
    mine.value = 0.3
    tgt = cube(location=(3, 0, 0))
    activate(obj)
    basis = H.key_coords(obj, "Basis")
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    kbs = obj.data.shape_keys.key_blocks
    assert kbs["DM Sphere"].value == 0.0 and kbs["Mine"].value == pytest.approx(0.3)
    mine.value = 0.0
    # Map then the panel's default two-step Morph: every new key at 0, the mesh shows its Basis
    assert bpy.ops.dmap.morph_to_target(target=tgt.name, two_step=True) == {'FINISHED'}
    for name in ("DM Sphere", f"DM Morph:{tgt.name}", f"DM Morph:{tgt.name} sphere"):
        assert kbs[name].value == 0.0, name
    np.testing.assert_allclose(evaluated_coords(obj), basis, atol=1e-6)
    # a value the user gave one of our keys stays through a re-run
    kbs["DM Sphere"].value = 0.5
    assert bpy.ops.dmap.map_domain(cap_layers=2) == {'FINISHED'}
    assert kbs["DM Sphere"].value == pytest.approx(0.5)


# 2 -------------------------------------------------------------------------------------------

def test_plan_path_with_coincident_ends_is_an_error_in_world_coordinates():
    obj = ico(subdivisions=3, location=(5, 0, 0))
    obj.scale = (2, 2, 2)
    assert bpy.ops.dmap.map_domain(interior=True, tet_edge_length=TET) == {'FINISHED'}
    bpy.context.scene.cursor.location = (5.25, 0.5, 0.0)
    n_obj = len(bpy.data.objects)
    # the panel's default: no Empties, both ends at the 3D cursor
    with pytest.raises(RuntimeError, match=r"coincide.*\(5\.25, 0\.5, 0\)"):
        bpy.ops.dmap.plan_path(use_scene=True)
    assert len(bpy.data.objects) == n_obj and "dm_path_report" not in obj
    # outside: the message quotes the world point the user picked
    bpy.context.scene.cursor.location = (9.0, 0.0, 0.0)
    s = bpy.context.scene.dmap
    bpy.ops.object.empty_add(location=(5.0, 0.0, 0.0))
    s.start_object = bpy.context.active_object
    activate(obj)
    with pytest.raises(RuntimeError, match=r"end \(9, 0, 0\).*outside"):
        bpy.ops.dmap.plan_path(use_scene=True)
    # ends 1e-3 apart: a path, and the smooth one is no excursion
    start, end = (0.1, 0.0, 0.0), (0.101, 0.0, 0.0)
    assert bpy.ops.dmap.plan_path(start=start, end=end) == {'FINISHED'}
    cu = bpy.data.objects[obj.name + " DM Path"].data
    assert cu["dm_length"] < 1.25e-3, cu["dm_length"]


# 3 -------------------------------------------------------------------------------------------

def test_panel_animate_button_animates_the_morph_the_panel_shows():
    src = ico()
    tgt = cube(location=(3, 0, 0))
    activate(src)
    s = bpy.context.scene.dmap
    s.target, s.two_step, s.frame_start, s.frame_end = tgt, True, 1, 81
    assert press(draw_panel(), "dmap.morph_to_target") == {'FINISHED'}    # no Map before
    assert press(draw_panel(), "dmap.animate_morph") == {'FINISHED'}
    key = f"DM Morph:{tgt.name}"
    assert value_at(src, key, 41) == pytest.approx(1.0)
    assert value_at(src, key + " sphere", 21) == pytest.approx(1.0)
    # the target picker cleared: the last morph made is still what the button animates
    s.target = None
    assert press(draw_panel(), "dmap.animate_morph") == {'FINISHED'}
    assert value_at(src, key, 41) == pytest.approx(1.0)


# 4 -------------------------------------------------------------------------------------------

def test_export_atlas_in_edit_mode(tmp_path):
    obj = ico()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    bpy.ops.object.mode_set(mode='EDIT')
    path = tmp_path / "edit.svg"
    assert bpy.ops.dmap.export_atlas(filepath=str(path)) == {'FINISHED'}
    assert path.stat().st_size > 0 and obj.mode == 'EDIT'


# 5 -------------------------------------------------------------------------------------------

def test_in_place_morph_onto_a_mirrored_target_faces_outward():
    tgt = cube(location=(3, 0, 0))
    tgt.scale = (-1.5, 1, 1)
    src = ico()
    T, _ = H.loop_tris(src)
    assert signed_volume(api.MeshArrays(src).vertices, T) > 0
    assert bpy.ops.dmap.morph_to_target(target=tgt.name, space='WORLD') == {'FINISHED'}
    P = H.key_coords(src, f"DM Morph:{tgt.name}")
    assert signed_volume(P, T) > 0
    # it still lands on the target where it stands (a 3 x 2 x 2 box about (3, 0, 0))
    W = P + np.array(src.matrix_world.translation)
    np.testing.assert_allclose(np.abs(W - (3, 0, 0)).max(axis=0), (1.5, 1, 1), atol=1e-5)
    box = np.abs(W - (3, 0, 0)) / (1.5, 1, 1)
    np.testing.assert_allclose(box.max(axis=1), 1.0, atol=1e-5)
    assert abs(signed_volume(P, T) - 12.0) < 3.0
    # the exact morph too
    activate(src)
    assert bpy.ops.dmap.morph_exact(target=tgt.name, space='WORLD') == {'FINISHED'}
    new = bpy.data.objects[f"{src.name} to {tgt.name}"]
    Tn, _ = H.loop_tris(new)
    assert signed_volume(H.key_coords(new, f"DM Morph:{tgt.name}"), Tn) == pytest.approx(12.0, rel=1e-4)


# 6 -------------------------------------------------------------------------------------------

def test_re_keying_replaces_our_keyframes_and_keeps_the_users():
    src = ico()
    tgt = cube(location=(3, 0, 0))
    activate(src)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    mine = src.shape_key_add(name="Mine", from_mix=False)
    for f, v in ((1, 0.2), (50, 0.7)):
        mine.value = v
        mine.keyframe_insert("value", frame=f)
    assert bpy.ops.dmap.morph_to_target(target=tgt.name, two_step=True) == {'FINISHED'}
    assert bpy.ops.dmap.animate_morph(target=tgt.name, two_step=True, frame_start=1, frame_end=100) == {'FINISHED'}
    assert bpy.ops.dmap.animate_morph(target=tgt.name, frame_start=1, frame_end=100) == {'FINISHED'}
    key = f"DM Morph:{tgt.name}"
    for f in (10, 25, 75):
        assert value_at(src, key + " sphere", f) == 0.0
        assert value_at(src, "DM Sphere", f) == 0.0
    assert value_at(src, key, 50) == pytest.approx(1.0)
    assert value_at(src, "Mine", 1) == pytest.approx(0.2) and value_at(src, "Mine", 50) == pytest.approx(0.7)
    # and back to the sphere alone: the morph keys are no longer keyed
    assert bpy.ops.dmap.animate_morph(frame_start=1, frame_end=100) == {'FINISHED'}
    assert value_at(src, key, 50) == 0.0 and value_at(src, "DM Sphere", 50) == pytest.approx(1.0)


# 7 -------------------------------------------------------------------------------------------

def subdivided_after_map():
    obj = ico()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='SELECT')
    bpy.ops.mesh.subdivide()
    bpy.ops.object.mode_set(mode='OBJECT')
    return obj


def test_a_mesh_changed_since_map_is_refused_by_every_operator(tmp_path):
    tgt = cube(location=(3, 0, 0))
    obj = subdivided_after_map()
    before = H.mesh_state(obj)
    assert any("mesh changed since Map" in t for t in draw_panel().labels)
    for call in (lambda: bpy.ops.dmap.animate_morph(),
                 lambda: bpy.ops.dmap.export_atlas(filepath=str(tmp_path / "a.svg")),
                 lambda: bpy.ops.dmap.morph_to_target(target=tgt.name),
                 lambda: bpy.ops.dmap.plan_path(start=(0, 0, 0), end=(0.2, 0, 0))):
        with pytest.raises(RuntimeError, match=r"changed since Map \(42 -> 162 vertices\).*Map again"):
            call()
    assert H.mesh_state(obj) == before and not (tmp_path / "a.svg").exists()
    # a new Map fits the outputs to the mesh again
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert not any("changed" in t for t in draw_panel().labels)
    assert bpy.ops.dmap.animate_morph() == {'FINISHED'}
    # moving one vertex is a change too; renaming the object or the mesh is not
    obj.name, obj.data.name = "Renamed", "Renamed mesh"
    assert not any("changed" in t for t in draw_panel().labels)
    obj.data.vertices[5].co.z += 1e-3
    with pytest.raises(RuntimeError, match=r"changed since Map \(162 -> 162 vertices\)"):
        bpy.ops.dmap.animate_morph()


# 8 -------------------------------------------------------------------------------------------

def test_modifiers_not_applied_are_named(capfd):
    obj = cube(cuts=0)
    obj.modifiers.new("Smooth it", 'SUBSURF').levels = 2
    obj.modifiers.new("Bevel", 'BEVEL')
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "mapped the cage" in out and "2 modifiers not applied ('Smooth it', 'Bevel')" in out
    assert len(api.MeshArrays(obj).vertices) == 8
    # a half sphere closed by a Mirror modifier: the error says why it is open
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8)
    half = bpy.context.active_object
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='DESELECT')
    bpy.ops.object.mode_set(mode='OBJECT')
    co = np.empty(3 * len(half.data.vertices)); half.data.vertices.foreach_get("co", co)
    half.data.vertices.foreach_set("select", co.reshape(-1, 3)[:, 0] < -1e-6)
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.delete(type='VERT')
    bpy.ops.object.mode_set(mode='OBJECT')
    half.modifiers.new("Mirror", 'MIRROR')
    # it maps with its hole capped (core.map_parts), and the Info line says why it was open
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "1 hole capped" in out and "1 modifier not applied ('Mirror')" in out


# 9 -------------------------------------------------------------------------------------------

def test_rename_during_a_background_map_keeps_the_result():
    obj = ico(subdivisions=3)
    task = api.MapTask(obj, {})
    obj.name = "Renamed"
    task.job.wait(timeout=120)
    task.step()
    obj2, rep = task.finish()
    assert obj2 == obj and rep["surface"]["flipped"] == 0
    assert "DM Sphere" in obj.data.shape_keys.key_blocks
    # the modal operator's progress entry follows the object, not its name
    cls = bpy.types.DMAP_OT_map_domain
    cls2, op, ctx = H.modal_harness(cls, api.MapTask(obj, {}),
                                    ("_after_write", "_notes", "_error", "_cleanup", "_on_step", "_redraw", "_finish"),
                                    carry="NONE", carry_collection="")
    r = cls.modal(op, ctx, types.SimpleNamespace(type='TIMER'))
    obj.name = "Renamed again"
    activate(obj)
    if r == {'RUNNING_MODAL'}:
        assert not bpy.ops.dmap.map_domain.poll()      # already running for this object
    t0 = time.perf_counter()
    while r == {'RUNNING_MODAL'}:
        assert time.perf_counter() - t0 < 120
        time.sleep(0.05)
        r = cls.modal(op, ctx, types.SimpleNamespace(type='TIMER'))
    assert r == {'FINISHED'}, op.reports
    assert bpy.ops.dmap.map_domain.poll()
    # the exact morph in the background too
    tgt = ico(subdivisions=1, location=(3, 0, 0))
    task = api.ExactTask(obj, tgt)
    tgt.name = "Target renamed"
    task.job.wait(timeout=120)
    task.step()
    new, rep = task.finish()
    assert new.name == f"{obj.name} to {tgt.name}" and rep["triangles"] > 0


# 10 ------------------------------------------------------------------------------------------

def test_atlas_path_relative_to_the_blend_file(tmp_path, capfd):
    ico()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    s = bpy.context.scene.dmap
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")          # Blender 5 warns on an unsupported '//'
            s.atlas_path = "//atlas.svg"
            with pytest.raises(RuntimeError, match=r"not saved.*absolute path"):
                press(draw_panel(), "dmap.export_atlas")
            assert not (tmp_path / "atlas.svg").exists()
            sub = tmp_path / "shots"
            sub.mkdir()
            bpy.ops.wm.save_as_mainfile(filepath=str(sub / "scene.blend"))
            capfd.readouterr()
            assert press(draw_panel(), "dmap.export_atlas") == {'FINISHED'}
    finally:
        os.chdir(cwd)
    assert (sub / "atlas.svg").stat().st_size > 0
    assert f"Atlas written to {sub / 'atlas.svg'}" in capfd.readouterr().out


# 11 ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make", ["cube", "cylinder"])
def test_seams_are_exactly_the_atlas_breaks_on_quads_and_ngons(make):
    if make == "cube":
        bpy.ops.mesh.primitive_cube_add()
    else:
        bpy.ops.mesh.primitive_cylinder_add(vertices=12, end_fill_type='NGON')
    obj = bpy.context.active_object
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    sm = api.get_mapping(obj)[1]["surface"]
    vm = np.asarray(sm.vertex_map)
    poles = set(np.flatnonzero((vm == sm.south) | (vm == sm.north)).tolist())
    seams = {e.index for e in obj.data.edges if e.use_seam}
    assert seams and seams == H.uv_breaks(obj, poles)


# 12 ------------------------------------------------------------------------------------------

def test_several_selected_meshes_say_which_was_mapped(capfd):
    a, b, c = ico(location=(-3, 0, 0)), ico(), ico(location=(3, 0, 0))
    activate(b, a, c)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "2 other selected meshes were not mapped" in out
    assert "DM Sphere" in b.data.shape_keys.key_blocks and a.data.shape_keys is None


def test_an_empty_active_with_one_mesh_selected_maps_that_mesh():
    obj = ico()
    bpy.ops.object.empty_add()
    emp = bpy.context.active_object
    activate(emp, obj)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert "DM Sphere" in obj.data.shape_keys.key_blocks
    other = ico(location=(3, 0, 0))
    activate(emp, obj, other)
    with pytest.raises(RuntimeError, match=r"'Empty' is not a mesh.*2 selected meshes"):
        bpy.ops.dmap.map_domain()


def test_linked_duplicates_are_named_and_both_show_the_report(capfd):
    a = ico()
    b = bpy.data.objects.new("Twin", a.data)
    bpy.context.collection.objects.link(b)
    activate(a)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert f"mesh {a.data.name!r} is shared with 'Twin'" in capfd.readouterr().out
    assert api.report_of(b) == api.report_of(a) is not None
    activate(b)
    assert not any("changed" in t for t in draw_panel().labels)
    assert bpy.ops.dmap.animate_morph() == {'FINISHED'}


def test_the_atlas_an_exact_morph_carries_is_ours():
    src = ico()
    tgt = cube(location=(3, 0, 0))
    activate(src)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert bpy.ops.dmap.morph_exact(target=tgt.name) == {'FINISHED'}
    new = bpy.data.objects[f"{src.name} to {tgt.name}"]
    assert "DM Atlas" in new.data.uv_layers
    activate(new)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert [u.name for u in new.data.uv_layers].count("DM Atlas") == 1


@pytest.mark.parametrize("layer", ["uv", "attribute"])
def test_a_users_own_layer_with_our_name_is_refused(layer):
    obj = ico()
    me = obj.data
    if layer == "uv":
        uvl = me.uv_layers.new(name="DM Atlas")
        uvl.data.foreach_set("uv", np.full(2 * len(me.loops), 0.25, dtype=np.float32))
        name = "UV map 'DM Atlas'"
    else:
        att = me.attributes.new("dm_part", 'INT', 'FACE')
        att.data.foreach_set("value", np.full(len(me.polygons), 7, dtype=np.int32))
        name = "attribute 'dm_part'"
    before = H.mesh_state(obj)
    with pytest.raises(RuntimeError, match=f"{name} that Domain Mapper did not make.*rename"):
        bpy.ops.dmap.map_domain()
    assert H.mesh_state(obj) == before
    if layer == "attribute":
        a = np.empty(len(me.polygons), dtype=np.int32)
        me.attributes["dm_part"].data.foreach_get("value", a)
        assert (a == 7).all()
    # once renamed, Map writes its own and re-runs replace it
    (me.uv_layers["DM Atlas"] if layer == "uv" else me.attributes["dm_part"]).name = "mine"
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert bpy.ops.dmap.map_domain(cap_layers=2) == {'FINISHED'}
