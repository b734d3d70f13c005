"""Build .blend files of a domain with the add-on's operators (headless bpy).

    from demo_scenes.blend_demo import write_blend, write_morph_blend
    info = write_blend("star", V, T, "demo_scenes/out")          # -> out/star.blend (+ atlas files)
    info = write_morph_blend("star_to_maze", (V1, T1), (V2, T2), "demo_scenes/out")

write_blend: an object from the arrays, then dmap.map_domain (with the interior when pytetwild is
available), dmap.plan_path between two points inside the domain (the images of two points of the
ball), an Empty that follows the path (Follow Path constraint, offset keyed 0 -> 1),
dmap.animate_morph (the 'DM Sphere' key 0 -> 1 -> 0) and dmap.export_atlas (SVG and PNG).
"""
import importlib.util
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = "domain_mapper"


def load_addon():
    """Import the repository as the package `domain_mapper` (like an installed extension) and
    register the add-on. Returns the package."""
    import bpy
    mod = sys.modules.get(PKG)
    if mod is None:
        spec = importlib.util.spec_from_file_location(
            PKG, os.path.join(ROOT, "__init__.py"), submodule_search_locations=[ROOT])
        mod = importlib.util.module_from_spec(spec)
        sys.modules[PKG] = mod
        spec.loader.exec_module(mod)
    if not hasattr(bpy.types, "DMAP_OT_map_domain"):
        mod.register()
    return mod


def new_scene():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    load_addon()


def object_from_arrays(name, V, T, location=(0.0, 0.0, 0.0)):
    import bpy
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(V, dtype=float).tolist(), [], np.asarray(T, dtype=int).tolist())
    me.validate()
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = location
    return obj


def _activate(obj):
    import bpy
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def path_endpoints(obj, fraction=0.6):
    """Two points inside the domain: the images of c -/+ fraction*r along the pole frame's x axis
    of the ball (the ball image of the interior is star-shaped about c)."""
    api = sys.modules[PKG + ".addon.api"]
    _, res = api.get_mapping(obj, need_domain=True)
    sm, dm = res["surface"], res["domain"]
    x = np.asarray(sm.frame)[0]
    Q = np.stack([sm.center - fraction * sm.radius * x, sm.center + fraction * sm.radius * x])
    P = dm.from_ball(Q)
    if not np.isfinite(P).all():
        raise RuntimeError("could not place path end points inside the domain")
    return tuple(map(float, P[0])), tuple(map(float, P[1]))


def add_follower(curve_obj, frame_start, frame_end, name=None):
    """An Empty with a Follow Path constraint on curve_obj, offset keyed 0 -> 1."""
    import bpy
    emp = bpy.data.objects.new(name or (curve_obj.name + " Follower"), None)
    emp.empty_display_type = 'SPHERE'
    emp.empty_display_size = 0.05
    bpy.context.scene.collection.objects.link(emp)
    con = emp.constraints.new('FOLLOW_PATH')
    con.target = curve_obj
    con.use_fixed_location = True
    con.use_curve_follow = True
    con.forward_axis = 'FORWARD_Y'
    con.offset_factor = 0.0
    con.keyframe_insert("offset_factor", frame=frame_start)
    con.offset_factor = 1.0
    con.keyframe_insert("offset_factor", frame=frame_end)
    return emp


def write_blend(name, V, T, out_dir, *, interior=None, frame_start=1, frame_end=120,
                map_options=None, samples=200, atlas=True):
    """Build out_dir/<name>.blend from the arrays with the operators. Returns a dict: blend path,
    object name, report, path info (or the reason the path was skipped), atlas files."""
    import bpy
    new_scene()
    pkg = load_addon()
    os.makedirs(out_dir, exist_ok=True)
    if interior is None:
        interior = pkg.addon.worker.has_pytetwild()
    obj = object_from_arrays(name, V, T)
    _activate(obj)
    opts = dict(map_options or {})
    res = bpy.ops.dmap.map_domain(interior=bool(interior), **opts)
    if res != {'FINISHED'}:
        raise RuntimeError(f"map_domain failed on {name}: {res}")
    api = pkg.addon.api
    info = {"object": obj.name, "report": api.report_of(obj), "path": None, "atlas": []}
    if interior:
        try:
            start, end = path_endpoints(obj)
            _activate(obj)
            bpy.ops.dmap.plan_path(start=start, end=end, samples=samples)
            cob = bpy.data.objects[obj.name + api.PATH_SUFFIX]
            add_follower(cob, frame_start, frame_end)
            info["path"] = {"curve": cob.name, "start": start, "end": end,
                            "length": float(cob.data["dm_length"]),
                            "min_clearance": float(min(cob.data["dm_clearance"]))}
        except (RuntimeError, ValueError) as e:
            info["path"] = f"skipped: {e}"
    else:
        info["path"] = "skipped: no interior (pytetwild unavailable or interior=False)"
    _activate(obj)
    bpy.ops.dmap.animate_morph(frame_start=frame_start, frame_end=frame_end)
    if atlas:
        for ext in ("svg", "png"):
            f = os.path.join(out_dir, f"{name}_atlas.{ext}")
            bpy.ops.dmap.export_atlas(filepath=f, size=1024)
            info["atlas"].append(f)
    sc = bpy.context.scene
    sc.frame_start, sc.frame_end = frame_start, frame_end
    path = os.path.abspath(os.path.join(out_dir, name + ".blend"))
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    info["blend"] = path
    return info


def write_morph_blend(name, source, target, out_dir, *, frame_start=1, frame_end=120,
                      two_step=True, offset=3.0, exact=False):
    """out_dir/<name>.blend: source (V, T) morphs into target (V, T) through the common sphere
    ('DM Morph:<target>' keyed; with two_step A -> sphere -> B -> sphere -> A). With exact, also
    the exact morph: the new object '<A> to <B>' (dmap.morph_exact), keyed the same way."""
    import bpy
    new_scene()
    os.makedirs(out_dir, exist_ok=True)
    a = object_from_arrays(name + "_A", *source)
    b = object_from_arrays(name + "_B", *target, location=(offset, 0.0, 0.0))
    _activate(a)
    r = bpy.ops.dmap.morph_to_target(target=b.name, two_step=two_step)
    if r != {'FINISHED'}:
        raise RuntimeError(f"morph_to_target failed: {r}")
    bpy.ops.dmap.animate_morph(target=b.name, two_step=two_step, frame_start=frame_start,
                               frame_end=frame_end)
    out = {"source": a.name, "target": b.name}
    if exact:
        _activate(a)
        r = bpy.ops.dmap.morph_exact(target=b.name, two_step=two_step)
        if r != {'FINISHED'}:
            raise RuntimeError(f"morph_exact failed: {r}")
        e = bpy.data.objects[f"{a.name} to {b.name}"]
        _activate(e)
        bpy.ops.dmap.animate_morph(target=b.name, two_step=two_step, frame_start=frame_start,
                                   frame_end=frame_end)
        out["exact"] = e.name
        out["exact_report"] = e.get("dm_overlay_report")
    sc = bpy.context.scene
    sc.frame_start, sc.frame_end = frame_start, frame_end
    path = os.path.abspath(os.path.join(out_dir, name + ".blend"))
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    out["blend"] = path
    return out


if __name__ == "__main__":
    from demo_scenes import domains
    V, T = domains.icosphere(3)
    print(write_blend("icosphere", V, T, os.path.join(ROOT, "demo_scenes", "out")))
