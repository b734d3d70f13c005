"""The README's Suzanne figure: Blender's monkey (three parts, four holes) mapped with one click.

    .venv/bin/python demo_scenes/suzanne_figure.py [out_dir]   (default: docs/)

Writes suzanne_sphere.png (the checker through 'DM Atlas' on Suzanne and at 'DM Sphere' = 1:
each part on its own sphere, the eye sockets and the backs of the eyes honest holes) and
suzanne_atlas.png (the atlas: one tile per part, sized by area). Cycles on the CPU.
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))


def main(out):
    import bpy
    import conftest_bpy as H
    from demo_scenes import render as R
    H.reset()
    H.load_addon()
    bpy.ops.mesh.primitive_monkey_add(rotation=(0.0, 0.0, 0.5))
    obj = bpy.context.active_object
    assert bpy.ops.dmap.map_domain() == {'FINISHED'}
    scene = bpy.context.scene
    R.setup_render(scene, width=400, height=400, samples=16)
    R.assign(obj, R.checker_material(scale=16.0))
    R.smooth(obj)
    R.add_lights(scene)
    R.freeze_shape(obj, "DM Sphere", 1.0)
    R.add_camera(scene, R.world_points([obj]), direction=(0.35, -1.0, 0.35))
    views = []
    for name, value in (("basis", 0.0), ("sphere", 1.0)):
        R.freeze_shape(obj, "DM Sphere", value)
        views.append(R.render_to(scene, os.path.join(out, f"_suzanne_{name}.png")))
    # the eyes' spheres sit mostly inside the head's: a third view without the head, from behind
    # (the backs of the eyes are their holes)
    eyes = _without_largest_part(obj)
    obj.hide_render = True
    R.freeze_shape(eyes, "DM Sphere", 1.0)
    bpy.context.view_layer.update()
    R.add_camera(scene, R.world_points([eyes]), direction=(0.5, 1.0, 0.5))    # from behind
    views.append(R.render_to(scene, os.path.join(out, "_suzanne_eyes.png")))
    R.hstack_pngs(views, os.path.join(out, "suzanne_sphere.png"))
    for v in views:
        os.remove(v)
    bpy.ops.dmap.export_atlas(filepath=os.path.join(out, "suzanne_atlas.png"), size=400)


def _without_largest_part(obj):
    """A copy of obj (shape keys and all) without its largest loose part."""
    import bmesh
    import bpy
    cp = obj.copy()
    cp.data = obj.data.copy()
    bpy.context.collection.objects.link(cp)
    bm = bmesh.new()
    bm.from_mesh(cp.data)
    seen, parts = set(), []
    for f in bm.faces:
        if f in seen:
            continue
        stack, part = [f], []
        seen.add(f)
        while stack:
            g = stack.pop()
            part.append(g)
            for e in g.edges:
                for h in e.link_faces:
                    if h not in seen:
                        seen.add(h)
                        stack.append(h)
        parts.append(part)
    big = max(parts, key=len)
    verts = {v for f in big for v in f.verts}
    bmesh.ops.delete(bm, geom=list(verts), context='VERTS')
    bm.to_mesh(cp.data)
    bm.free()
    return cp


if __name__ == "__main__":
    main(os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(HERE), "docs")))
