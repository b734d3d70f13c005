"""The Blender add-on, headless (bpy module): operators on generated objects."""
import json
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import bpy  # noqa: E402  (a requirement: a missing bpy must fail, not skip)
import conftest_bpy as H  # noqa: E402
from conftest_bpy import clean  # noqa: E402,F401  (autouse: each test starts from an empty scene)

DM = H.load_addon()
api = DM.addon.api
core = DM.core


def ico(subdivisions=3, **kw):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=subdivisions, **kw)
    return bpy.context.active_object


def activate(obj):
    bpy.context.view_layer.objects.active = obj
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)


def core_map(obj, **opts):
    arrays = api.MeshArrays(obj)
    o = api.normalize_options(opts)
    sopts = api.core_surface_options(obj, o, arrays)
    return arrays, core.map_surface(arrays.vertices, arrays.triangles, **sopts)


def check_outputs(obj, sm, arrays, exact_uv):
    me = obj.data
    vm = sm.vertex_map
    keys = me.shape_keys.key_blocks
    assert keys[0].name == "Basis" and "DM Sphere" in keys
    S = H.key_coords(obj, "DM Sphere")
    np.testing.assert_allclose(S, sm.sphere[vm], atol=1e-5)
    T, L = H.loop_tris(obj)
    assert H.flipped_on_sphere(S, T, sm.center) == 0
    # the sphere key sits on the sphere
    np.testing.assert_allclose(np.linalg.norm(S - sm.center, axis=1), sm.radius, rtol=1e-5)
    uvl = me.uv_layers["DM Atlas"]
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    uvl.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    assert np.isfinite(uv).all()
    _, core_uv = api.corner_uvs(arrays, sm)
    if exact_uv:  # every loop belongs to one triangle: the loops carry the core's uv exactly
        assert uv[:, 0].min() >= -1e-6 and uv[:, 0].max() <= 1 + 1e-6
        assert uv[:, 1].min() >= -1e-6 and uv[:, 1].max() <= 1 + 1e-6
        np.testing.assert_allclose(uv[L], sm.uv[np.arange(len(T))[:, None],
                                               np.argmax(vm[T][:, :, None] == sm.triangles[:, None, :], axis=2)],
                                   atol=1e-6)
    else:  # polygons stay in one piece: within a whole period shift and pole averaging of the core
        assert uv.min() >= 0.0 and uv.max() <= 1.0
        d = uv[L] - core_uv
        assert (np.abs(d) < 1e-5).all(axis=2).mean() > 0.75
        assert api.report_of(obj)["uv_clamped_loops"] <= 0.05 * len(uv)
    # v follows phi
    vph = uv[L][:, :, 1]
    np.testing.assert_allclose(vph, sm.phi[vm[T]] / np.pi, atol=1e-5)
    part = np.empty(len(me.polygons), dtype=np.int32)
    me.attributes["dm_part"].data.foreach_get("value", part)
    assert set(np.unique(part)) <= {0, 1, 2, 3} and {0, 1, 3} <= set(np.unique(part))
    seams = np.zeros(len(me.edges), dtype=bool)
    me.edges.foreach_get("use_seam", seams)
    assert seams.sum() >= 1
    E = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", E)
    on_path = np.isin(vm[E.reshape(-1, 2)], sm.path).all(axis=1)
    if exact_uv:                     # triangles: the atlas breaks only along the path
        assert on_path[seams].all()
    poles = set(np.flatnonzero((vm == sm.south) | (vm == sm.north)).tolist())
    assert set(np.flatnonzero(seams).tolist()) == H.uv_breaks(obj, poles)
    rep = api.report_of(obj)
    assert rep["surface"]["flipped"] == sm.report["flipped"] == 0


def test_map_icosphere_matches_core():
    obj = ico()
    arrays, sm = core_map(obj)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    check_outputs(obj, sm, arrays, exact_uv=True)
    assert json.loads(obj["dm_options"])["cap_layers"] == 3


def test_map_uv_sphere_and_cube_with_quads():
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12)
    obj = bpy.context.active_object
    arrays, sm = core_map(obj, axis="Z")
    assert bpy.ops.dmap.map_domain(axis="Z") == {'FINISHED'}
    check_outputs(obj, sm, arrays, exact_uv=False)
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.active_object
    bpy.ops.object.modifier_add(type='SUBSURF')   # modifiers are not applied
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.subdivide(number_cuts=3)
    bpy.ops.object.mode_set(mode='OBJECT')
    arrays, sm = core_map(cube)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    check_outputs(cube, sm, arrays, exact_uv=False)
    assert len(cube.data.vertices) == len(arrays.vertices)


def test_creature_atlas_on_the_hierarchical_route_is_written_fold_free_with_its_seam():
    """A creature whose paper chart is crushed: its atlas comes from the sphere itself and must
    reach Blender fold-free, with the seam marked on exactly the path's edges."""
    from pathlib import Path
    with np.load(Path(__file__).parent / "data" / "creatures" / "quadruped_small.npz") as z:
        V, F = z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)
    me = bpy.data.meshes.new("quadruped")
    me.from_pydata(V.tolist(), [], F.tolist())
    obj = bpy.data.objects.new("quadruped", me)
    bpy.context.collection.objects.link(obj)
    arrays, sm = core_map(obj)
    assert sm.report["path"] == "hierarchical"
    assert sm.report["uv_flipped"] == 0, sm.report["atlas"]
    api.write_map_outputs(obj, arrays, {"surface": sm})
    T, L = H.loop_tris(obj)
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
    t = uv.reshape(-1, 2).astype(np.float64)[L]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # faces wound against the surface (this mesh has some; the core re-orients them) carry a
    # mirrored UV triangle in their own loop order: compare in the core's (outward) order
    j = np.argmax(sm.vertex_map[T][:, :, None] == sm.triangles[:, None, :], axis=2)
    same = (j[:, 1] - j[:, 0]) % 3 == 1
    assert sm.report["reoriented_triangles"] == int((~same).sum())
    area = np.where(same, area, -area)
    assert (area > 0).all(), f"{int((area <= 0).sum())} flipped atlas triangles in Blender"
    assert t.min() >= 0 and t.max() <= 1
    seams = np.zeros(len(me.edges), dtype=bool)
    me.edges.foreach_get("use_seam", seams)
    E = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", E)
    E = np.sort(E.reshape(-1, 2), axis=1)
    path = np.asarray(sm.path)
    pe = {tuple(sorted(p)) for p in zip(path[:-1].tolist(), path[1:].tolist())}
    assert {tuple(e) for e in E[seams].tolist()} == pe and seams.sum() == len(path) - 1


def test_rerun_replaces_only_own_outputs():
    obj = ico(subdivisions=2)
    me = obj.data
    obj.shape_key_add(name="Basis")
    mine = obj.shape_key_add(name="Mine")
    co = H.key_coords(obj, "Mine") * 1.3
    mine.data.foreach_set("co", co.astype(np.float32).ravel())
    user_uv = me.uv_layers.new(name="UserUV")
    uvd = np.random.default_rng(0).random(2 * len(me.loops)).astype(np.float32)
    user_uv.data.foreach_set("uv", uvd)
    att = me.attributes.new("user_attr", 'FLOAT', 'POINT')
    att.data.foreach_set("value", np.arange(len(me.vertices), dtype=np.float32))
    me.edges[0].use_seam = True
    before = H.mesh_state(obj)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert bpy.ops.dmap.map_domain(axis="X", cap_layers=2, relax=False) == {'FINISHED'}
    after = H.mesh_state(obj)
    assert after["keys"]["Mine"] == before["keys"]["Mine"]
    assert after["keys"]["Basis"] == before["keys"]["Basis"]
    assert after["uvs"]["UserUV"] == before["uvs"]["UserUV"]
    assert after["uvs"]["UVMap"] == before["uvs"]["UVMap"]
    assert after["co"] == before["co"]
    assert [k.name for k in me.shape_keys.key_blocks] == ["Basis", "Mine", "DM Sphere"]
    assert [u.name for u in me.uv_layers] == ["UVMap", "UserUV", "DM Atlas"]
    assert me.uv_layers.active.name == "UVMap"
    a = np.empty(len(me.vertices), dtype=np.float32)
    me.attributes["user_attr"].data.foreach_get("value", a)
    assert (a == np.arange(len(me.vertices))).all()
    assert me.edges[0].use_seam
    # the second run's seams only: those of the first run were removed
    arrays, sm = core_map(obj, axis="X", cap_layers=2, relax=False)
    seams = np.zeros(len(me.edges), dtype=bool)
    me.edges.foreach_get("use_seam", seams)
    expect = api.path_edge_mask(arrays, sm)
    expect[0] = True
    assert (seams == expect).all()
    assert sum(1 for a in me.attributes if a.name == "dm_part") == 1


def _refused(**kw):
    with pytest.raises(RuntimeError) as e:
        bpy.ops.dmap.map_domain(**kw)
    return str(e.value)


def test_torus_refused_and_unchanged():
    bpy.ops.mesh.primitive_torus_add()
    obj = bpy.context.active_object
    obj.shape_key_add(name="Basis")
    obj.shape_key_add(name="Mine")
    obj.data.uv_layers.new(name="Second")
    n_obj = len(bpy.data.objects)
    before = H.mesh_state(obj)
    msg = _refused()
    assert "genus 1" in msg
    assert H.mesh_state(obj) == before
    assert len(bpy.data.objects) == n_obj
    assert "dm_report" not in obj
    # an open mesh maps (its hole capped, core.map_parts); a handle stays refused
    bpy.ops.mesh.primitive_grid_add()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    # a non-mesh object: poll fails
    bpy.ops.object.empty_add()
    assert not bpy.ops.dmap.map_domain.poll()
    # poles from a selection of the wrong size
    obj = ico(subdivisions=1)
    before = H.mesh_state(obj)
    assert "exactly 2" in _refused(pole_source="SELECTED")
    assert H.mesh_state(obj) == before


def test_poles_from_edit_mode_selection_and_group():
    obj = ico(subdivisions=2)
    me = obj.data
    sel = np.zeros(len(me.vertices), dtype=bool)
    a, b = 5, 40
    sel[[a, b]] = True
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='DESELECT')
    bpy.ops.object.mode_set(mode='OBJECT')
    me.vertices.foreach_set("select", sel)
    bpy.ops.object.mode_set(mode='EDIT')
    assert bpy.ops.dmap.map_domain(pole_source="SELECTED") == {'FINISHED'}
    assert obj.mode == 'EDIT'
    bpy.ops.object.mode_set(mode='OBJECT')
    assert "DM Sphere" in me.shape_keys.key_blocks and "DM Atlas" in me.uv_layers
    _, res = api.get_mapping(obj)
    sm = res["surface"]
    assert {sm.south, sm.north} == {a, b}
    vg = obj.vertex_groups.new(name="Poles")
    vg.add([7, 30], 1.0, 'REPLACE')
    assert bpy.ops.dmap.map_domain(pole_source="GROUP", pole_group="Poles") == {'FINISHED'}
    _, res = api.get_mapping(obj)
    assert {res["surface"].south, res["surface"].north} == {7, 30}


def test_animate_morph_keys_sphere():
    obj = ico(subdivisions=2)
    assert not bpy.ops.dmap.animate_morph.poll()
    bpy.ops.dmap.map_domain()
    assert bpy.ops.dmap.animate_morph(frame_start=1, frame_end=41) == {'FINISHED'}
    assert bpy.ops.dmap.animate_morph(frame_start=1, frame_end=41) == {'FINISHED'}  # re-run replaces
    kb = obj.data.shape_keys.key_blocks["DM Sphere"]
    sc = bpy.context.scene
    vals = []
    for f in (1, 21, 41):
        sc.frame_set(f)
        vals.append(kb.value)
    np.testing.assert_allclose(vals, [0, 1, 0], atol=1e-6)


def test_morph_to_target_two_step_and_landmarks():
    bpy.ops.mesh.primitive_cube_add(location=(3, 0, 0))
    cube = bpy.context.active_object
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.subdivide(number_cuts=2)
    bpy.ops.object.mode_set(mode='OBJECT')
    src = ico(subdivisions=2)
    assert bpy.ops.dmap.morph_to_target(target=cube.name, two_step=True) == {'FINISHED'}
    names = [k.name for k in src.data.shape_keys.key_blocks]
    assert f"DM Morph:{cube.name}" in names and f"DM Morph:{cube.name} sphere" in names
    P = H.key_coords(src, f"DM Morph:{cube.name}")
    assert P.shape == (len(src.data.vertices), 3)
    _, ra = api.get_mapping(src)
    _, rb = api.get_mapping(cube)
    A, B = ra["surface"], rb["surface"]
    mr = core.morph.morph(A, B, report=False)
    np.testing.assert_array_equal(mr.points, core.morph_targets(A, B))
    # the key is B as B is modelled: the cube's object-space points, not turned by the alignment
    np.testing.assert_allclose(P, mr.points[A.vertex_map], atol=1e-5)
    np.testing.assert_allclose(np.abs(P).max(axis=1), 1.0, atol=1e-5)   # on the cube |x|max == 1
    # the intermediate key is A's own sphere (its 'DM Sphere' key)
    np.testing.assert_allclose(H.key_coords(src, f"DM Morph:{cube.name} sphere"),
                               A.sphere[A.vertex_map], atol=1e-6)
    assert bpy.ops.dmap.animate_morph(target=cube.name, two_step=True, frame_start=1, frame_end=81) == {'FINISHED'}
    bpy.context.scene.frame_set(41)
    assert src.data.shape_keys.key_blocks[f"DM Morph:{cube.name}"].value == pytest.approx(1.0)
    # landmarks: pairs from 'DM Landmark' groups, paired by order
    g1 = src.vertex_groups.new(name="DM Landmark"); g1.add([0, 3, 9], 1.0, 'REPLACE')
    g2 = cube.vertex_groups.new(name="DM Landmark"); g2.add([1, 4, 6], 1.0, 'REPLACE')
    assert api.landmark_pairs(src, cube) == [(0, 1), (3, 4), (9, 6)]
    assert bpy.ops.dmap.morph_to_target(target=cube.name) == {'FINISHED'}
    with pytest.raises(RuntimeError, match="not found"):
        bpy.ops.dmap.morph_to_target(target="nope")


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", _unit(a), _unit(b)), -1, 1)))


def test_two_step_morph_star_to_maze_ends_on_the_maze_as_modelled():
    """The two-step morph's 'sphere' key is the star's own sphere (not the rotated source image
    on the target's sphere, which swung through itself), and its last key is the target as
    modelled (object space) or where it stands ('In Place'), never turned by the alignment."""
    from demo_scenes import blend_demo, domains
    a = blend_demo.object_from_arrays("star", *domains.star(3))
    b = blend_demo.object_from_arrays("maze", *domains.maze(), location=(3.0, 0.0, 0.0))
    b.rotation_euler = (0.3, 0.0, 0.7)
    activate(a)
    assert bpy.ops.dmap.morph_to_target(target=b.name, two_step=True) == {'FINISHED'}
    _, ra = api.get_mapping(a)
    sb, rb = api.get_mapping(b)
    A, B = ra["surface"], rb["surface"]
    cA = np.asarray(A.center)
    own = np.asarray(A.sphere)[A.vertex_map]        # what Map writes as 'DM Sphere'
    mid = H.key_coords(a, f"DM Morph:{b.name} sphere")
    fin = H.key_coords(a, f"DM Morph:{b.name}")
    assert mid.shape == fin.shape == (len(a.data.vertices), 3)
    # intermediate = the star's own sphere: same centre, radius and directions
    cos = np.einsum("ij,ij->i", _unit(mid - cA), _unit(own - cA))
    assert cos.mean() > 0.99, cos.mean()
    np.testing.assert_allclose(np.linalg.norm(mid - cA, axis=1), A.radius, rtol=1e-4)
    # A -> sphere is a puff-up, not a turn through the object
    assert _deg(H.key_coords(a, "Basis") - cA, mid - cA).mean() < 30.0
    # the last key lies on the maze's own object-space surface, unrotated
    diag = float(np.linalg.norm(sb.vertices.max(0) - sb.vertices.min(0)))
    d = core.morph.point_mesh_distance(fin, sb.vertices, sb.triangles)
    assert d.max() < 1e-5 * diag, d.max() / diag
    # (the old key, turned by the alignment, is far off it: the test can tell them apart)
    mr = core.morph.morph(A, B, report=False)
    old = core.morph.to_source_frame(mr.points, mr.rotation, A, B)
    assert core.morph.point_mesh_distance(old, sb.vertices, sb.triangles).max() > 0.05 * diag
    # 'In Place': the key lands on the maze where it stands; the sphere key stays the star's own
    assert bpy.ops.dmap.morph_to_target(target=b.name, two_step=True, space='WORLD') == {'FINISHED'}
    fin_w = H.key_coords(a, f"DM Morph:{b.name}")
    np.testing.assert_allclose(H.key_coords(a, f"DM Morph:{b.name} sphere"), own, atol=1e-6)
    Mw = np.array(a.matrix_world)
    Mb = np.array(b.matrix_world)
    W = fin_w @ Mw[:3, :3].T + Mw[:3, 3]
    Vbw = sb.vertices @ Mb[:3, :3].T + Mb[:3, 3]
    d = core.morph.point_mesh_distance(W, Vbw, sb.triangles)
    assert d.max() < 1e-5 * diag, d.max() / diag


def test_export_atlas_svg_png(tmp_path):
    obj = ico(subdivisions=2)
    assert not bpy.ops.dmap.export_atlas.poll()
    bpy.ops.dmap.map_domain()
    svg = tmp_path / "atlas.svg"
    png = tmp_path / "atlas.png"
    assert bpy.ops.dmap.export_atlas(filepath=str(svg)) == {'FINISHED'}
    assert bpy.ops.dmap.export_atlas(filepath=str(png), size=256) == {'FINISHED'}
    root = ET.parse(svg).getroot()
    paths = [e for e in root.iter() if e.tag.endswith("path")]
    parts = {p.get("data-part") for p in paths}
    assert {"south cap", "north cap", "shell"} <= parts
    n_seg = sum(p.get("d").count("M") for p in paths)
    assert n_seg == 3 * len(obj.data.loop_triangles)
    im = bpy.data.images.load(str(png))
    assert tuple(im.size) == (256, 128)
    px = np.empty(256 * 128 * 4, dtype=np.float32)
    im.pixels.foreach_get(px)
    assert (px.reshape(-1, 4)[:, :3].sum(axis=1) < 2.9).mean() > 0.01   # lines were drawn
    with pytest.raises(RuntimeError):
        bpy.ops.dmap.export_atlas(filepath=str(tmp_path / "atlas.jpg"))


def test_panel_and_report_hints():
    assert hasattr(bpy.types, "DMAP_PT_panel")
    panel = DM.addon.panel
    assert panel.DMAP_PT_panel.bl_category == "Domain Map"
    assert panel.DMAP_PT_panel.poll(bpy.context)
    rows = panel._report_rows({"surface": {"flipped": 2, "coverage": 1.0}, "seconds": 1.0})
    assert any(h for lab, v, h in rows if lab == "flipped")
    rows = panel._report_rows({"surface": {"flipped": 0, "coverage": 1.0}, "seconds": 1.0})
    assert not any(h for _, _, h in rows)
    # area distortion is flagged only past the target the automatic relaxation budget aims at
    hint = lambda p95: dict((lab, h) for lab, _, h in panel._report_rows(
        {"surface": {"area_distortion_p95": p95}, "seconds": 1.0}))["area distortion p95"]
    assert hint(1.3) is None and "Relax Time" in hint(1.6)
    s = bpy.context.scene.dmap
    assert s.cap_layers == 3 and s.axis == "AUTO" and s.relax and s.relax_time == 0.0
    for op in ("map_domain", "plan_path", "animate_morph", "morph_to_target", "export_atlas"):
        cls = getattr(bpy.types, "DMAP_OT_" + op)
        assert cls.bl_options == {'REGISTER', 'UNDO'} and cls.__doc__
        assert not getattr(bpy.ops.dmap, op).poll()   # nothing selected in the empty scene


def test_relax_time_reaches_the_core_and_zero_means_automatic():
    obj = ico(subdivisions=2)
    arrays = None      # automatic poles: the options need no mesh arrays
    auto = DM.addon.api.core_surface_options(obj, {"relax_time": 0.0}, arrays)
    assert auto["relax_time"] is None
    given = DM.addon.api.core_surface_options(obj, {"relax_time": 2.5}, arrays)
    assert given["relax_time"] == 2.5
    assert bpy.ops.dmap.map_domain(cap_layers=2, relax_time=2.5) == {'FINISHED'}
    assert obj.data.shape_keys.key_blocks.get("DM Sphere") is not None
    assert json.loads(obj["dm_options"])["relax_time"] == 2.5


def test_mapping_survives_save_and_reload(tmp_path):
    obj = ico(subdivisions=2)
    bpy.ops.dmap.map_domain(cap_layers=2)
    key, name = obj["dm_cache_key"], obj.name
    f = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(f))
    DM.addon.cache.clear()
    bpy.ops.wm.open_mainfile(filepath=str(f))
    obj = bpy.data.objects[name]
    arrays, res = api.get_mapping(obj)
    assert os.path.exists(os.path.join(api.cache_dir(), key + ".npz"))
    assert res["surface"].report["layers"] is not None
    # cache file missing: recomputed transparently with the stored options
    DM.addon.cache.clear()
    os.remove(os.path.join(api.cache_dir(), key + ".npz"))
    arrays, res2 = api.get_mapping(obj)
    np.testing.assert_allclose(res2["surface"].sphere, res["surface"].sphere, atol=1e-9)
    assert os.path.exists(os.path.join(api.cache_dir(), key + ".npz"))


def test_plan_path_and_carry():
    obj = ico(subdivisions=3)
    bpy.ops.mesh.primitive_cube_add(size=0.3, location=(0.2, 0.0, 0.1))
    child = bpy.context.active_object
    child.parent = obj
    activate(obj)
    assert bpy.ops.dmap.map_domain(interior=True, carry="CHILDREN") == {'FINISHED'}
    # carried object: its own sphere key, inside the sphere image
    C = H.key_coords(child, "DM Sphere")
    _, res = api.get_mapping(obj, need_domain=True)
    sm = res["surface"]
    assert (np.linalg.norm(C + np.array(child.matrix_world.translation) - sm.center, axis=1) < sm.radius).all()
    activate(obj)
    assert bpy.ops.dmap.animate_morph(frame_start=1, frame_end=21) == {'FINISHED'}
    bpy.context.scene.frame_set(11)
    assert child.data.shape_keys.key_blocks["DM Sphere"].value == pytest.approx(1.0)
    bpy.context.scene.frame_set(1)
    start, end = (-0.6, 0.0, 0.0), (0.5, 0.3, 0.2)
    assert bpy.ops.dmap.plan_path(start=start, end=end, samples=50) == {'FINISHED'}
    assert bpy.ops.dmap.plan_path(start=start, end=end, samples=50) == {'FINISHED'}
    paths = [o for o in bpy.data.objects if o.name.startswith(obj.name + " DM Path")]
    assert len(paths) == 1
    cob = paths[0]
    assert cob.parent == obj and cob.type == 'CURVE'
    pts = np.array([p.co[:3] for p in cob.data.splines[0].points])
    ref = res["domain"].plan_path(np.array(start), np.array(end), samples=50)
    np.testing.assert_allclose(pts, ref.points, atol=1e-5)
    clr = np.array(cob.data["dm_clearance"])
    assert clr.shape == (50,) and (clr[1:-1] > 0).all()
    np.testing.assert_allclose(clr, ref.clearance, atol=1e-9)
    assert cob.data["dm_length"] == pytest.approx(ref.length)
    # the smooth path (default) is a cubic NURBS through equal arc-length points; its curvature
    # and the raw path's are both stored, the smooth one lower
    assert ref.smooth and cob.data["dm_smooth"]
    sp = cob.data.splines[0]
    assert sp.type == 'NURBS' and sp.order_u == 4 and sp.use_endpoint_u
    assert max(cob.data["dm_curvature"]) < max(cob.data["dm_raw_curvature"])
    # the raw path on request: a poly line through the raw points
    assert bpy.ops.dmap.plan_path(start=start, end=end, samples=50, smooth=False) == {'FINISHED'}
    raw = bpy.data.objects[obj.name + " DM Path"].data
    assert raw.splines[0].type == 'POLY' and not raw["dm_smooth"]
    np.testing.assert_allclose(np.array([p.co[:3] for p in raw.splines[0].points]), ref.raw_points, atol=1e-5)
    assert bpy.ops.dmap.plan_path(start=start, end=end, samples=50) == {'FINISHED'}
    # from the panel picks (Empties, world space)
    bpy.ops.object.empty_add(location=start)
    e1 = bpy.context.active_object
    bpy.ops.object.empty_add(location=end)
    e2 = bpy.context.active_object
    s = bpy.context.scene.dmap
    s.start_object, s.end_object = e1, e2
    activate(obj)
    assert bpy.ops.dmap.plan_path(use_scene=True, samples=50) == {'FINISHED'}
    pts2 = np.array([p.co[:3] for p in bpy.data.objects[obj.name + " DM Path"].data.splines[0].points])
    np.testing.assert_allclose(pts2, pts, atol=1e-5)
    # outside the domain: error, nothing created or changed
    with pytest.raises(RuntimeError, match="outside"):
        bpy.ops.dmap.plan_path(start=(5, 5, 5), end=end)


def test_blend_demo_writes_scene(tmp_path):
    from demo_scenes import blend_demo
    obj = ico(subdivisions=3)
    me = obj.data
    V = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", V)
    T, _ = H.loop_tris(obj)
    info = blend_demo.write_blend("ball", V.reshape(-1, 3), T, str(tmp_path), frame_end=60)
    assert os.path.exists(info["blend"]) and isinstance(info["path"], dict), info
    bpy.ops.wm.open_mainfile(filepath=info["blend"])
    dom = bpy.data.objects["ball"]
    cob = bpy.data.objects["ball DM Path"]
    fol = bpy.data.objects["ball DM Path Follower"]
    assert cob.parent == dom and fol.constraints[0].type == 'FOLLOW_PATH'
    sc = bpy.context.scene
    pts = np.array([p.co[:3] for p in cob.data.splines[0].points])
    for f, end in ((1, 0), (60, -1)):
        sc.frame_set(f)
        np.testing.assert_allclose(np.array(fol.matrix_world.translation), pts[end], atol=2e-2)
    sc.frame_set(30)
    assert dom.data.shape_keys.key_blocks["DM Sphere"].value == pytest.approx(1.0, abs=0.01)
    assert all(os.path.getsize(f) > 0 for f in info["atlas"])


class _Stub:
    """Accepts every UILayout call (headless bpy cannot draw panels)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        def f(*a, **k):
            self.calls.append((name, a, k))
            return _Stub()
        return f

    def __setattr__(self, k, v):
        object.__setattr__(self, k, v)


def test_panel_draw_runs():
    obj = ico(subdivisions=2)
    bpy.ops.dmap.map_domain()
    panel = DM.addon.panel.DMAP_PT_panel
    s = bpy.context.scene.dmap
    for interior in (False, True):
        s.interior = interior
        fake = _Stub()
        object.__setattr__(fake, "layout", _Stub())
        panel.draw(fake, bpy.context)
        ops = [c[1][0] for c in fake.layout.calls if c[0] == "operator"]
        assert "dmap.map_domain" in ops
    rep = api.report_of(obj)
    rows = DM.addon.panel._report_rows(rep)
    assert any(lab == "flipped" for lab, _, _ in rows)


def test_without_a_tet_mesher_interior_is_refused_clearly(monkeypatch):
    monkeypatch.setattr(DM.addon.worker, "has_tet_mesher", lambda: False)
    obj = ico(subdivisions=2)
    before = H.mesh_state(obj)
    msg = _refused(interior=True)
    assert "tet mesher" in msg and "not available" in msg
    assert H.mesh_state(obj) == before
    assert not bpy.ops.dmap.plan_path.poll()
    assert bpy.ops.dmap.map_domain(interior=False) == {'FINISHED'}   # the surface still maps


def test_morph_to_bad_target_reports_and_changes_nothing():
    bpy.ops.mesh.primitive_torus_add(location=(3, 0, 0))
    tor = bpy.context.active_object
    src = ico(subdivisions=2)
    before = H.mesh_state(src)
    with pytest.raises(RuntimeError, match="target 'Torus'.*genus 1"):
        bpy.ops.dmap.morph_to_target(target=tor.name)
    assert H.mesh_state(src) == before


def test_split_vertices_transformed_object_and_invoke_headless():
    obj = ico(subdivisions=2)
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='SELECT')
    bpy.ops.mesh.edge_split(type='EDGE')     # every face separate: the core welds them back
    bpy.ops.object.mode_set(mode='OBJECT')
    obj.location, obj.rotation_euler, obj.scale = (1, 2, 3), (0.3, 0.2, 0.1), (2, 1, 1)
    arrays, sm = core_map(obj)
    assert len(sm.vertices) < len(obj.data.vertices) and sm.report["welded_vertices"] > 0
    # INVOKE without a window falls back to the synchronous execute()
    assert bpy.ops.dmap.map_domain('INVOKE_DEFAULT') == {'FINISHED'}
    S = H.key_coords(obj, "DM Sphere")
    np.testing.assert_allclose(S, sm.sphere[sm.vertex_map], atol=1e-5)   # object space
    T, _ = H.loop_tris(obj)
    assert H.flipped_on_sphere(S, T, sm.center) == 0


def test_selected_poles_on_split_vertices_are_the_selected_points():
    # Edge Split leaves 240 vertices for 42 points: the selection's indices are Blender's, the
    # core welds. They were taken as welded indices: refused as out of range, or other points
    obj = ico(subdivisions=2)
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='SELECT')
    bpy.ops.mesh.edge_split(type='EDGE')
    bpy.ops.object.mode_set(mode='OBJECT')
    me = obj.data
    co = np.empty(3 * len(me.vertices)); me.vertices.foreach_get("co", co); co = co.reshape(-1, 3)
    # the last of the split copies at the lowest and at the rightmost point
    a = int(np.flatnonzero(co[:, 2] == co[:, 2].min())[-1])
    b = int(np.flatnonzero(co[:, 0] == co[:, 0].max())[-1])
    assert max(a, b) >= len(np.unique(co, axis=0))      # past the welded mesh's indices
    sel = np.zeros(len(me.vertices), dtype=bool); sel[[a, b]] = True
    me.vertices.foreach_set("select", sel)
    assert bpy.ops.dmap.map_domain(pole_source="SELECTED") == {'FINISHED'}
    sm = api.get_mapping(obj)[1]["surface"]
    assert {sm.south, sm.north} == {int(sm.vertex_map[a]), int(sm.vertex_map[b])}
    np.testing.assert_allclose(sorted(map(tuple, sm.vertices[[sm.south, sm.north]])),
                               sorted(map(tuple, co[[a, b]])), atol=1e-6)


def test_reference_key_named_like_ours_is_refused():
    obj = ico(subdivisions=1)
    obj.shape_key_add(name="DM Sphere")
    before = H.mesh_state(obj)
    assert "rename" in _refused()
    assert H.mesh_state(obj) == before


def test_interior_time_budget_is_an_error_and_leaves_the_object():
    # a budget that runs out is an ERROR (not a warning) and writes nothing
    import glob
    obj = ico(subdivisions=3)
    before = H.mesh_state(obj)
    for f in glob.glob(os.path.join(DM.addon.cache.cache_dir(), "tets-*.npz")):
        os.remove(f)
    core.tetrahedra._MEMO.clear()
    with pytest.raises(RuntimeError, match="time budget of 1 s ran out"):
        # Tet Size 0.01: about a million tets, far more than a second of tet meshing
        bpy.ops.dmap.map_domain(interior=True, time_budget=1.0, tet_edge_length=0.01)
    assert H.mesh_state(obj) == before


def test_invalid_interior_is_an_error(monkeypatch):
    # an interior map that ends with inverted tets (valid False) must not be written
    obj = ico(subdivisions=3)
    real = core.map_domain

    def broken(*a, **k):
        dm = real(*a, **k)
        dm.report["valid"] = False
        dm.report["inverted_final"] = 3
        return dm
    monkeypatch.setattr(core, "map_domain", broken)
    before = H.mesh_state(obj)
    with pytest.raises(RuntimeError, match="Interior map is not valid: 3 of"):
        bpy.ops.dmap.map_domain(interior=True, tet_edge_length=0.2)
    assert H.mesh_state(obj) == before
