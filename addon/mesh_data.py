"""Mesh <-> arrays for the add-on: the object's own mesh data in (object space, modifiers not
applied) and the writers out (shape keys, UV maps, face attributes, seams, the path curve, shape-key
keyframes). Every writer is handed outputs computed and checked first, so a failure leaves the object
exactly as it was."""
import hashlib
import json
from dataclasses import dataclass

import bpy
import numpy as np

SPHERE_KEY = "DM Sphere"
MORPH_PREFIX = "DM Morph:"
SPHERE_SUFFIX = " sphere"   # second key of the two-step morph A -> sphere -> B
UV_NAME = "DM Atlas"
PART_ATTR = "dm_part"
PATH_SUFFIX = " DM Path"
LANDMARK_GROUP = "DM Landmark"
OWN_LAYERS = "dm_layers"    # mesh property: the layers Map wrote (a user's of that name is kept)


class MapError(Exception):
    """Bad input or a failed step; the message is shown to the user."""


# -- mesh -> arrays ---------------------------------------------------------------------------

class MeshArrays:
    """Vertices (n,3) in object space, loop triangles (m,3) with their loops (m,3) and
    polygons (m,), and the edges (e,2) of `obj`'s own mesh data."""

    def __init__(self, obj):
        if obj is None or obj.type != 'MESH':
            raise MapError(f"{getattr(obj, 'name', 'nothing')!r} is not a mesh object")
        if obj.mode == 'EDIT':
            obj.update_from_editmode()
        me = obj.data
        n = len(me.vertices)
        if n == 0 or len(me.polygons) == 0:
            raise MapError(f"mesh {me.name!r} is empty ({n} vertices, {len(me.polygons)} faces)")
        V = np.empty(3 * n, dtype=np.float32)
        me.vertices.foreach_get("co", V)
        me.calc_loop_triangles()
        m = len(me.loop_triangles)
        T = np.empty(3 * m, dtype=np.int32)
        L = np.empty(3 * m, dtype=np.int32)
        P = np.empty(m, dtype=np.int32)
        me.loop_triangles.foreach_get("vertices", T)
        me.loop_triangles.foreach_get("loops", L)
        me.loop_triangles.foreach_get("polygon_index", P)
        E = np.empty(2 * len(me.edges), dtype=np.int32)
        me.edges.foreach_get("vertices", E)
        LV = np.empty(len(me.loops), dtype=np.int32)
        me.loops.foreach_get("vertex_index", LV)
        self.vertices = V.reshape(-1, 3).astype(np.float64)
        self.triangles = T.reshape(-1, 3).astype(np.int64)
        self.loops = L.reshape(-1, 3).astype(np.int64)
        self.tri_polygon = P.astype(np.int64)
        self.edges = E.reshape(-1, 2).astype(np.int64)
        self.loop_vertices = LV
        self.n_polygons = len(me.polygons)
        self.n_loops = len(me.loops)

    def digest(self):
        h = hashlib.sha1()
        for a in (self.vertices.astype(np.float32), self.loop_vertices, self.tri_polygon):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def mesh_fingerprint(me):
    """A digest of the mesh's geometry and connectivity: vertex positions, the vertex of every
    loop and the counts (not its name, layers or selection). The panel draws it on every redraw:
    read through the attribute API, which is much faster than the per-element collections."""
    h = hashlib.sha1(f"{len(me.vertices)} {len(me.loops)} {len(me.polygons)}".encode())
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    lv = np.empty(len(me.loops), dtype=np.int32)
    pos, cv = me.attributes.get("position"), me.attributes.get(".corner_vert")
    if pos is not None and cv is not None:
        pos.data.foreach_get("vector", co)
        cv.data.foreach_get("value", lv)
    else:
        me.vertices.foreach_get("co", co)
        me.loops.foreach_get("vertex_index", lv)
    for a in (co, lv):
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def pole_vertices(obj, options, arrays):
    """(south, north) input vertex indices, or None for automatic poles."""
    src = options.get("pole_source", "AUTO")
    if src == "AUTO":
        return None
    me = obj.data
    if src == "SELECTED":
        sel = np.zeros(len(me.vertices), dtype=bool)
        me.vertices.foreach_get("select", sel)
        idx = np.flatnonzero(sel)
        what = "selected vertices"
    elif src == "GROUP":
        vg = obj.vertex_groups.get(options.get("pole_group", ""))
        if vg is None:
            raise MapError(f"vertex group {options.get('pole_group')!r} not found for the poles")
        idx = np.array(sorted(v.index for v in me.vertices
                              if any(g.group == vg.index and g.weight > 0 for g in v.groups)), dtype=np.int64)
        what = f"vertices in group {vg.name!r}"
    else:
        raise MapError(f"unknown pole source {src!r}")
    if idx.size != 2:
        raise MapError(f"poles: need exactly 2 {what}, found {idx.size}")
    ax = {"X": 0, "Y": 1, "Z": 2}.get(options.get("axis", "AUTO"), 2)
    a, b = (int(i) for i in idx)
    if arrays.vertices[a, ax] > arrays.vertices[b, ax]:
        a, b = b, a
    return (a, b)


def landmark_pairs(src, tgt):
    """Pairs (source vertex, target vertex) from the 'DM Landmark' vertex groups, by order of
    vertex index (or, when every weight in both groups is distinct, by weight)."""
    def members(o):
        vg = o.vertex_groups.get(LANDMARK_GROUP)
        if vg is None:
            return None
        out = []
        for v in o.data.vertices:
            for g in v.groups:
                if g.group == vg.index:
                    out.append((v.index, g.weight))
        return out
    a, b = members(src), members(tgt)
    if not a or not b:
        return None
    if len(a) != len(b):
        raise MapError(f"'{LANDMARK_GROUP}' groups differ in size: {len(a)} on {src.name!r}, "
                       f"{len(b)} on {tgt.name!r}")
    wa, wb = [w for _, w in a], [w for _, w in b]
    if len(set(wa)) == len(a) and len(set(wb)) == len(b) and sorted(wa) == sorted(wb) and len(a) > 1:
        a, b = sorted(a, key=lambda t: t[1]), sorted(b, key=lambda t: t[1])
    return [(int(i), int(j)) for (i, _), (j, _) in zip(a, b)]


def world_to_object(obj, p):
    from mathutils import Vector
    return tuple(obj.matrix_world.inverted() @ Vector(p))


# -- writers ----------------------------------------------------------------------------------

class ObjectMode:
    """Leave Edit Mode while writing mesh data (edit-mesh data would overwrite it)."""

    def __init__(self, obj):
        self.obj, self.was_edit = obj, obj.mode == 'EDIT'

    def __enter__(self):
        if self.was_edit:
            self.obj.update_from_editmode()
            _mode_set(self.obj, 'OBJECT')

    def __exit__(self, *exc):
        if self.was_edit:
            _mode_set(self.obj, 'EDIT')


def _mode_set(obj, mode):
    vl = bpy.context.view_layer
    prev = vl.objects.active
    vl.objects.active = obj
    try:
        with bpy.context.temp_override(active_object=obj, object=obj):
            bpy.ops.object.mode_set(mode=mode)
    finally:
        vl.objects.active = prev


def vertex_map(sm, arrays):
    """Blender vertex -> the core's (welded) vertex of the surface map `sm`."""
    return np.asarray(sm.vertex_map if sm.vertex_map is not None else np.arange(len(arrays.vertices)))


def corner_uvs(arrays, sm, corners=None, tiles=None):
    """Per-loop UVs (n_loops, 2) in [0, 1] from the core's per-corner atlas, and the per-corner
    values used (m, 3, 2).

    The core gives uv per triangle corner. Loops shared by the triangles of one polygon (quads,
    ngons) must get one value. Where the seam (the path) or a pole falls inside a polygon, its
    triangles disagree: each triangle is shifted by a whole period in u to agree with the
    polygon's first triangle, the polygon as a whole takes the period shift that keeps it most
    inside its tile, and a loop shared by several triangles takes their mean (this is where pole
    corners, which take the mean theta of their triangle, are reconciled). Seams can only be
    marked on real mesh edges, so a polygon crossed by the path (the path runs along a quad's
    diagonal) cannot be split: what still sticks out of its tile is clamped onto the seam line
    (counted in the report as 'uv_clamped_loops'). Triangle meshes are written exactly.

    `corners` (m,3): the map's vertex of every loop-triangle corner (core PartsMap.
    surface_corners; needed where sheets touching at a vertex were split), else the vertex map.
    `tiles` (m,2): u origin and u period of each triangle's atlas tile (PartsMap.
    triangle_tiles; a map of several parts packs each in a tile), else (0, 1).
    """
    T, L, P = arrays.triangles, arrays.loops, arrays.tri_polygon
    m = len(T)
    # an open mesh's map has its hole caps after the input's own triangles
    if len(sm.triangles) < m or len(sm.uv) != len(sm.triangles):
        raise MapError(f"core returned {len(sm.triangles)} triangles for {m} input triangles")
    Tw = vertex_map(sm, arrays)[T] if corners is None else np.asarray(corners)
    match = Tw[:, :, None] == np.asarray(sm.triangles)[:m, None, :]
    if Tw.shape != T.shape or not match.any(axis=2).all():
        raise MapError("core triangles do not correspond to the input triangles")
    j = match.argmax(axis=2)
    uvc = np.asarray(sm.uv, dtype=np.float64)[np.arange(m)[:, None], j].copy()   # (m,3,2)
    lo, per = ((np.zeros(m), np.ones(m)) if tiles is None else
               (np.asarray(tiles, dtype=np.float64)[:, 0], np.asarray(tiles, dtype=np.float64)[:, 1]))
    # in units of its tile: the period of every triangle's atlas is 1
    uvc[:, :, 0] = (uvc[:, :, 0] - lo[:, None]) / per[:, None]
    uvc[:, :, 0] += _period_shifts(uvc[:, :, 0], P, arrays.n_polygons)[:, None]
    acc = np.zeros((arrays.n_loops, 2))
    cnt = np.zeros(arrays.n_loops)
    np.add.at(acc, L.ravel(), uvc.reshape(-1, 2))
    np.add.at(cnt, L.ravel(), 1.0)
    acc[cnt > 0] /= cnt[cnt > 0, None]
    out = acc.copy()
    out[:, 0] = np.clip(acc[:, 0], 0.0, 1.0)
    corner_uvs.clamped = int((np.abs(out[:, 0] - acc[:, 0]) > 1e-9).sum())
    loop_lo, loop_per = np.zeros(arrays.n_loops), np.ones(arrays.n_loops)
    loop_lo[L.ravel()], loop_per[L.ravel()] = np.repeat(lo, 3), np.repeat(per, 3)
    out[:, 0] = loop_lo + loop_per * out[:, 0]
    uvc[:, :, 0] = lo[:, None] + per[:, None] * uvc[:, :, 0]
    return np.clip(out, 0.0, 1.0), uvc


def _period_shifts(u, P, n_polygons):
    """(m,) whole periods to add to each triangle's u (m,3), in units of its tile: every triangle
    agrees with its polygon's first, and the polygon keeps most inside [0, 1]."""
    m = len(u)
    first = np.full(n_polygons, m, dtype=np.int64)
    np.minimum.at(first, P, np.arange(m))
    mu = u.mean(axis=1)
    off = -np.round(mu - mu[first[P]])
    lo = np.full(n_polygons, np.inf)
    hi = np.full(n_polygons, -np.inf)
    np.minimum.at(lo, P, u.min(axis=1) + off)
    np.maximum.at(hi, P, u.max(axis=1) + off)
    best, shift = None, np.zeros(n_polygons)
    for sft in (0.0, -1.0, 1.0):
        over = np.maximum(0.0, -(lo + sft)) + np.maximum(0.0, hi + sft - 1.0)
        if best is None:
            best = over
        else:
            better = over < best - 1e-12
            shift[better], best = sft, np.where(better, over, best)
    return off + shift[P]


def polygon_labels(arrays, sm):
    first = np.full(arrays.n_polygons, len(arrays.triangles), dtype=np.int64)
    np.minimum.at(first, arrays.tri_polygon, np.arange(len(arrays.triangles)))
    return np.asarray(sm.labels, dtype=np.int32)[first]


def path_edge_mask(arrays, sm):
    vm = vertex_map(sm, arrays)
    path = np.asarray(sm.path, dtype=np.int64)
    n = int(max(vm.max(), path.max())) + 1
    pe = np.sort(np.stack([path[:-1], path[1:]], axis=1), axis=1)
    ew = np.sort(vm[arrays.edges], axis=1)
    return np.isin(ew[:, 0] * n + ew[:, 1], pe[:, 0] * n + pe[:, 1])


def _next_loops(me):
    """The next loop around its polygon, for every loop."""
    P = len(me.polygons)
    start = np.empty(P, dtype=np.int64)
    total = np.empty(P, dtype=np.int64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    k = np.arange(int(total.sum())) - np.repeat(np.cumsum(total) - total, total)
    loops = np.repeat(start, total) + k
    nxt = np.empty(len(me.loops), dtype=np.int64)
    nxt[loops] = np.repeat(start, total) + (k + 1) % np.repeat(total, total)
    return nxt


def atlas_break_edges(me, arrays, sm, loop_uv, tol=1e-6, poles=None):
    """Edge mask of the atlas' breaks: edges whose faces disagree in `loop_uv` at an end that is
    not a pole (the path, and on quads and n-gons the polygon borders where the atlas jumps). At
    a pole the longitude is undefined and every face keeps its own, so a pole end never counts.
    `poles`: more pole vertices (mesh vertex ids), e.g. of every part of a map of several."""
    vm = vertex_map(sm, arrays)
    nxt = _next_loops(me)
    uv = np.asarray(loop_uv, dtype=np.float32)
    a, b = vm[arrays.loop_vertices], vm[arrays.loop_vertices[nxt]]
    lo_first = a < b
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    uv_lo = np.where(lo_first[:, None], uv, uv[nxt])
    uv_hi = np.where(lo_first[:, None], uv[nxt], uv)
    # a pole may be a hole cap's apex, a vertex of the map only
    n = int(max(vm.max(), sm.south, sm.north)) + 1
    keys, first, inv = np.unique(lo * n + hi, return_index=True, return_inverse=True)
    pole = np.zeros(n, dtype=bool)
    pole[[int(sm.south), int(sm.north)]] = True
    if poles is not None and len(poles):
        pole[vm[np.asarray(poles, dtype=np.int64)]] = True
    dev = np.maximum(np.where(pole[lo], 0.0, np.abs(uv_lo - uv_lo[first[inv]]).max(axis=1)),
                     np.where(pole[hi], 0.0, np.abs(uv_hi - uv_hi[first[inv]]).max(axis=1)))
    brk = np.zeros(len(keys))
    np.maximum.at(brk, inv, dev)
    ew = np.sort(vm[arrays.edges], axis=1)
    ek = ew[:, 0] * n + ew[:, 1]
    pos = np.minimum(np.searchsorted(keys, ek), len(keys) - 1)
    return (keys[pos] == ek) & (brk[pos] > tol)


def seam_edge_mask(arrays, pairs):
    """Edges of the mesh whose two vertices form one of the vertex `pairs` (k,2)."""
    pairs = np.sort(np.asarray(pairs, dtype=np.int64).reshape(-1, 2), axis=1)
    n = len(arrays.vertices)
    e = np.sort(arrays.edges, axis=1)
    return np.isin(e[:, 0] * n + e[:, 1], pairs[:, 0] * n + pairs[:, 1])


def ensure_basis(obj):
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    return obj.data.shape_keys.reference_key


def write_shape_key(obj, name, co):
    """Create or replace shape key `name` with coordinates co (n,3), relative to the basis."""
    co = np.asarray(co, dtype=np.float32)
    if co.shape != (len(obj.data.vertices), 3) or not np.isfinite(co).all():
        raise MapError(f"shape key {name!r}: bad coordinates {co.shape}")
    basis = ensure_basis(obj)
    kb = obj.data.shape_keys.key_blocks.get(name)
    if kb is None:
        kb = obj.shape_key_add(name=name, from_mix=False)
        kb.value = 0.0        # Blender 5 starts a new key at 1; 4.2 at 0: the mesh keeps its look
    kb.relative_key = basis
    kb.data.foreach_set("co", co.ravel())
    obj.data.update()
    return kb


def write_map_outputs(obj, arrays, result):
    """Write 'DM Sphere', 'DM Atlas', 'dm_part' and the path seams (all checked first)."""
    sm = result["surface"]
    me = obj.data
    vm = vertex_map(sm, arrays)
    # compute and check everything first
    sphere = np.asarray(sm.sphere, dtype=np.float64)[vm]
    if sphere.shape != arrays.vertices.shape or not np.isfinite(sphere).all():
        raise MapError("core returned an invalid sphere image")
    loop_uv, _ = corner_uvs(arrays, sm, result.get("corners"), result.get("uv_tiles"))
    result["uv_clamped_loops"] = corner_uvs.clamped
    if not np.isfinite(loop_uv).all():
        raise MapError("core returned invalid atlas coordinates")
    labels = polygon_labels(arrays, sm)
    # the atlas' breaks, with every part's poles (core.map_parts), and the hole rims
    seams = atlas_break_edges(me, arrays, sm, loop_uv, poles=result.get("poles"))
    if result.get("seams") is not None:
        seams |= seam_edge_mask(arrays, result["seams"])
    if me.uv_layers.get(UV_NAME) is None and len(me.uv_layers) >= 8:
        raise MapError("the mesh already has 8 UV maps (Blender's limit); remove one for 'DM Atlas'")
    if len(me.vertices) != len(arrays.vertices):
        raise MapError("the mesh changed while mapping; run Map again")
    if me.shape_keys is not None and me.shape_keys.reference_key.name == SPHERE_KEY:
        raise MapError(f"the reference (basis) shape key is named {SPHERE_KEY!r}; rename it first")
    _check_own_layers(me)
    # write
    with ObjectMode(obj):
        write_shape_key(obj, SPHERE_KEY, sphere)
        active = me.uv_layers.active_index if len(me.uv_layers) else -1
        uvl = me.uv_layers.get(UV_NAME) or me.uv_layers.new(name=UV_NAME, do_init=False)
        uvl.data.foreach_set("uv", loop_uv.astype(np.float32).ravel())
        if active >= 0:
            me.uv_layers.active_index = active
        att = me.attributes.get(PART_ATTR)
        if att is not None and (att.domain != 'FACE' or att.data_type != 'INT'):
            me.attributes.remove(att)
            att = None
        if att is None:
            att = me.attributes.new(PART_ATTR, 'INT', 'FACE')
        att.data.foreach_set("value", labels)
        cur = np.zeros(len(me.edges), dtype=bool)
        me.edges.foreach_get("use_seam", cur)
        mine = np.asarray(me.get("dm_seams", []), dtype=np.int64)
        mine = mine[mine < len(cur)]
        cur[mine] = False                      # undo the seams we set last time
        new = seams & ~cur
        cur |= seams
        me.edges.foreach_set("use_seam", cur)
        me["dm_seams"] = [int(i) for i in np.flatnonzero(new)]
        me[OWN_LAYERS] = [UV_NAME, PART_ATTR]
        me.update()


def _check_own_layers(me):
    """A layer named like one of ours that Map did not write is the user's: refuse to touch it."""
    # meshes mapped before the layers were recorded have 'dm_seams'
    own = set(me.get(OWN_LAYERS, [UV_NAME, PART_ATTR] if "dm_seams" in me else []))
    for what, name, layer in (("UV map", UV_NAME, me.uv_layers.get(UV_NAME)),
                              ("attribute", PART_ATTR, me.attributes.get(PART_ATTR))):
        if layer is not None and name not in own:
            raise MapError(f"the mesh {me.name!r} has a {what} {name!r} that Domain Mapper did not "
                           f"make; rename it (Map writes its own under that name)")


def write_path_curve(obj, path, start, end):
    """Create/replace the curve object '<obj> DM Path' (child of obj, in its object space) from a
    core Path. The smooth path (equal arc-length samples of a spline) becomes a cubic NURBS
    with end points, so a follower's tangent turns continuously; the raw path a poly line."""
    name = obj.name + PATH_SUFFIX
    cob = bpy.data.objects.get(name)
    if cob is not None and cob.get("dm_path_of") is None:
        raise MapError(f"an object named {name!r} exists and is not a Domain Mapper path")
    pts = np.asarray(path.points, dtype=np.float64)
    clearance = np.asarray(path.clearance, dtype=np.float64)
    curvature = np.asarray(path.curvature, dtype=np.float64)
    raw_curv = np.asarray(path.raw_curvature if path.raw_curvature is not None else curvature)
    length = float(path.length)
    cu = bpy.data.curves.new(name, 'CURVE')
    cu.dimensions = '3D'
    sp = cu.splines.new('NURBS' if path.smooth else 'POLY')
    sp.points.add(len(pts) - 1)
    co4 = np.concatenate([pts, np.ones((len(pts), 1))], axis=1).astype(np.float32)
    sp.points.foreach_set("co", co4.ravel())
    if path.smooth:
        sp.order_u = min(4, len(pts))
        sp.use_endpoint_u = True
        sp.resolution_u = 4
    cu.use_path = True
    cu.path_duration = max(1, len(pts))
    cu["dm_clearance"] = clearance.tolist()
    cu["dm_curvature"] = curvature.tolist()
    cu["dm_raw_curvature"] = raw_curv.tolist()
    cu["dm_smooth"] = bool(path.smooth)
    cu["dm_length"] = length
    cu["dm_start"] = [float(x) for x in start]
    cu["dm_end"] = [float(x) for x in end]
    if cob is None:
        cob = bpy.data.objects.new(name, cu)
        cols = obj.users_collection or (bpy.context.scene.collection,)
        cols[0].objects.link(cob)
    else:
        old = cob.data
        cob.data = cu
        if old.users == 0:
            bpy.data.curves.remove(old)
    cob["dm_path_of"] = obj.name
    cob.parent = obj
    cob.matrix_parent_inverse.identity()
    cob.matrix_basis.identity()
    obj["dm_path_report"] = json.dumps({"length": length, "samples": int(len(pts)),
                                        "smooth": bool(path.smooth),
                                        "min_clearance": float(clearance.min()) if clearance.size else 0.0,
                                        "max_curvature": float(curvature.max()) if curvature.size else 0.0,
                                        "raw_max_curvature": float(raw_curv.max()) if raw_curv.size else 0.0,
                                        "smooth_fallback": float(path.smooth_fallback)})
    return cob


# -- shape-key animation ----------------------------------------------------------------------

def _remove_fcurves(id_data, data_path):
    ad = id_data.animation_data
    if ad is None or ad.action is None:
        return 0
    bags = []
    try:
        from bpy_extras import anim_utils
        slot = getattr(ad, "action_slot", None)
        if hasattr(anim_utils, "action_get_channelbag_for_slot") and slot is not None:
            cb = anim_utils.action_get_channelbag_for_slot(ad.action, slot)
            if cb is not None:
                bags.append(cb.fcurves)
    except ImportError:
        pass
    if not bags and hasattr(ad.action, "fcurves"):
        bags.append(ad.action.fcurves)
    removed = 0
    for fcs in bags:
        for fc in [f for f in fcs if f.data_path == data_path]:
            fcs.remove(fc)
            removed += 1
    return removed


def _value_path(kb):
    return f'key_blocks["{kb.name}"].value'


def key_value(key, kb, frames_values):
    """Replace the keyframes of shape key kb's value by (frame, value) pairs."""
    _remove_fcurves(key, _value_path(kb))
    for f, v in frames_values:
        kb.value = v
        kb.keyframe_insert("value", frame=f)


def clear_own_keyframes(key):
    """Remove the keyframes of the add-on's own keys ('DM Sphere', 'DM Morph:...'), which then
    rest at 0; the user's keys keep theirs."""
    ad = key.animation_data
    if ad is None or ad.action is None:
        return
    for kb in key.key_blocks:
        if kb.name == SPHERE_KEY or kb.name.startswith(MORPH_PREFIX):
            if _remove_fcurves(key, _value_path(kb)):
                kb.value = 0.0


# -- atlas layout -----------------------------------------------------------------------------

def atlas_segments(obj):
    """Triangle edges of the 'DM Atlas' layout as (k,2,2) uv segments and their part (k,)."""
    with ObjectMode(obj):            # in Edit Mode the mesh's UV layers read as empty
        return _atlas_segments(obj)


def _atlas_segments(obj):
    me = obj.data
    uvl = me.uv_layers.get(UV_NAME)
    if uvl is None:
        raise MapError(f"{obj.name!r} has no '{UV_NAME}' UV map; run Map first")
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    uvl.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    me.calc_loop_triangles()
    m = len(me.loop_triangles)
    L = np.empty(3 * m, dtype=np.int32)
    P = np.empty(m, dtype=np.int32)
    me.loop_triangles.foreach_get("loops", L)
    me.loop_triangles.foreach_get("polygon_index", P)
    L = L.reshape(-1, 3)
    att = me.attributes.get(PART_ATTR)
    plab = np.full(len(me.polygons), 3, dtype=np.int32)
    if att is not None and att.domain == 'FACE':
        att.data.foreach_get("value", plab)
    lab = plab[P]
    seg = np.stack([uv[L], uv[np.roll(L, -1, axis=1)]], axis=2).reshape(-1, 2, 2)
    return seg, np.repeat(lab, 3), uv[L], lab


# -- the exact-morph object -------------------------------------------------------------------

EXACT_TAG = "dm_exact_of"
MATERIAL_B_ATTR = "dm_material_b"
UV_LIMIT = 8          # Blender's limit of UV maps per mesh


def _core_corner_loops(arrays, sm, who):
    """(m,3) loop of each corner of the core's triangles sm.triangles[f, c] (the core keeps the
    loop triangles in order but may start each at another corner and welds split vertices)."""
    T, L = arrays.triangles, arrays.loops
    St = np.asarray(sm.triangles)[:len(T)]      # an open mesh's hole caps follow its triangles
    if St.shape != T.shape:
        raise MapError(f"{who}: the core returned {len(St)} triangles for {len(T)} loop triangles")
    vm = vertex_map(sm, arrays)
    match = vm[T][:, :, None] == St[:, None, :]            # (m, loop corner j, core corner c)
    if not match.any(axis=1).all():
        raise MapError(f"{who}: core triangles do not correspond to the mesh's triangles")
    return L[np.arange(len(T))[:, None], match.argmax(axis=1)], vm


def _loop_layers(me, cl):
    """{uv map name: (m,3,2) uv per core triangle corner}."""
    out = {}
    for uvl in me.uv_layers:
        uv = np.empty(2 * len(me.loops), dtype=np.float32)
        uvl.data.foreach_get("uv", uv)
        out[uvl.name] = uv.reshape(-1, 2).astype(np.float64)[cl]
    return out


def _bool_attr(me, name, domain, n):
    att = me.attributes.get(name)
    v = np.zeros(n, dtype=bool)
    if att is not None and att.domain == domain and att.data_type == 'BOOLEAN':
        att.data.foreach_get("value", v)
    return v


def _polygon_ints(me, prop):
    v = np.zeros(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get(prop, v)
    return v


@dataclass
class _OverlayData:
    """What the exact-morph object carries, per overlay triangle: UV maps [(name, (t,3,2))],
    A's and B's material index, A's smooth flags, marked edges {attribute: (k,2) overlay edges},
    and B's UV maps left out by Blender's limit."""
    uvs: list
    mat_a: np.ndarray
    mat_b: np.ndarray
    smooth: np.ndarray
    marks: dict
    skipped: list


def _overlay_data(obj, target, sa, A, sb, B, ov):
    from ..core.overlay import carried_edges
    fa, fb = np.asarray(ov.face_a), np.asarray(ov.face_b)
    # faces over a hole of an open target lie in its hole caps (core.map_parts): no target face
    hole_b = fb >= len(sb.triangles)
    fb = np.where(hole_b, 0, fb)
    mea, meb = obj.data, target.data
    cla, vma = _core_corner_loops(sa, A, repr(obj.name))
    clb, vmb = _core_corner_loops(sb, B, repr(target.name))
    uvs = []
    for nm, uvc in _loop_layers(mea, cla).items():
        uvs.append((nm, np.einsum("tkc,tcd->tkd", ov.corner_bary_a, uvc[fa])))
    skipped = []
    for nm, uvc in _loop_layers(meb, clb).items():
        full = f"{target.name} {nm}"
        if len(uvs) >= UV_LIMIT:
            skipped.append(full)
            continue
        uvs.append((full, np.where(hole_b[:, None, None], 0.0,
                                   np.einsum("tkc,tcd->tkd", ov.corner_bary_b, uvc[fb]))))
    poly_a, poly_b = sa.tri_polygon[fa], sb.tri_polygon[fb]
    smooth = np.zeros(len(mea.polygons), dtype=bool)
    mea.polygons.foreach_get("use_smooth", smooth)
    marks = {}
    seam = np.zeros(len(mea.edges), dtype=bool)
    mea.edges.foreach_get("use_seam", seam)
    for attr, mask in (("seam", seam), ("sharp_edge", _bool_attr(mea, "sharp_edge", 'EDGE', len(mea.edges)))):
        if mask.any():
            marks[attr] = carried_edges(ov, vma[sa.edges[mask]], side="a")
    return _OverlayData(uvs=uvs, mat_a=_polygon_ints(mea, "material_index")[poly_a],
                        mat_b=np.where(hole_b, -1, _polygon_ints(meb, "material_index")[poly_b]),
                        smooth=smooth[poly_a],
                        marks=marks, skipped=skipped)


def _fill_overlay_mesh(me, V, T, data, materials):
    """Vertices, triangles, materials, UV maps and marked edges of the new mesh `me`."""
    k, t = len(V), len(T)
    me.vertices.add(k)
    me.vertices.foreach_set("co", V.astype(np.float32).ravel())
    me.loops.add(3 * t)
    me.loops.foreach_set("vertex_index", T.astype(np.int32).ravel())
    me.polygons.add(t)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * t, 3, dtype=np.int32))
    me.update(calc_edges=True)
    for mat in materials:
        me.materials.append(mat)
    me.polygons.foreach_set("material_index", data.mat_a.astype(np.int32))
    me.polygons.foreach_set("use_smooth", data.smooth)
    att = me.attributes.new(MATERIAL_B_ATTR, 'INT', 'FACE')
    att.data.foreach_set("value", data.mat_b.astype(np.int32))
    for nm, uv in data.uvs:
        uvl = me.uv_layers.new(name=nm, do_init=False)
        uvl.data.foreach_set("uv", uv.reshape(-1, 2).astype(np.float32).ravel())
    if data.uvs:
        me.uv_layers.active_index = 0
    if any(nm == UV_NAME for nm, _ in data.uvs):
        me[OWN_LAYERS] = [UV_NAME]          # the carried atlas is ours: a Map replaces it
    if data.marks:
        E = np.empty(2 * len(me.edges), dtype=np.int32)
        me.edges.foreach_get("vertices", E)
        E = np.sort(E.reshape(-1, 2).astype(np.int64), axis=1)
        ek = E[:, 0] * k + E[:, 1]
        order = np.argsort(ek)
        for attr, oe in data.marks.items():
            q = oe[:, 0] * k + oe[:, 1]
            pos = order[np.searchsorted(ek, q, sorter=order)]
            mask = np.zeros(len(E), dtype=bool)
            mask[pos[ek[pos] == q]] = True
            if attr == "seam":
                me.edges.foreach_set("use_seam", mask)
            else:
                a = me.attributes.new("sharp_edge", 'BOOLEAN', 'EDGE')
                a.data.foreach_set("value", mask)
    me.update()


def write_overlay_object(obj, target, sa, A, sb, B, ov, keys):
    """Create (or replace our own) object '<obj> to <target>' from the overlay `ov` of the maps
    A (of obj, arrays sa) and B (of target, arrays sb): Basis = ov.vertices_a, then the shape
    keys `keys` [(name, (k,3) coordinates)], obj's UV maps / materials / seams / sharp edges /
    flat faces, the target's UV maps (prefixed '<target> ') and material index ('dm_material_b').
    Everything is computed and checked before anything is created."""
    name = f"{obj.name} to {target.name}"
    old = bpy.data.objects.get(name)
    if old is not None and old.get(EXACT_TAG) is None:
        raise MapError(f"an object named {name!r} exists and is not a Domain Mapper exact morph")
    V = np.asarray(ov.vertices_a, dtype=np.float64)
    T = np.asarray(ov.triangles, dtype=np.int64)
    for kname, co in keys:
        if np.shape(co) != V.shape or not np.isfinite(co).all():
            raise MapError(f"shape key {kname!r}: bad coordinates {np.shape(co)}")
    if not np.isfinite(V).all():
        raise MapError("the overlay has invalid vertices")
    data = _overlay_data(obj, target, sa, A, sb, B, ov)
    me = bpy.data.meshes.new(name)
    created = None
    try:
        _fill_overlay_mesh(me, V, T, data, obj.data.materials)
        if old is None:
            cob = created = bpy.data.objects.new(name, me)
            cols = obj.users_collection or (bpy.context.scene.collection,)
            cols[0].objects.link(cob)
        else:
            cob, prev = old, old.data
            if prev.shape_keys is not None:
                cob.shape_key_clear()
            cob.data = me
            if prev.users == 0:
                bpy.data.meshes.remove(prev)
        cob.matrix_world = obj.matrix_world.copy()
        cob.shape_key_add(name="Basis", from_mix=False)
        for kname, co in keys:
            write_shape_key(cob, kname, co)
    except Exception:
        if created is not None:             # leave nothing half made behind
            bpy.data.objects.remove(created)
        if me.users == 0:
            bpy.data.meshes.remove(me)
        raise
    cob[EXACT_TAG] = obj.name
    cob["dm_exact_target"] = target.name
    rep = ov.report
    cob["dm_overlay_report"] = json.dumps({
        "vertices": int(rep["vertices"]), "triangles": int(rep["triangles"]),
        "crossings": int(rep["crossings"]), "seconds": float(rep["seconds"]["total"]),
        "perturbation_deg": float(np.degrees(rep["perturbation"][-1]["angle"])),
        "skipped_uv_maps": data.skipped})
    return cob
