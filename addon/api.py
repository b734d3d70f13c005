"""Plain Python API of the add-on: the operators call these thinly; scripts can call them too.

Everything works on the object's own mesh data in object space (modifiers are not applied).
Every writer computes and checks all outputs first and writes only after success, so a failure
leaves the object exactly as it was. Re-running replaces only the add-on's own outputs:
shape keys 'DM Sphere' / 'DM Morph:<target>', the UV map 'DM Atlas', the face attribute
'dm_part', the seams it set itself, and the curve object '<object> DM Path'.
"""
import hashlib
import json
import os
import tempfile
import time

import bpy
import numpy as np

from .. import core
from . import worker

ROOT_PACKAGE = __name__.rsplit(".", 2)[0]     # "bl_ext.<repo>.domain_mapper" when installed

SPHERE_KEY = "DM Sphere"
MORPH_PREFIX = "DM Morph:"
SPHERE_SUFFIX = " sphere"   # second key of the two-step morph A -> sphere -> B
UV_NAME = "DM Atlas"
PART_ATTR = "dm_part"
PATH_SUFFIX = " DM Path"
LANDMARK_GROUP = "DM Landmark"
PART_COLORS = ((0.85, 0.15, 0.15), (0.15, 0.35, 0.9), (0.95, 0.65, 0.05), (0.1, 0.6, 0.25))

DEFAULT_OPTIONS = {"axis": "AUTO", "pole_source": "AUTO", "pole_group": "", "cap_layers": 3,
                   "area_ratio": 1.0, "relax": True, "interior": False, "tet_edge_length": 0.05}

_MEMORY = {}          # cache key -> result dict (this session)
_MEMORY_MAX = 8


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


# -- options ----------------------------------------------------------------------------------

def normalize_options(options=None):
    o = dict(DEFAULT_OPTIONS)
    o.update({k: v for k, v in (options or {}).items() if k in DEFAULT_OPTIONS})
    o["cap_layers"] = int(o["cap_layers"])
    o["area_ratio"] = float(o["area_ratio"])
    o["relax"] = bool(o["relax"])
    o["interior"] = bool(o["interior"])
    o["tet_edge_length"] = float(o["tet_edge_length"])
    return o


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


def core_surface_options(obj, options, arrays):
    o = normalize_options(options)
    axis = None if o["axis"] == "AUTO" else o["axis"].lower()
    return {"axis": axis, "poles": pole_vertices(obj, o, arrays), "cap_layers": o["cap_layers"],
            "area_ratio": o["area_ratio"], "relax": o["relax"]}


def job_args(obj, options, arrays=None, surface=None):
    """Arguments of worker.compute('map', ...) for `obj` (arrays are taken now, on the main thread)."""
    arrays = arrays or MeshArrays(obj)
    o = normalize_options(options)
    opts = core_surface_options(obj, o, arrays)
    if o["interior"]:
        opts.update(interior=True, tet_edge_length=o["tet_edge_length"])
    return arrays, {"vertices": arrays.vertices, "triangles": arrays.triangles, "options": opts,
                    "surface": surface}


def compute_map(obj, options, arrays=None, progress=None, surface=None):
    """Run the core synchronously. Returns (arrays, result dict with 'surface', 'domain')."""
    arrays, args = job_args(obj, options, arrays, surface)
    try:
        res = worker.compute(core, "map", args, progress=progress)
    except (core.MeshError, ValueError, RuntimeError, ImportError) as e:
        raise MapError(str(e)) from None
    return arrays, res


# -- writers ----------------------------------------------------------------------------------

class _ObjectMode:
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


def corner_uvs(arrays, sm):
    """Per-loop UVs (n_loops, 2) in [0, 1] from the core's per-corner atlas, and the per-corner
    values used (m, 3, 2).

    The core gives uv per triangle corner. Loops shared by the triangles of one polygon (quads,
    ngons) must get one value. Where the seam (the path) or a pole falls inside a polygon, its
    triangles disagree: each triangle is shifted by a whole period in u to agree with the
    polygon's first triangle, the polygon as a whole takes the period shift that keeps it most
    inside [0, 1], and a loop shared by several triangles takes their mean (this is where pole
    corners, which take the mean theta of their triangle, are reconciled). Seams can only be
    marked on real mesh edges, so a polygon crossed by the path (the path runs along a quad's
    diagonal) cannot be split: what still sticks out of [0, 1] is clamped onto the seam line
    (counted in the report as 'uv_clamped_loops'). Triangle meshes are written exactly.
    """
    T, L, P = arrays.triangles, arrays.loops, arrays.tri_polygon
    m = len(T)
    if sm.triangles.shape != (m, 3) or sm.uv.shape != (m, 3, 2):
        raise MapError(f"core returned {len(sm.triangles)} triangles for {m} input triangles")
    vm = np.asarray(sm.vertex_map if sm.vertex_map is not None else np.arange(len(arrays.vertices)))
    Tw = vm[T]
    match = Tw[:, :, None] == np.asarray(sm.triangles)[:, None, :]
    if not match.any(axis=2).all():
        raise MapError("core triangles do not correspond to the input triangles")
    j = match.argmax(axis=2)
    uvc = np.asarray(sm.uv, dtype=np.float64)[np.arange(m)[:, None], j].copy()   # (m,3,2)
    first = np.full(arrays.n_polygons, m, dtype=np.int64)
    np.minimum.at(first, P, np.arange(m))
    mu = uvc[:, :, 0].mean(axis=1)
    off = np.round(mu - mu[first[P]])
    uvc[:, :, 0] -= off[:, None]
    lo = np.full(arrays.n_polygons, np.inf)
    hi = np.full(arrays.n_polygons, -np.inf)
    np.minimum.at(lo, P, uvc[:, :, 0].min(axis=1))
    np.maximum.at(hi, P, uvc[:, :, 0].max(axis=1))
    best, shift = None, np.zeros(arrays.n_polygons)
    for sft in (0.0, -1.0, 1.0):
        over = np.maximum(0.0, -(lo + sft)) + np.maximum(0.0, hi + sft - 1.0)
        if best is None:
            best = over
        else:
            better = over < best - 1e-12
            shift[better], best = sft, np.where(better, over, best)
    uvc[:, :, 0] += shift[P][:, None]
    acc = np.zeros((arrays.n_loops, 2))
    cnt = np.zeros(arrays.n_loops)
    np.add.at(acc, L.ravel(), uvc.reshape(-1, 2))
    np.add.at(cnt, L.ravel(), 1.0)
    acc[cnt > 0] /= cnt[cnt > 0, None]
    out = np.clip(acc, 0.0, 1.0)
    corner_uvs.clamped = int((np.abs(out - acc) > 1e-9).any(axis=1).sum())
    return out, uvc


def polygon_labels(arrays, sm):
    first = np.full(arrays.n_polygons, len(arrays.triangles), dtype=np.int64)
    np.minimum.at(first, arrays.tri_polygon, np.arange(len(arrays.triangles)))
    return np.asarray(sm.labels, dtype=np.int32)[first]


def path_edge_mask(arrays, sm):
    vm = np.asarray(sm.vertex_map if sm.vertex_map is not None else np.arange(len(arrays.vertices)))
    path = np.asarray(sm.path, dtype=np.int64)
    n = int(max(vm.max(), path.max())) + 1
    pe = np.sort(np.stack([path[:-1], path[1:]], axis=1), axis=1)
    ew = np.sort(vm[arrays.edges], axis=1)
    return np.isin(ew[:, 0] * n + ew[:, 1], pe[:, 0] * n + pe[:, 1])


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
    kb.relative_key = basis
    kb.data.foreach_set("co", co.ravel())
    obj.data.update()
    return kb


def write_map(obj, arrays, result, options):
    """Write 'DM Sphere', 'DM Atlas', 'dm_part' and the path seams; store the mapping."""
    sm = result["surface"]
    me = obj.data
    vm = np.asarray(sm.vertex_map if sm.vertex_map is not None else np.arange(len(arrays.vertices)))
    # compute and check everything first
    sphere = np.asarray(sm.sphere, dtype=np.float64)[vm]
    if sphere.shape != arrays.vertices.shape or not np.isfinite(sphere).all():
        raise MapError("core returned an invalid sphere image")
    loop_uv, _ = corner_uvs(arrays, sm)
    result["uv_clamped_loops"] = corner_uvs.clamped
    if not np.isfinite(loop_uv).all():
        raise MapError("core returned invalid atlas coordinates")
    labels = polygon_labels(arrays, sm)
    seams = path_edge_mask(arrays, sm)
    if me.uv_layers.get(UV_NAME) is None and len(me.uv_layers) >= 8:
        raise MapError("the mesh already has 8 UV maps (Blender's limit); remove one for 'DM Atlas'")
    if len(me.vertices) != len(arrays.vertices):
        raise MapError("the mesh changed while mapping; run Map again")
    if me.shape_keys is not None and me.shape_keys.reference_key.name == SPHERE_KEY:
        raise MapError(f"the reference (basis) shape key is named {SPHERE_KEY!r}; rename it first")
    # write
    with _ObjectMode(obj):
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
        me.update()
    store_mapping(obj, arrays, result, options)
    return report_of(obj)


# -- the stored mapping -----------------------------------------------------------------------

def cache_dir():
    try:
        return bpy.utils.extension_path_user(ROOT_PACKAGE, path="cache", create=True)
    except (ValueError, AttributeError):  # not running as an installed extension (tests)
        d = os.path.join(tempfile.gettempdir(), "domain_mapper_cache")
        os.makedirs(d, exist_ok=True)
        return d


def cache_key(arrays, options):
    o = normalize_options(options)
    h = hashlib.sha1(arrays.digest().encode())
    h.update(json.dumps(o, sort_keys=True).encode())
    return h.hexdigest()[:24]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist() if x.size <= 64 else f"array{x.shape}"
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, (int, float, str, bool)) or x is None:
        return x
    return str(x)


def _save_npz(path, result):
    arrays, meta = {}, {"classes": {}}
    for part in ("surface", "domain"):
        obj = result.get(part)
        if obj is None:
            continue
        meta["classes"][part] = type(obj).__name__
        meta[part] = {}
        for k, v in vars(obj).items():
            if k == "surface":
                continue
            if isinstance(v, np.ndarray) and v.dtype != object:
                arrays[f"{part}.{k}"] = v
            elif isinstance(v, (int, float, str, bool, dict, list, tuple, np.generic)) or v is None:
                meta[part][k] = _jsonable(v)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _load_npz(path):
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        out = {"surface": None, "domain": None}
        for part, cname in meta["classes"].items():
            cls = getattr(core, cname)
            state = {k: v for k, v in meta.get(part, {}).items() if not k.startswith("_")}
            for k in z.files:
                if k.startswith(part + "."):
                    state[k[len(part) + 1:]] = z[k]
            out[part] = worker.rebuild(cls, state)
    if out["domain"] is not None:
        out["domain"].__dict__["surface"] = out["surface"]
        out["domain"].to_ball(np.asarray(out["surface"].vertices[:1]))  # must be usable
    return out


def store_mapping(obj, arrays, result, options):
    o = normalize_options(options)
    key = cache_key(arrays, o)
    _MEMORY[key] = result
    while len(_MEMORY) > _MEMORY_MAX:
        _MEMORY.pop(next(iter(_MEMORY)))
    path = os.path.join(cache_dir(), key + ".npz")
    try:
        _save_npz(path, result)
        _prune_cache(cache_dir())
    except Exception as e:  # the cache is an optimisation; report but continue
        print(f"Domain Mapper: could not write the cache {path}: {e}")
    sm, dm = result["surface"], result.get("domain")
    rep = {"surface": _jsonable(getattr(sm, "report", {}) or {}),
           "domain": _jsonable(getattr(dm, "report", {}) or {}) if dm is not None else None,
           "seconds": float(result.get("seconds", 0.0)),
           "uv_clamped_loops": int(result.get("uv_clamped_loops", 0)),
           "vertices": int(len(arrays.vertices)), "triangles": int(len(arrays.triangles))}
    obj["dm_options"] = json.dumps(o)
    obj["dm_cache_key"] = key
    obj["dm_report"] = json.dumps(rep)
    return key


def _prune_cache(d, keep=64):
    """Keep the newest `keep` mappings in the cache folder."""
    files = [os.path.join(d, f) for f in os.listdir(d) if f.endswith(".npz")]
    if len(files) > keep:
        files.sort(key=os.path.getmtime)
        for f in files[:-keep]:
            try:
                os.remove(f)
            except OSError:
                pass


def stored_options(obj):
    try:
        return normalize_options(json.loads(obj.get("dm_options", "{}")))
    except (TypeError, ValueError):
        return normalize_options()


def report_of(obj):
    try:
        return json.loads(obj.get("dm_report", "null"))
    except (TypeError, ValueError):
        return None


def get_mapping(obj, need_domain=False, options=None, progress=None):
    """The mapping of `obj` for its current mesh: from memory, the .npz cache, or recomputed
    (transparently, with the options of the last Map). Does not write anything on the mesh."""
    arrays = MeshArrays(obj)
    o = normalize_options(options if options is not None else stored_options(obj))
    cands = [dict(o, interior=True)] if need_domain else [o, dict(o, interior=True)]
    for c in cands:
        key = cache_key(arrays, c)
        res = _MEMORY.get(key)
        if res is None:
            path = os.path.join(cache_dir(), key + ".npz")
            if os.path.exists(path):
                try:
                    res = _load_npz(path)
                    _MEMORY[key] = res
                except Exception as e:
                    print(f"Domain Mapper: cache {path} unusable ({e}); recomputing")
                    res = None
        if res is not None and (res.get("domain") is not None or not need_domain):
            return arrays, res
    # recompute; reuse a cached surface map for the interior
    surf = None
    if need_domain:
        k0 = cache_key(arrays, dict(o, interior=False))
        if k0 in _MEMORY:
            surf = _MEMORY[k0]["surface"]
    c = cands[0]
    arrays, res = compute_map(obj, c, arrays=arrays, progress=progress, surface=surf)
    key = cache_key(arrays, c)
    _MEMORY[key] = res
    try:
        _save_npz(os.path.join(cache_dir(), key + ".npz"), res)
    except Exception as e:
        print(f"Domain Mapper: could not write the cache: {e}")
    return arrays, res


def map_object(obj, options=None, progress=None):
    """Map `obj` (synchronously) and write its outputs. Returns the report dict."""
    o = normalize_options(options)
    arrays, res = compute_map(obj, o, progress=progress)
    return write_map(obj, arrays, res, o)


class MapTask:
    """The background Map, as used by the modal operator (and drivable without a window):

        task = MapTask(obj, options)          # takes the mesh arrays now, starts the worker
        stage, fraction, done = task.step()   # non-blocking, call from a timer
        report = task.finish()                # writes the outputs (main thread) or raises MapError
        task.cancel()                         # ends the worker; the object is untouched
    """

    def __init__(self, obj, options=None):
        from . import jobs
        self.obj_name = obj.name
        self.options = normalize_options(options)
        self.arrays, args = job_args(obj, self.options)
        self.digest = self.arrays.digest()
        self.job = jobs.start("map", args, core_module=core)
        self.stage, self.fraction, self.done, self.payload = "starting", 0.0, False, None

    def step(self):
        self.stage, self.fraction, self.done, self.payload = self.job.poll()
        return self.stage, self.fraction, self.done

    def cancel(self):
        self.job.cancel()

    def finish(self):
        from . import jobs
        if not self.done:
            raise MapError("the job is still running")
        if isinstance(self.payload, jobs.JobError):
            raise MapError(f"Domain mapping failed: {self.payload.message}")
        obj = bpy.data.objects.get(self.obj_name)
        if obj is None or obj.type != 'MESH' or MeshArrays(obj).digest() != self.digest:
            raise MapError("the mesh changed while mapping; nothing was written. Run Map again")
        return obj, write_map(obj, self.arrays, self.payload, self.options)


# -- path planning ----------------------------------------------------------------------------

def plan_path(obj, start, end, samples=200, progress=None):
    """Create/replace the curve object '<obj> DM Path' (child of obj, in its object space)
    from core DomainMap.plan_path. start/end are in obj's object space."""
    arrays, res = get_mapping(obj, need_domain=True, progress=progress)
    dm = res["domain"]
    try:
        path = dm.plan_path(np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64),
                            samples=int(samples))
    except (core.MeshError, ValueError, RuntimeError) as e:
        raise MapError(f"path planning failed: {e}") from None
    pts = np.asarray(path.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.isfinite(pts).all():
        raise MapError("path planning returned no usable points")
    clearance = np.asarray(getattr(path, "clearance", np.zeros(len(pts))), dtype=np.float64)
    curvature = np.asarray(getattr(path, "curvature", np.zeros(len(pts))), dtype=np.float64)
    length = float(getattr(path, "length", np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()))
    name = obj.name + PATH_SUFFIX
    cob = bpy.data.objects.get(name)
    if cob is not None and cob.get("dm_path_of") is None:
        raise MapError(f"an object named {name!r} exists and is not a Domain Mapper path")
    cu = bpy.data.curves.new(name, 'CURVE')
    cu.dimensions = '3D'
    sp = cu.splines.new('POLY')
    sp.points.add(len(pts) - 1)
    co4 = np.concatenate([pts, np.ones((len(pts), 1))], axis=1).astype(np.float32)
    sp.points.foreach_set("co", co4.ravel())
    cu.use_path = True
    cu.path_duration = max(1, len(pts))
    cu["dm_clearance"] = clearance.tolist()
    cu["dm_curvature"] = curvature.tolist()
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
                                        "min_clearance": float(clearance.min()) if clearance.size else 0.0,
                                        "max_curvature": float(curvature.max()) if curvature.size else 0.0})
    return cob


def world_to_object(obj, p):
    from mathutils import Vector
    return tuple(obj.matrix_world.inverted() @ Vector(p))


# -- animation --------------------------------------------------------------------------------

def _remove_fcurves(id_data, data_path):
    ad = id_data.animation_data
    if ad is None or ad.action is None:
        return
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
    for fcs in bags:
        for fc in [f for f in fcs if f.data_path == data_path]:
            fcs.remove(fc)


def _key_value(key, kb, frames_values):
    dp = f'key_blocks["{kb.name}"].value'
    _remove_fcurves(key, dp)
    for f, v in frames_values:
        kb.value = v
        kb.keyframe_insert("value", frame=f)


def animate_morph(obj, frame_start=1, frame_end=100, target="", two_step=False, carried=True):
    """Keyframe 'DM Sphere' 0 -> 1 -> 0 over the range, or with `target` the key
    'DM Morph:<target>' 0 -> 1 -> 0, or with two_step A -> sphere -> B -> sphere -> A."""
    key = obj.data.shape_keys if obj.type == 'MESH' else None
    if key is None:
        raise MapError(f"{obj.name!r} has no shape keys; run Map first")
    kbs = key.key_blocks
    s, e = int(frame_start), int(frame_end)
    if e <= s:
        raise MapError(f"frame range {s}..{e} is empty")
    mid = (s + e) // 2
    sph = kbs.get(SPHERE_KEY)
    mk = kbs.get(MORPH_PREFIX + target) if target else None
    if target and mk is None:
        raise MapError(f"no shape key {MORPH_PREFIX + target!r}; run Morph to Target first")
    if not target and sph is None:
        raise MapError(f"no shape key {SPHERE_KEY!r}; run Map first")
    if two_step:
        mid_kb = kbs.get(MORPH_PREFIX + target + SPHERE_SUFFIX) if target else None
        mid_kb = mid_kb or sph
        if mid_kb is None or mk is None:
            raise MapError("the two-step morph needs a target and its keys; run Morph to Target "
                           "with 'Two-step' first")
        q1, q3 = s + (mid - s) // 2, mid + (e - mid) // 2
        # A -> sphere -> B -> sphere -> A
        _key_value(key, mid_kb, [(s, 0.0), (q1, 1.0), (mid, 0.0), (q3, 1.0), (e, 0.0)])
        _key_value(key, mk, [(s, 0.0), (q1, 0.0), (mid, 1.0), (q3, 0.0), (e, 0.0)])
    else:
        kb = mk if target else sph
        _key_value(key, kb, [(s, 0.0), (mid, 1.0), (e, 0.0)])
    done = [obj.name]
    if carried and not target:
        for o in bpy.data.objects:
            if o.get("dm_carried_by") == obj.name and o.type == 'MESH' and o.data.shape_keys:
                ckb = o.data.shape_keys.key_blocks.get(SPHERE_KEY)
                if ckb is not None:
                    _key_value(o.data.shape_keys, ckb, [(s, 0.0), (mid, 1.0), (e, 0.0)])
                    done.append(o.name)
    return done


# -- morph between objects --------------------------------------------------------------------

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


def morph_to_target(obj, target, two_step=False, use_landmarks=True, space='OBJECT', progress=None):
    """Shape key 'DM Morph:<target>' on obj: each vertex moves onto the target surface through
    the common sphere (core.morph). With two_step also 'DM Morph:<target> sphere' for
    A -> sphere -> B.

    Where the keys land (all in obj's object space):
      - 'DM Morph:<target> sphere' is always obj's own sphere image, identical to its 'DM Sphere'
        key: A -> sphere is a pure radial puff-up of A, with no rotation.
      - space='OBJECT' ('Shape', default): the target's object-space shape brought rigidly into A's
        sphere frame, p -> c_A + R^T (p - c_B) (core.morph.to_source_frame; R the alignment
        rotation, c_A, c_B the sphere centres). B appears at its own size, where A is, centred
        like A's sphere, with its poles / theta = 0 meridian on A's; sphere -> B then moves each
        vertex nearly radially (no rotation swing).
      - space='WORLD' ('In Place'): the target surface where the target stands in the scene. The
        intermediate sphere stays A's own sphere, so the travel and turn to the target's place
        happen in the sphere -> B half.
    Either way the key is the target surface up to a rigid motion: in 'OBJECT' space,
    c_B + R (key - c_A) lies exactly on the target's object-space surface."""
    if not hasattr(core, "morph_targets"):
        raise MapError("this build of the core has no morph_targets")
    if target is None or target.type != 'MESH':
        raise MapError("the morph target must be a mesh object")
    if target == obj:
        raise MapError("the morph target must be another object")
    if space not in ('OBJECT', 'WORLD'):
        raise MapError(f"unknown space {space!r}: use 'OBJECT' or 'WORLD'")
    try:
        sa, ra = get_mapping(obj, progress=progress)
    except MapError as e:
        raise MapError(f"{obj.name!r}: {e}") from None
    try:
        sb, rb = get_mapping(target, progress=progress)
    except MapError as e:
        raise MapError(f"target {target.name!r}: {e}") from None
    A, B = ra["surface"], rb["surface"]
    lm = landmark_pairs(obj, target) if use_landmarks else None
    if lm:
        vma = np.asarray(A.vertex_map if A.vertex_map is not None else np.arange(len(sa.vertices)))
        vmb = np.asarray(B.vertex_map if B.vertex_map is not None else np.arange(len(sb.vertices)))
        lm = [(int(vma[i]), int(vmb[j])) for i, j in lm]
    try:
        from ..core import morph as core_morph
        mr = core_morph.morph(A, B, align="poles", landmarks=lm or None, report=False)
    except (core.MeshError, ValueError, RuntimeError) as e:
        raise MapError(f"morph failed: {e}") from None
    if space == 'WORLD':
        M = np.array(obj.matrix_world.inverted() @ target.matrix_world)
        pts = np.asarray(mr.points, dtype=np.float64) @ M[:3, :3].T + M[:3, 3]
    else:
        pts = core_morph.to_source_frame(mr.points, mr.rotation, A, B)
    vm = np.asarray(A.vertex_map if A.vertex_map is not None else np.arange(len(sa.vertices)))
    co = np.asarray(pts, dtype=np.float64)[vm]
    mid = np.asarray(A.sphere, dtype=np.float64)[vm] if two_step else None
    for arr in (co, mid):
        if arr is not None and (arr.shape != sa.vertices.shape or not np.isfinite(arr).all()):
            raise MapError("core returned invalid morph targets")
    with _ObjectMode(obj):
        kb = write_shape_key(obj, MORPH_PREFIX + target.name, co)
        if mid is not None:
            write_shape_key(obj, MORPH_PREFIX + target.name + SPHERE_SUFFIX, mid)
    return kb


def carry_objects(domain_obj, objects):
    """Objects inside the domain follow its volumetric map: each gets its own 'DM Sphere' key
    with its vertices sent through DomainMap.to_ball (in the domain's object space)."""
    objects = [o for o in objects if o.type == 'MESH' and o != domain_obj and len(o.data.vertices)]
    if not objects:
        return []
    arrays, res = get_mapping(domain_obj, need_domain=True)
    dm = res["domain"]
    Minv = np.array(domain_obj.matrix_world.inverted())
    todo = []
    for o in objects:
        n = len(o.data.vertices)
        V = np.empty(3 * n, dtype=np.float32)
        o.data.vertices.foreach_get("co", V)
        V = V.reshape(-1, 3).astype(np.float64)
        M = Minv @ np.array(o.matrix_world)                 # object -> domain space
        P = V @ M[:3, :3].T + M[:3, 3]
        try:
            Q = np.asarray(dm.to_ball(P), dtype=np.float64)
        except (ValueError, RuntimeError) as e:
            raise MapError(f"{o.name!r}: {e}") from None
        if Q.shape != P.shape or not np.isfinite(Q).all():
            raise MapError(f"{o.name!r} is not inside {domain_obj.name!r}: carry only objects inside the domain")
        Mi = np.linalg.inv(M)
        todo.append((o, Q @ Mi[:3, :3].T + Mi[:3, 3]))
    for o, co in todo:
        with _ObjectMode(o):
            write_shape_key(o, SPHERE_KEY, co)
        o["dm_carried_by"] = domain_obj.name
    return [o.name for o, _ in todo]


# -- atlas export -----------------------------------------------------------------------------

def atlas_segments(obj):
    """Triangle edges of the 'DM Atlas' layout as (k,2,2) uv segments and their part (k,)."""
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


def export_atlas(obj, filepath, size=1024):
    """Write the phi-theta atlas (u = theta/2pi horizontal, v = phi/pi up) as SVG or PNG,
    triangle edges colored by part (south cap, north cap, path peel, shell)."""
    seg, slab, tri_uv, tlab = atlas_segments(obj)
    filepath = bpy.path.abspath(filepath)
    ext = os.path.splitext(filepath)[1].lower()
    if ext not in (".svg", ".png"):
        raise MapError(f"atlas file must end in .svg or .png, got {filepath!r}")
    d = os.path.dirname(filepath)
    if d:
        os.makedirs(d, exist_ok=True)
    W, H = int(size), int(size) // 2
    if ext == ".svg":
        _write_svg(filepath, seg, slab, W, H)
    else:
        _write_png(filepath, seg, slab, W, H)
    return filepath


def _write_svg(path, seg, lab, W, H):
    pad = 10
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W + 2 * pad}" height="{H + 2 * pad}" '
           f'viewBox="{-pad} {-pad} {W + 2 * pad} {H + 2 * pad}">',
           '<rect x="0" y="0" width="%d" height="%d" fill="white" stroke="black" stroke-width="1"/>' % (W, H)]
    from ..core import PART_NAMES
    for k, (r, g, b) in enumerate(PART_COLORS):
        sel = seg[lab == k]
        if not len(sel):
            continue
        x = sel[:, :, 0] * W
        y = (1.0 - sel[:, :, 1]) * H
        dpath = " ".join(f"M{a:.2f} {b_:.2f}L{c:.2f} {e:.2f}" for a, b_, c, e in
                         zip(x[:, 0], y[:, 0], x[:, 1], y[:, 1]))
        col = "#%02x%02x%02x" % (int(r * 255), int(g * 255), int(b * 255))
        out.append(f'<path class="part{k}" data-part="{PART_NAMES[k]}" d="{dpath}" fill="none" '
                   f'stroke="{col}" stroke-width="0.6"/>')
    out.append("</svg>")
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(out))


def _write_png(path, seg, lab, W, H):
    img = np.ones((H, W, 4), dtype=np.float32)
    p0 = seg[:, 0] * [W - 1, H - 1]
    p1 = seg[:, 1] * [W - 1, H - 1]
    n = np.ceil(np.abs(p1 - p0).max(axis=1)).astype(np.int64) + 1
    idx = np.repeat(np.arange(len(seg)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = (np.arange(n.sum()) - start) / np.maximum(np.repeat(n, n) - 1, 1)
    pts = p0[idx] + (p1[idx] - p0[idx]) * t[:, None]
    x = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, W - 1)
    y = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, H - 1)
    cols = np.asarray(PART_COLORS, dtype=np.float32)[np.clip(lab[idx], 0, 3)]
    img[y, x, :3] = cols          # row 0 is the bottom in Blender images: v up
    name = "DM Atlas Export"
    im = bpy.data.images.get(name)
    if im is not None:
        bpy.data.images.remove(im)
    im = bpy.data.images.new(name, W, H, alpha=True)
    im.pixels.foreach_set(img.ravel())
    im.filepath_raw = path
    im.file_format = 'PNG'
    im.save()
    bpy.data.images.remove(im)
