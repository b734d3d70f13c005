"""Small headless render functions for the demo (Cycles on the CPU, few samples, small images).

Only run_demo.py uses these. The images show the add-on's outputs: the 'dm_part' dissection,
the 'DM Atlas' UV map with a checker, the planned path with its follower, and the morph strip.
The clearance/curvature plot and the strip are drawn with numpy and written with a tiny PNG
writer (no matplotlib/PIL needed).
"""
import os
import struct
import zlib

import numpy as np

# the add-on's atlas colours: 0 south cap (red), 1 north cap (blue), 2 peel (orange), 3 shell (green)
PART_COLORS = ((0.85, 0.15, 0.15), (0.15, 0.35, 0.9), (0.95, 0.65, 0.05), (0.1, 0.6, 0.25))


# -- PNG in/out ------------------------------------------------------------------------------

def write_png(path, rgb):
    """rgb: (h, w, 3|4) uint8 or float in [0, 1], row 0 at the top."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    h, w, c = a.shape
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    color_type = {3: 2, 4: 6}[c]
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)
    return path


def read_png(path):
    """(h, w, 4) float array, row 0 at the top, via bpy's image loader."""
    import bpy
    img = bpy.data.images.load(os.path.abspath(path), check_existing=False)
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1]


def hstack_pngs(paths, out, gap=4):
    ims = [read_png(p)[..., :3] for p in paths]
    h = max(i.shape[0] for i in ims)
    cols = []
    for k, im in enumerate(ims):
        pad = np.ones((h, im.shape[1], 3), np.float32)
        pad[:im.shape[0]] = im
        cols.append(pad)
        if k + 1 < len(ims):
            cols.append(np.ones((h, gap, 3), np.float32))
    return write_png(out, np.concatenate(cols, axis=1))


# -- scene set-up -----------------------------------------------------------------------------

def setup_render(scene, width=400, height=400, samples=12):
    scene.render.engine = 'CYCLES'
    cy = scene.cycles
    cy.device = 'CPU'
    cy.samples = samples
    cy.use_denoising = False
    cy.use_adaptive_sampling = False
    cy.max_bounces = 4
    cy.transparent_max_bounces = 8
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = 'PNG'
    scene.render.image_settings.color_mode = 'RGB'
    try:
        scene.view_settings.view_transform = 'Standard'
    except TypeError:
        pass
    scene.render.threads_mode = 'AUTO'
    import bpy
    world = scene.world or bpy.data.worlds.new("DM World")
    scene.world = world
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs[0].default_value = (0.92, 0.93, 0.95, 1.0)
        bg.inputs[1].default_value = 0.6


def world_points(objs):
    """World-space vertices (meshes, evaluated: modifiers and shape keys) or bound-box corners."""
    import bpy
    dg = bpy.context.evaluated_depsgraph_get()
    pts = []
    for o in objs:
        ev = o.evaluated_get(dg)
        M = np.array(ev.matrix_world)
        if o.type == 'MESH':
            me = ev.to_mesh()
            co = np.empty(len(me.vertices) * 3)
            me.vertices.foreach_get("co", co)
            ev.to_mesh_clear()
            co = co.reshape(-1, 3)
        else:
            co = np.array([list(b) for b in ev.bound_box])
        pts.append(co @ M[:3, :3].T + M[:3, 3])
    return np.vstack(pts)


def bounds(objs):
    P = world_points(objs)
    return P.min(0), P.max(0)


def add_camera(scene, points, direction=(1.0, -1.4, 0.9), lens=50.0, margin=1.12):
    """A perspective camera looking at the centre of `points` from `direction`, at the distance
    where every point is inside the view (times `margin`)."""
    import bpy
    from mathutils import Vector
    P = np.asarray(points, float).reshape(-1, 3)
    c = 0.5 * (P.min(0) + P.max(0))
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    right = np.cross(d, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    cam_data = bpy.data.cameras.new("DM Camera")
    cam_data.lens = lens
    cam_data.sensor_fit = 'AUTO'
    cam_data.sensor_width = 36.0
    aspect = scene.render.resolution_x / scene.render.resolution_y
    t = 18.0 / lens                               # tan(half fov) of the larger image side
    tx, ty = (t, t / aspect) if aspect >= 1.0 else (t * aspect, t)
    Q = P - c
    along = Q @ d                                 # towards the camera
    need = np.maximum(np.abs(Q @ right) / tx, np.abs(Q @ up) / ty)
    dist = margin * float(np.max(along + need))
    cam = bpy.data.objects.new("DM Camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = Vector(c + dist * d)
    cam.rotation_euler = (Vector(c) - cam.location).to_track_quat('-Z', 'Y').to_euler()
    cam_data.clip_start = dist * 0.01
    cam_data.clip_end = dist * 10.0
    scene.camera = cam
    return cam


def add_lights(scene):
    import bpy
    from mathutils import Vector
    sun = bpy.data.lights.new("DM Sun", 'SUN')
    sun.energy = 3.0
    sun.angle = 0.2
    so = bpy.data.objects.new("DM Sun", sun)
    scene.collection.objects.link(so)
    so.rotation_euler = (Vector((0.6, -0.5, 1.0))).to_track_quat('Z', 'Y').to_euler()
    fill = bpy.data.lights.new("DM Fill", 'SUN')
    fill.energy = 1.0
    fo = bpy.data.objects.new("DM Fill", fill)
    scene.collection.objects.link(fo)
    fo.rotation_euler = (Vector((-1.0, 0.8, 0.3))).to_track_quat('Z', 'Y').to_euler()
    return so, fo


# -- materials --------------------------------------------------------------------------------

def _material(name):
    import bpy
    m = bpy.data.materials.new(name)
    m.use_nodes = True
    nt = m.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    return m, nt, bsdf


def part_material(attr="dm_part", colors=PART_COLORS):
    """Colour by the integer face attribute: an Attribute node -> a constant Color Ramp."""
    m, nt, bsdf = _material("DM Parts")
    at = nt.nodes.new("ShaderNodeAttribute")
    at.attribute_type = 'GEOMETRY'
    at.attribute_name = attr
    div = nt.nodes.new("ShaderNodeMath")
    div.operation = 'DIVIDE'
    div.inputs[1].default_value = float(len(colors))
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    cr = ramp.color_ramp
    cr.interpolation = 'CONSTANT'
    n = len(colors)
    while len(cr.elements) < n:
        cr.elements.new(0.5)
    for k, el in enumerate(cr.elements):
        el.position = k / n
        el.color = (*colors[k], 1.0)
    nt.links.new(at.outputs["Fac"], div.inputs[0])
    # +0.5/n puts each integer in the middle of its band
    add = nt.nodes.new("ShaderNodeMath")
    add.operation = 'ADD'
    add.inputs[1].default_value = 0.5 / n
    nt.links.new(div.outputs[0], add.inputs[0])
    nt.links.new(add.outputs[0], ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.55
    return m


def checker_material(uv_name="DM Atlas", scale=24.0):
    m, nt, bsdf = _material("DM Checker")
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_name
    ch = nt.nodes.new("ShaderNodeTexChecker")
    ch.inputs["Scale"].default_value = scale
    ch.inputs["Color1"].default_value = (0.95, 0.95, 0.95, 1.0)
    ch.inputs["Color2"].default_value = (0.10, 0.12, 0.30, 1.0)
    nt.links.new(uv.outputs["UV"], ch.inputs["Vector"])
    nt.links.new(ch.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.6
    return m


def flat_material(name, color, alpha=1.0, emission=0.0):
    m, nt, bsdf = _material(name)
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.5
    if alpha < 1.0:
        bsdf.inputs["Alpha"].default_value = alpha
        try:
            m.surface_render_method = 'BLENDED'
        except (AttributeError, TypeError):
            pass
    if emission > 0.0:
        bsdf.inputs["Emission Color"].default_value = (*color, 1.0)
        bsdf.inputs["Emission Strength"].default_value = emission
    return m


def assign(obj, mat):
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    if obj.type == 'MESH':
        n = len(obj.data.polygons)
        obj.data.polygons.foreach_set("material_index", np.zeros(n, dtype=np.int32))


def smooth(obj, on=True):
    n = len(obj.data.polygons)
    obj.data.polygons.foreach_set("use_smooth", np.full(n, on, dtype=bool))


def freeze_shape(obj, key_name=None, value=1.0):
    """Drop the shape-key animation and show the basis (or one key at `value`)."""
    sk = obj.data.shape_keys
    if sk is None:
        return
    sk.animation_data_clear()
    for kb in sk.key_blocks:
        kb.value = 0.0
    if key_name and key_name in sk.key_blocks:
        sk.key_blocks[key_name].value = value


def render_to(scene, path):
    import bpy
    scene.render.filepath = os.path.abspath(path)
    bpy.ops.render.render(write_still=True)
    return path
