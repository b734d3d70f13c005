"""The add-on on everyday meshes: Map on Suzanne (three parts, four holes) in one click, open
meshes through Interior and Morph, and clear messages where several parts cannot go."""
import os
import sys
import textwrap

import numpy as np
import pytest

import bpy  # noqa: E402  (a requirement: a missing bpy must fail, not skip)
import conftest_bpy as H  # noqa: E402
from conftest_bpy import clean  # noqa: E402,F401  (autouse: each test starts from an empty scene)

DM = H.load_addon()
api = DM.addon.api
core = DM.core


def suzanne():
    bpy.ops.mesh.primitive_monkey_add()
    return bpy.context.active_object


def from_arrays(name, V, T):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(V).tolist(), [], np.asarray(T).tolist())
    obj = bpy.data.objects.new(name, me)
    bpy.context.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def bowl():
    """An ico-sphere with its top cut off: one open part, one hole."""
    from demo_scenes import domains
    V, T = domains.icosphere(3)
    T = T[(V[T][:, :, 2] < 0.5).all(axis=1)]
    used, T = np.unique(T, return_inverse=True)
    return V[used], T.reshape(-1, 3)


def loose_parts(T, n):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]]])
    _, lab = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                  directed=False)
    return lab[T[:, 0]]


def assert_each_part_on_a_sphere_fold_free(obj, basis):
    """'DM Sphere': the triangles of every loose part on one sphere round that part's area
    centroid, facing out, none degenerate, no two overlapping."""
    S = H.key_coords(obj, "DM Sphere")
    T, _ = H.loop_tris(obj)
    lab = loose_parts(T, len(S))
    D = _directions()
    for k in np.unique(lab):
        Tk = T[lab == k]
        a, b, c = (basis[Tk[:, j]] for j in range(3))
        w = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        cen = ((a + b + c) / 3 * w[:, None]).sum(0) / w.sum()
        r = np.linalg.norm(S[np.unique(Tk)] - cen, axis=1)
        assert r.std() < 1e-5 * r.mean(), f"part {k} is not on one sphere"
        assert H.flipped_on_sphere(S, Tk, cen) == 0
        U = (S - cen) / np.linalg.norm(S - cen, axis=1, keepdims=True)
        nrm = np.cross(U[Tk[:, 1]] - U[Tk[:, 0]], U[Tk[:, 2]] - U[Tk[:, 0]])
        assert (np.linalg.norm(nrm, axis=1) > 1e-9).all()
        inside = np.ones((len(D), len(Tk)), dtype=bool)
        for p, q in ((0, 1), (1, 2), (2, 0)):
            inside &= D @ np.cross(U[Tk[:, p]], U[Tk[:, q]]).T > 0
        assert inside.sum(axis=1).max() == 1, f"part {k}: triangles overlap on its sphere"
    return lab


def _directions(k=4000):
    i = np.arange(k) + 0.5
    z = 1 - 2 * i / k
    a = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.sqrt(1 - z * z) * np.cos(a), np.sqrt(1 - z * z) * np.sin(a), z], 1)


def rim_edges(obj):
    me = obj.data
    E = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", E)
    E = np.sort(E.reshape(-1, 2), axis=1)
    count = {}
    for p in me.polygons:
        vs = list(p.vertices)
        for a, b in zip(vs, vs[1:] + vs[:1]):
            key = (min(a, b), max(a, b))
            count[key] = count.get(key, 0) + 1
    return np.array([count[tuple(e)] == 1 for e in E])


def test_map_suzanne_in_one_click():
    obj = suzanne()
    basis = H.key_coords(obj, "Basis") if obj.data.shape_keys else None
    co = np.array([v.co for v in obj.data.vertices], dtype=np.float64)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert np.array_equal(H.key_coords(obj, "Basis"), co.astype(np.float32)) and basis is None
    assert np.array_equal(np.array([v.co for v in obj.data.vertices], dtype=np.float32), co.astype(np.float32))
    lab = assert_each_part_on_a_sphere_fold_free(obj, co)
    assert len(np.unique(lab)) == 3
    me = obj.data
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
    assert np.isfinite(uv).all() and uv.min() >= 0 and uv.max() <= 1
    part = np.empty(len(me.polygons), dtype=np.int32)
    me.attributes["dm_part"].data.foreach_get("value", part)
    assert set(np.unique(part)) <= {0, 1, 2, 3}
    seams = np.zeros(len(me.edges), dtype=bool)
    me.edges.foreach_get("use_seam", seams)
    rims = rim_edges(obj)
    assert rims.sum() == 42 and seams[rims].all() and seams.sum() > rims.sum()
    rep = api.report_of(obj)["surface"]
    assert rep["parts"] == 3 and rep["holes_closed"] == 4 and rep["flipped"] == 0


def test_map_suzanne_reports_parts_and_holes(capfd):
    suzanne()
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "3 parts, each on its own sphere, 4 holes capped, 0 flipped triangles" in out, out


def test_interior_and_morph_with_several_parts_say_why_and_change_nothing():
    obj = suzanne()
    before = H.mesh_state(obj)
    with pytest.raises(RuntimeError, match="Interior mapping needs one solid; this mesh has 3 separate parts"):
        bpy.ops.dmap.map_domain(interior=True)
    assert H.mesh_state(obj) == before
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, location=(3, 0, 0))
    target = bpy.context.active_object
    with pytest.raises(api.MapError, match=r"'Suzanne' has 3 separate parts"):
        api.morph_to_target(obj, target)
    with pytest.raises(api.MapError, match=r"'Suzanne' has 3 separate parts"):
        api.morph_exact(obj, target)
    with pytest.raises(api.MapError, match=r"target 'Suzanne' has 3 separate parts|'Suzanne' has 3"):
        api.morph_to_target(target, obj)


def test_open_part_maps_and_morphs():
    obj = from_arrays("bowl", *bowl())
    co = np.array([v.co for v in obj.data.vertices], dtype=np.float64)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    assert_each_part_on_a_sphere_fold_free(obj, co)
    assert api.report_of(obj)["surface"]["holes_closed"] == 1
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, location=(3, 0, 0))
    target = bpy.context.active_object
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.dmap.morph_to_target(target=target.name) == {'FINISHED'}
    K = H.key_coords(obj, "DM Morph:" + target.name)
    # every vertex of the bowl on the ico-sphere's surface (radius 1 there, chords inside)
    r = np.linalg.norm(K, axis=1)
    assert np.isfinite(K).all() and r.max() <= 1 + 1e-5 and r.min() > 0.95
    # the other way: the sphere onto the open bowl (its hole: onto the bowl's cap)
    bpy.context.view_layer.objects.active = target
    assert bpy.ops.dmap.morph_to_target(target=obj.name) == {'FINISHED'}
    assert np.isfinite(H.key_coords(target, "DM Morph:" + obj.name)).all()


def _mesh_arrays(obj, key=None):
    T, _ = H.loop_tris(obj)
    X = H.key_coords(obj, key) if key else np.array([v.co for v in obj.data.vertices], float)
    return X, T


def _area(X, T):
    return 0.5 * np.linalg.norm(np.cross(X[T[:, 1]] - X[T[:, 0]], X[T[:, 2]] - X[T[:, 0]]), axis=1).sum()


def test_exact_morph_with_open_meshes():
    from demo_scenes import domains
    from domain_mapper.core.morph import point_mesh_distance
    Vb, Tb = bowl()
    obj = from_arrays("bowl", Vb, Tb)
    Vi, Ti = domains.icosphere(3)
    target = from_arrays("ball", Vi * 1.3, Ti)
    # open source: its Basis is the bowl exactly (the hole stays a hole), its key on the ball
    cob, rep = api.morph_exact(obj, target)
    X, T = _mesh_arrays(cob)
    assert _area(X, T) == pytest.approx(_area(Vb, Tb), rel=1e-6)
    assert point_mesh_distance(X, Vb, Tb).max() < 1e-6
    K, _ = _mesh_arrays(cob, "DM Morph:ball")
    assert point_mesh_distance(K, Vi * 1.3, Ti).max() < 1e-5
    assert rep["triangles_in_source_holes"] > 0 and rep["triangles"] == len(T)
    # open target: the ball exactly, its key on the bowl, on the bowl's cap over its hole
    cob, rep = api.morph_exact(target, obj)
    X, T = _mesh_arrays(cob)
    assert _area(X, T) == pytest.approx(_area(Vi * 1.3, Ti), rel=1e-6)
    K, _ = _mesh_arrays(cob, "DM Morph:bowl")
    mat_b = np.empty(len(cob.data.polygons), dtype=np.int32)
    cob.data.attributes["dm_material_b"].data.foreach_get("value", mat_b)
    over = mat_b == -1
    assert over.any() and not over.all()
    on_bowl = np.unique(T[~over])
    assert point_mesh_distance(K[on_bowl], Vb, Tb).max() < 1e-5


def test_loose_vertices_map_but_interior_and_morph_name_them():
    V, T = bowl()
    obj = from_arrays("bowl", np.vstack([V, [[5.0, 5.0, 5.0]]]), T)
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    S = H.key_coords(obj, "DM Sphere")
    assert np.allclose(S[-1], [5, 5, 5]) and api.report_of(obj)["surface"]["loose_vertices"] == 1
    before = H.mesh_state(obj)
    with pytest.raises(RuntimeError, match="1 loose vertices"):
        bpy.ops.dmap.map_domain(interior=True)
    assert H.mesh_state(obj) == before
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, location=(3, 0, 0))
    with pytest.raises(api.MapError, match="'bowl' has 1 loose vertices"):
        api.morph_to_target(obj, bpy.context.active_object)


@pytest.mark.skipif(not DM.addon.worker.has_tet_mesher(), reason="the interior needs a tet mesher")
def test_open_part_interior_is_the_capped_solid(capfd):
    V, T = bowl()
    obj = from_arrays("bowl", V, T)
    before = H.mesh_state(obj)
    assert bpy.ops.dmap.map_domain(interior=True, tet_edge_length=0.1) == {'FINISHED'}
    assert "1 hole capped, the interior is the solid the caps close" in capfd.readouterr().out
    rep = api.report_of(obj)
    assert rep["surface"]["holes_closed"] == 1 and rep["domain"]["valid"]
    assert bpy.ops.dmap.plan_path(start=(-0.3, 0, -0.2), end=(0.3, 0.1, 0.2)) == {'FINISHED'}
    assert H.mesh_state(obj)["co"] == before["co"]


@pytest.mark.skipif(not DM.addon.worker.has_tet_mesher(), reason="the interior needs a tet mesher")
def test_plan_path_with_several_parts_uses_the_part_that_holds_the_start():
    from demo_scenes import domains
    V, T = domains.icosphere(3)
    obj = from_arrays("two", np.vstack([V, V * 0.8 + [3, 0, 0]]), np.vstack([T, T + len(V)]))
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    before = H.mesh_state(obj)
    assert bpy.ops.dmap.plan_path(start=(2.6, -0.1, 0), end=(3.4, 0.2, 0.1)) == {'FINISHED'}
    cu = bpy.data.objects[obj.name + " DM Path"].data
    P = np.array([p.co[:3] for p in cu.splines[0].points])
    assert (np.linalg.norm(P - [3, 0, 0], axis=1) < 0.8).all()
    assert min(cu["dm_clearance"]) > 0
    # a path from one part into the other leaves the first part's solid
    with pytest.raises(RuntimeError, match="is outside .two."):
        bpy.ops.dmap.plan_path(start=(2.6, -0.1, 0), end=(0.2, 0, 0))
    assert H.mesh_state(obj)["co"] == before["co"]


INSTALLED_SUZANNE = textwrap.dedent(r'''
    import json, sys
    import numpy as np
    def main():
        import bpy
        r = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default",
                                                     enable_on_install=True)
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
        bpy.ops.mesh.primitive_monkey_add()
        obj = bpy.context.active_object
        me = obj.data
        co = np.array([v.co for v in me.vertices], dtype=np.float32)
        out = {"install": sorted(r), "map": sorted(bpy.ops.dmap.map_domain())}
        def key(name):
            a = np.empty(3 * len(me.vertices), dtype=np.float32)
            me.shape_keys.key_blocks[name].data.foreach_get("co", a)
            return a.reshape(-1, 3)
        out["basis_unchanged"] = bool(np.array_equal(key("Basis"), co))
        np.save(sys.argv[2], key("DM Sphere").astype(np.float64))
        uv = np.empty(2 * len(me.loops), dtype=np.float32)
        me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
        out["uv"] = [float(uv.min()), float(uv.max())]
        out["report"] = json.loads(obj["dm_report"])["surface"]
        print("RESULT " + json.dumps({k: out[k] for k in ("install", "map", "basis_unchanged", "uv")}
                                     | {"parts": out["report"]["parts"], "flipped": out["report"]["flipped"]}))
    if __name__ == "__main__":
        main()
''')


def test_installed_zip_maps_suzanne(tmp_path):
    """A fresh user profile with the built zip: Map on Suzanne finishes, each of its three parts
    on its own sphere fold-free, the atlas in [0, 1], the Basis unchanged."""
    sys.path.insert(0, os.path.dirname(__file__))
    from test_addon_install import _build_linux, run_in_fresh_profile
    z = _build_linux(tmp_path)
    out = run_in_fresh_profile(tmp_path, INSTALLED_SUZANNE, z, str(tmp_path / "sphere.npy"))
    assert out["install"] == ["FINISHED"] and out["map"] == ["FINISHED"]
    assert out["basis_unchanged"] and out["parts"] == 3 and out["flipped"] == 0
    assert 0 <= out["uv"][0] and out["uv"][1] <= 1
    # the same mesh here: its key puts every part on a sphere, fold-free
    obj = suzanne()
    co = np.array([v.co for v in obj.data.vertices], dtype=np.float64)
    obj.shape_key_add(name="Basis")
    kb = obj.shape_key_add(name="DM Sphere")
    kb.data.foreach_set("co", np.load(tmp_path / "sphere.npy").astype(np.float32).ravel())
    lab = assert_each_part_on_a_sphere_fold_free(obj, co)
    assert len(np.unique(lab)) == 3


def _loop_uv(obj):
    me = obj.data
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
    return uv.reshape(-1, 2).astype(np.float64)


def _polygon_u_extents(obj):
    """Per part of the core's map of obj: (tile side of its atlas, the widest u-extent of any of
    its polygons in 'DM Atlas', every loop of it inside its tile)."""
    arrays = api.MeshArrays(obj)
    pm = core.map_parts(arrays.vertices, arrays.triangles)
    uv, me = _loop_uv(obj), obj.data
    start = np.array([p.loop_start for p in me.polygons])
    total = np.array([p.loop_total for p in me.polygons])
    out = []
    for p in pm.parts:
        u0, v0, side, scale = p.tile
        widest, inside = 0.0, True
        for q in np.unique(arrays.tri_polygon[p.triangle_ids]):
            u = uv[start[q]:start[q] + total[q]]
            widest = max(widest, float(np.ptp(u[:, 0])))
            lo, hi = np.array([u0, v0]), np.array([u0 + side, v0 + side])
            inside &= bool((u >= lo - 1e-6).all() and (u <= hi + 1e-6).all())
        out.append((float(scale), widest, inside))
    return out


def _quad_ball(cuts, stretch, size=0.3, at=(3.0, 0.0, 0.0)):
    """A subdivided cube blown onto a ball and stretched along its diagonal: its poles are two
    cube corners, so the seam between them runs along the quads' diagonals."""
    bpy.ops.mesh.primitive_cube_add(size=size, location=at)
    o = bpy.context.active_object
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.subdivide(number_cuts=cuts)
    bpy.ops.object.mode_set(mode='OBJECT')
    co = np.array([v.co[:] for v in o.data.vertices])
    d = np.ones(3) / np.sqrt(3)
    co = co / np.linalg.norm(co, axis=1, keepdims=True) * size
    co = co + stretch * (co @ d)[:, None] * d
    o.data.vertices.foreach_set("co", co.astype(np.float32).ravel())
    return o


def _join(objs):
    bpy.ops.object.select_all(action='DESELECT')
    for o in objs:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objs[0]
    bpy.ops.object.join()
    return objs[0]


def test_quads_crossed_by_the_seam_in_a_small_tile_stay_whole():
    """In an atlas of several parts the seam jumps by the tile's side, not by 1: a quad crossed
    by the seam is shifted by that period, not stretched across its tile."""
    small = _quad_ball(1, 1.0)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, radius=2)
    obj = _join([small, bpy.context.active_object])
    rep = api.map_object(obj)
    assert rep["surface"]["parts"] == 2 and rep["surface"]["flipped"] == 0
    ext = _polygon_u_extents(obj)
    assert min(s for s, _, _ in ext) < 0.3          # the small part has a small tile
    for scale, widest, inside in ext:
        assert inside
        # a whole face of a 24- or 128-quad ball spans well under half its atlas's width
        assert widest < 0.5 * scale, (widest, scale)


def test_open_tube_with_a_pole_on_a_cap_maps():
    """An open tube's poles are its caps' apexes (no vertex of the mesh): Map writes its
    outputs, the seams along the path and the two rims."""
    bpy.ops.mesh.primitive_cylinder_add(vertices=32, depth=2, end_fill_type='NOTHING')
    obj = bpy.context.active_object
    co = np.array([v.co for v in obj.data.vertices], dtype=np.float64)
    rep = api.map_object(obj)["surface"]
    assert rep["parts"] == 1 and rep["holes_closed"] == 2 and rep["flipped"] == 0
    assert_each_part_on_a_sphere_fold_free(obj, co)
    seams = np.zeros(len(obj.data.edges), dtype=bool)
    obj.data.edges.foreach_get("use_seam", seams)
    rims = rim_edges(obj)
    assert rims.sum() == 64 and seams[rims].all() and seams.sum() > rims.sum()
    uv = _loop_uv(obj)
    assert uv.min() >= 0 and uv.max() <= 1


def test_spheres_merged_at_a_vertex_map_each_on_its_own_sphere():
    """Two balls welded at one vertex (an Array with Merge): the vertex is split, one copy per
    ball, and Map writes the atlas of both parts, each inside its own tile."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6)
    obj = bpy.context.active_object
    m = obj.modifiers.new("array", 'ARRAY')
    m.count, m.relative_offset_displace, m.use_merge_vertices = 2, (1.0, 0.0, 0.0), True
    bpy.ops.object.modifier_apply(modifier="array")
    assert len(obj.data.vertices) == 2 * 62 - 1
    rep = api.map_object(obj)["surface"]
    assert rep["parts"] == 2 and rep["split_vertices"] == 1 and rep["flipped"] == 0
    for scale, widest, inside in _polygon_u_extents(obj):
        assert inside and widest < 0.5 * scale


def test_map_says_when_touching_sheets_were_split(capfd):
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6)
    obj = bpy.context.active_object
    m = obj.modifiers.new("array", 'ARRAY')
    m.count, m.relative_offset_displace, m.use_merge_vertices = 3, (1.0, 0.0, 0.0), True
    bpy.ops.object.modifier_apply(modifier="array")
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "3 parts, each on its own sphere" in out and "2 vertices where separate sheets touch were split" in out, out


def test_interior_of_balls_merged_at_vertices_says_they_are_separate_parts():
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6)
    obj = bpy.context.active_object
    m = obj.modifiers.new("array", 'ARRAY')
    m.count, m.relative_offset_displace, m.use_merge_vertices = 2, (1.0, 0.0, 0.0), True
    bpy.ops.object.modifier_apply(modifier="array")
    state = H.mesh_state(obj)
    with pytest.raises(api.MapError, match=r"needs one solid; this mesh has 2 separate parts \(1 "
                                           r"vertices where sheets touch were split"):
        api.map_object(obj, {"interior": True})
    assert H.mesh_state(obj) == state
