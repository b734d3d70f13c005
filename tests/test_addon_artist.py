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


# 4 -------------------------------------------------------------------------------------------

def test_export_atlas_in_edit_mode(tmp_path):
    obj = ico()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    bpy.ops.object.mode_set(mode='EDIT')
    path = tmp_path / "edit.svg"
    assert bpy.ops.dmap.export_atlas(filepath=str(path)) == {'FINISHED'}
    assert path.stat().st_size > 0 and obj.mode == 'EDIT'


# 11 ------------------------------------------------------------------------------------------

def uv_breaks(obj, poles):
    """Edges whose two sides disagree in 'DM Atlas' at an end that is not a pole (at a pole the
    longitude is undefined and every face has its own), by a plain per-loop walk."""
    me = obj.data
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    sides = {}
    for p in me.polygons:
        ls = list(p.loop_indices)
        for i, l in enumerate(ls):
            nl = ls[(i + 1) % len(ls)]
            e = me.loops[l].edge_index
            a, b = me.loops[l].vertex_index, me.loops[nl].vertex_index
            sides.setdefault(e, []).append({a: uv[l], b: uv[nl]})
    out = set()
    for e, ss in sides.items():
        for v in me.edges[e].vertices:
            if v not in poles and any(np.abs(s[v] - ss[0][v]).max() > 1e-5 for s in ss[1:]):
                out.add(e)
    return out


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
    assert seams and seams == uv_breaks(obj, poles)


