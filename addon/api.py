"""Plain Python API of the add-on: the public actions. The operators call these thinly; scripts
can call them too.

Everything works on the object's own mesh data in object space (modifiers are not applied).
Every action computes and checks all outputs first and writes only after success, so a failure
leaves the object exactly as it was. Re-running replaces only the add-on's own outputs:
shape keys 'DM Sphere' / 'DM Morph:<target>', the UV map 'DM Atlas', the face attribute
'dm_part', the seams it set itself, and the curve object '<object> DM Path'.
Mesh <-> arrays and the writers live in mesh_data.py, the mapping cache in cache.py.
"""
import copy
import hashlib
import os

import bpy
import numpy as np

from .. import core
from . import atlas_export, worker
# names the operators, panel and scripts reach through api besides the actions in __all__
from .cache import (_MEMORY, cache_dir, cache_key, changed_since, clear, compute_map,  # noqa: F401
                    core_surface_options, get_mapping, job_args, mesh_users, normalize_options,
                    record_mesh, report_of, stored_options, store_mapping)
from .mesh_data import (MORPH_PREFIX, PATH_SUFFIX, SPHERE_KEY, SPHERE_SUFFIX, UV_NAME,  # noqa: F401
                        MapError, MeshArrays, ObjectMode, atlas_segments, clear_own_keyframes,
                        corner_uvs, key_value, landmark_pairs, path_edge_mask, vertex_map,
                        world_to_object, write_map_outputs, write_overlay_object, write_path_curve,
                        write_shape_key)

__all__ = ["map_object", "write_map", "plan_path", "animate_morph", "morph_to_target",
           "morph_exact", "carry_objects", "export_atlas", "MapTask", "ExactTask", "MapError"]

# ends of a path closer than this fraction of the object's size are one point
COINCIDENT_ENDS = 1e-4
# a smooth path longer than the raw one by more than this factor is an excursion: the raw is kept
SMOOTH_LENGTH_FACTOR = 1.25


def check_unchanged(obj):
    """MapError when obj's mesh changed since its outputs were written (they no longer fit)."""
    if obj.mode == 'EDIT':
        obj.update_from_editmode()
    msg = changed_since(obj)
    if msg:
        raise MapError(f"{obj.name!r}: {msg}")


def write_map(obj, arrays, result, options):
    """Write 'DM Sphere', 'DM Atlas', 'dm_part' and the seams; store the mapping.

    Parameters
    ----------
    obj : bpy.types.Object
        The mesh object mapped.
    arrays : MeshArrays
        Its mesh as the core saw it (taken before the run).
    result : dict
        The core's result: 'surface' (SurfaceMap), 'domain' (DomainMap or None), 'seconds'.
    options : dict
        The map options used (stored with the mapping).

    Returns
    -------
    dict
        The stored report (also in obj['dm_report']).

    Raises
    ------
    MapError
        An interior map that is not valid (inverted tets left), or outputs that do not fit:
        nothing is written.
    """
    dm = result.get("domain")
    if dm is not None and not dm.report.get("valid", False):
        r = dm.report
        raise MapError(f"Interior map is not valid: {r.get('inverted_final', '?')} of "
                       f"{r.get('tets', '?')} tets inverted, {r.get('boundary_flipped', '?')} "
                       "boundary triangles flipped on the sphere; nothing was written. Try another "
                       "Tet Size")
    write_map_outputs(obj, arrays, result)
    store_mapping(obj, arrays, result, options)
    return report_of(obj)


def map_object(obj, options=None, progress=None):
    """Map `obj` synchronously and write its outputs (see write_map).

    Parameters
    ----------
    obj : bpy.types.Object
        A closed genus-0 mesh object (its own mesh data, object space, modifiers not applied).
    options : dict, optional
        Map options (keys of cache.DEFAULT_OPTIONS: axis, pole_source, cap_layers, relax,
        relax_time, interior, tet_edge_length, time_budget, ...); missing keys take defaults.
    progress : callable, optional
        progress(stage, fraction) while the core runs.

    Returns
    -------
    dict
        The stored report: 'surface' and 'domain' reports, 'seconds', counts.

    Raises
    ------
    MapError
        Bad input (open, not genus 0, ...) or a failed step; the object stays as it was.
    """
    o = normalize_options(options)
    arrays, res = compute_map(obj, o, progress=progress)
    return write_map(obj, arrays, res, o)


class _WorkerTask:
    """A core job in a worker process: step() polls it, cancel() ends it, _result() is the
    payload once it is done (a worker failure becomes a MapError naming `what`)."""
    what = "the job"

    def _start(self, kind, args):
        from . import jobs
        self.job = jobs.start(kind, args, core_module=core)
        self.stage, self.fraction, self.done, self.payload = "starting", 0.0, False, None

    def step(self):
        self.stage, self.fraction, self.done, self.payload = self.job.poll()
        return self.stage, self.fraction, self.done

    def cancel(self):
        self.job.cancel()

    def _result(self):
        from . import jobs
        if not self.done:
            raise MapError("the job is still running")
        if isinstance(self.payload, jobs.JobError):
            raise MapError(f"{self.what} failed: {self.payload.message}")
        return self.payload


class MapTask(_WorkerTask):
    """The background Map, as used by the modal operator (and drivable without a window):

        task = MapTask(obj, options)          # takes the mesh arrays now, starts the worker
        stage, fraction, done = task.step()   # non-blocking, call from a timer
        report = task.finish()                # writes the outputs (main thread) or raises MapError
        task.cancel()                         # ends the worker; the object is untouched
    """

    def __init__(self, obj, options=None):
        self.obj_name, self.uid = obj.name, object_uid(obj)
        self.options = normalize_options(options)
        self.arrays, args = job_args(obj, self.options)
        self.digest = self.arrays.digest()
        self._start("map", args)

    what = "Domain mapping"

    def finish(self):
        payload = self._result()
        obj = find_object(self.uid, self.obj_name)
        if obj is None or obj.type != 'MESH' or MeshArrays(obj).digest() != self.digest:
            raise MapError("the mesh changed while mapping; nothing was written. Run Map again")
        return obj, write_map(obj, self.arrays, payload, self.options)


def object_uid(obj):
    """An id of obj that survives a rename: Blender's per-object uid, else its name."""
    return getattr(obj, "session_uid", None) or obj.name


def find_object(uid, name):
    """The object of object_uid() `uid` (renamed or not), else the one called `name`."""
    for o in bpy.data.objects:
        if object_uid(o) == uid:
            return o
    return bpy.data.objects.get(name)


# -- path planning ----------------------------------------------------------------------------

def plan_path(obj, start, end, samples=200, progress=None, smooth=True):
    """Create or replace the curve object '<obj> DM Path' (child of obj, in its object space):
    the image of the straight ball segment between the ends' images (core DomainMap.plan_path).

    Parameters
    ----------
    obj : bpy.types.Object
        The domain (its interior map is computed if missing).
    start, end : sequence of 3 floats
        The ends in obj's object space.
    samples : int
        Points along the path.
    progress : callable, optional
        progress(stage, fraction) while a missing mapping is computed.
    smooth : bool
        The smooth path (a spline checked to stay inside); a smooth path longer than
        SMOOTH_LENGTH_FACTOR times the raw one (an excursion) gives way to the raw path.

    Returns
    -------
    bpy.types.Object
        The curve object; its report is in obj['dm_path_report'].

    Raises
    ------
    MapError
        Ends that coincide (relative to the object's size) or lie outside the solid (the
        message quotes world coordinates), a mesh changed since Map, or a failed plan.
    """
    check_unchanged(obj)
    start, end = (np.asarray(p, dtype=np.float64).reshape(3) for p in (start, end))
    box = np.array(obj.bound_box, dtype=np.float64)
    if np.linalg.norm(end - start) <= COINCIDENT_ENDS * np.linalg.norm(box.max(0) - box.min(0)):
        raise MapError(f"the path's start and end coincide at {_world(obj, start)}: set the "
                       "panel's Start and End Empties (with neither, both ends are the 3D cursor)")
    arrays, res = _domain_mapping(obj, start, progress)
    dm = res["domain"]
    for name, p in (("start", start), ("end", end)):
        if not np.isfinite(dm.to_ball(p[None])).all():
            raise MapError(f"the path's {name} {_world(obj, p)} is outside {obj.name!r} (not "
                           "inside its solid)")
    try:
        path = dm.plan_path(start, end, samples=int(samples), smooth=bool(smooth))
        if path.smooth and path.length > SMOOTH_LENGTH_FACTOR * path.raw_length:
            path = dm.plan_path(start, end, samples=int(samples), smooth=False)
    except (core.MeshError, ValueError, RuntimeError) as e:
        raise MapError(f"path planning failed: {e}") from None
    pts = np.asarray(path.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.isfinite(pts).all():
        raise MapError("path planning returned no usable points")
    return write_path_curve(obj, path, start, end)


def _world(obj, p):
    """Object-space point p as the user sees it: world coordinates, as text."""
    from mathutils import Vector
    w = obj.matrix_world @ Vector(tuple(float(x) for x in p))
    return "(" + ", ".join(f"{round(x, 6) + 0.0:.4g}" for x in w) + ") in world space"


class PartArrays:
    """The triangles `tris` of a MeshArrays as a mesh of their own (its vertices compacted)."""

    def __init__(self, arrays, tris):
        used, T = np.unique(arrays.triangles[tris], return_inverse=True)
        self.vertices, self.triangles = arrays.vertices[used], T.reshape(-1, 3)
        self._digest = hashlib.sha1(arrays.digest().encode() + np.asarray(tris).tobytes()).hexdigest()

    def digest(self):
        return self._digest


def _domain_mapping(obj, start, progress=None):
    """The interior map for a path from `start`: the object's, or with several parts, that of
    the part that holds `start` (core.parts.part_at), cached in memory by part and options."""
    arrays, res = get_mapping(obj, progress=progress)
    if int(res["surface"].report.get("parts", 1)) == 1:
        return get_mapping(obj, need_domain=True, progress=progress)
    _, tris = core.parts.part_at(arrays.vertices, arrays.triangles, start)
    sub = PartArrays(arrays, tris)
    o = dict(stored_options(obj), interior=True, pole_source="AUTO")
    key = cache_key(sub, o)
    if key not in _MEMORY:
        _MEMORY[key] = compute_map(obj, o, arrays=sub, progress=progress)[1]
    return sub, _MEMORY[key]


# -- animation --------------------------------------------------------------------------------

def animate_morph(obj, frame_start=1, frame_end=100, target="", two_step=False, carried=True):
    """Keyframe the morph over the frame range; the keyframes the add-on made on its own keys
    before are replaced (those keys rest at 0), the user's keys keep theirs.

    Parameters
    ----------
    obj : bpy.types.Object
        The mapped (or morphed) mesh object.
    frame_start, frame_end : int
        The range; frame_end > frame_start.
    target : str
        '' keys 'DM Sphere' 0 -> 1 -> 0; a target name keys 'DM Morph:<target>' 0 -> 1 -> 0.
    two_step : bool
        With a target: A -> sphere -> B -> sphere -> A (needs the two-step keys).
    carried : bool
        Without a target, also key the 'DM Sphere' of the objects carried by obj.

    Returns
    -------
    list of str
        The names of the objects keyed.

    Raises
    ------
    MapError
        Missing keys, an empty range, or a mesh changed since Map.
    """
    key = obj.data.shape_keys if obj.type == 'MESH' else None
    if key is None:
        raise MapError(f"{obj.name!r} has no shape keys; run Map first")
    check_unchanged(obj)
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
    mid_kb = (kbs.get(MORPH_PREFIX + target + SPHERE_SUFFIX) if target else None) or sph
    if two_step and (mid_kb is None or mk is None):
        raise MapError("the two-step morph needs a target and its keys; run Morph to Target "
                       "with 'Two-step' first")
    clear_own_keyframes(key)            # the last animation made replaces the one before
    if two_step:
        q1, q3 = s + (mid - s) // 2, mid + (e - mid) // 2
        # A -> sphere -> B -> sphere -> A
        key_value(key, mid_kb, [(s, 0.0), (q1, 1.0), (mid, 0.0), (q3, 1.0), (e, 0.0)])
        key_value(key, mk, [(s, 0.0), (q1, 0.0), (mid, 1.0), (q3, 0.0), (e, 0.0)])
    else:
        kb = mk if target else sph
        key_value(key, kb, [(s, 0.0), (mid, 1.0), (e, 0.0)])
    done = [obj.name]
    if carried and not target:
        for o in bpy.data.objects:
            if o.get("dm_carried_by") == obj.name and o.type == 'MESH' and o.data.shape_keys:
                ckb = o.data.shape_keys.key_blocks.get(SPHERE_KEY)
                if ckb is not None:
                    key_value(o.data.shape_keys, ckb, [(s, 0.0), (mid, 1.0), (e, 0.0)])
                    done.append(o.name)
    return done


# -- morph between objects --------------------------------------------------------------------

def morph_to_target(obj, target, two_step=False, use_landmarks=True, space='OBJECT', progress=None):
    """Shape key 'DM Morph:<target>' on obj: each vertex moves onto the target surface through
    the common sphere (core.morph). With two_step also 'DM Morph:<target> sphere' for
    A -> sphere -> B. New keys start at value 0.

    Parameters
    ----------
    obj, target : bpy.types.Object
        Two different closed genus-0 mesh objects (mapped now if they are not).
    two_step : bool
        Also write the sphere key.
    use_landmarks : bool
        Align with the 'DM Landmark' vertex groups of both objects.
    space : {'OBJECT', 'WORLD'}
        Where the last key lands (see below).
    progress : callable, optional
        progress(stage, fraction) while a missing mapping is computed.

    Returns
    -------
    bpy.types.ShapeKey
        The key 'DM Morph:<target>'.

    Raises
    ------
    MapError
        A bad target, a failed map or morph, or obj's mesh changed since Map.

    The last key is B as B is modelled (all keys in obj's object space):
      - space='OBJECT' ('Shape', default): the target's object-space coordinates, unrotated: the
        key lies exactly on the target's own surface, as if the target's mesh data were obj's.
      - space='WORLD' ('In Place'): the target surface where the target stands in the scene.
      - 'DM Morph:<target> sphere' is obj's own sphere image, identical to its 'DM Sphere' key
        (A -> sphere is a pure radial puff-up of A).
    The alignment rotation between the spheres only decides which point of B each vertex goes
    to, and shows in the in-between frames of sphere -> B; it never turns the end shape."""
    check_unchanged(obj)             # its other outputs would no longer fit the new key
    sa, A, sb, B, lm = _two_maps(obj, target, use_landmarks, space, progress)
    try:
        from ..core import morph as core_morph
        mr = core_morph.morph(A, B, align="poles", landmarks=lm, report=False)
    except (core.MeshError, ValueError, RuntimeError) as e:
        raise MapError(f"morph failed: {e}") from None
    pts = _target_space(obj, target, mr.points, space)
    vm = vertex_map(A, sa)
    co = np.asarray(pts, dtype=np.float64)[vm]
    mid = np.asarray(A.sphere, dtype=np.float64)[vm] if two_step else None
    for arr in (co, mid):
        if arr is not None and (arr.shape != sa.vertices.shape or not np.isfinite(arr).all()):
            raise MapError("core returned invalid morph targets")
    with ObjectMode(obj):
        kb = write_shape_key(obj, MORPH_PREFIX + target.name, co)
        if mid is not None:
            write_shape_key(obj, MORPH_PREFIX + target.name + SPHERE_SUFFIX, mid)
    obj["dm_last_morph"] = target.name       # what the panel's Animate Morph button animates
    if "dm_mesh" not in obj:
        record_mesh(obj, "Morph to Target")
    return kb


def last_morph(obj):
    """(target name, two-step keys present) of the last Morph to Target whose key is still on
    obj, else None."""
    key = obj.data.shape_keys if obj is not None and obj.type == 'MESH' else None
    name = obj.get("dm_last_morph") if key is not None else None
    if not name or key.key_blocks.get(MORPH_PREFIX + name) is None:
        return None
    return name, key.key_blocks.get(MORPH_PREFIX + name + SPHERE_SUFFIX) is not None


def _two_maps(obj, target, use_landmarks, space, progress):
    """Checked arguments and both mappings: (arrays A, map A, arrays B, map B, landmark pairs of
    welded vertices or None)."""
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
    for o, m in ((obj, A), (target, B)):
        parts, loose = int(m.report.get("parts", 1)), int(m.report.get("loose_vertices", 0))
        if parts > 1:
            raise MapError(f"{o.name!r} has {parts} separate parts, each on its own sphere; a morph "
                           "pairs one surface with one: separate the part you want (Edit Mode: "
                           "P > By Loose Parts) and morph that")
        if loose:
            raise MapError(f"{o.name!r} has {loose} loose vertices (in no face); delete them "
                           "(Edit Mode: Mesh > Clean Up > Delete Loose) to morph it")
    if _target_transform(obj, target, space)[2]:
        B = _mirrored(B)
    lm = landmark_pairs(obj, target) if use_landmarks else None
    if lm:
        vma, vmb = vertex_map(A, sa), vertex_map(B, sb)
        lm = [(int(vma[i]), int(vmb[j])) for i, j in lm]
    return sa, A, sb, B, lm or None


MIRROR = np.diag([-1.0, 1.0, 1.0])


def _target_transform(obj, target, space):
    """(3x3 linear part, translation, mirrored) from the target's object space to obj's key
    space. Where the target stands mirrored relative to obj ('WORLD'), the morph lands on the
    target's mirror image (see _mirrored), which this transform turns back: orientation kept."""
    if space != 'WORLD':
        return np.eye(3), np.zeros(3), False
    M = np.array(obj.matrix_world.inverted() @ target.matrix_world)
    L, t = M[:3, :3], M[:3, 3]
    if np.linalg.det(L) < 0:
        return L @ MIRROR, t, True
    return L, t, False


def _mirrored(sm):
    """The surface map of sm's mirror image (x -> -x): its sphere image mirrored too, its
    triangles re-wound so that they face outward."""
    m = copy.copy(sm)
    m.vertices = np.asarray(sm.vertices, dtype=np.float64) @ MIRROR
    m.sphere = np.asarray(sm.sphere, dtype=np.float64) @ MIRROR
    m.center = np.asarray(sm.center, dtype=np.float64) @ MIRROR
    m.triangles = np.asarray(sm.triangles)[:, [0, 2, 1]]
    m.uv = np.asarray(sm.uv)[:, [0, 2, 1]]
    m.theta = np.mod(-np.asarray(sm.theta, dtype=np.float64), 2 * np.pi)
    m.frame = np.asarray(sm.frame, dtype=np.float64) @ MIRROR
    return m


def _target_space(obj, target, P, space):
    """Points P in the target's object space (or its mirror image's, see _target_transform), as
    obj-space key coordinates: unchanged ('OBJECT', B as modelled) or where the target stands
    ('WORLD')."""
    L, t, _ = _target_transform(obj, target, space)
    return np.asarray(P, dtype=np.float64) @ L.T + t


def morph_exact(obj, target, two_step=False, use_landmarks=True, space='OBJECT', progress=None):
    """New object '<obj> to <target>' from the common refinement of both sphere maps
    (core.overlay): its Basis is obj exactly, its key 'DM Morph:<target>' is the target exactly
    (B as modelled: object space, or with space='WORLD' where it stands), with two_step also
    'DM Morph:<target> sphere' (obj's sphere). obj's UV maps, materials, seams, sharp edges and
    flat faces are carried; the target's UV maps come prefixed with its name and its material
    index as the face attribute 'dm_material_b'. obj and target are not changed. An open obj
    stays open (its hole caps are left out); where obj covers a hole of an open target, the key
    lies on the target's cap over it, with 'dm_material_b' -1 and the target's UVs 0 there.

    Parameters
    ----------
    obj, target, two_step, use_landmarks, space, progress
        As for morph_to_target.

    Returns
    -------
    (bpy.types.Object, dict)
        The new object and the overlay report (vertices, triangles, crossings, seconds, ...).

    Raises
    ------
    MapError
        A bad target, a failed map or overlay; nothing is made.
    """
    sa, A, sb, B, lm = _two_maps(obj, target, use_landmarks, space, progress)
    try:
        from ..core.overlay import overlay
        ov = overlay(A, B, align="poles", landmarks=lm, progress=progress)
    except (core.MeshError, ValueError, RuntimeError, MemoryError) as e:
        raise MapError(f"exact morph failed: {e}") from None
    ov = _without_caps_of_a(ov, len(sa.triangles))
    return _write_exact(obj, target, sa, A, sb, B, ov, two_step, space), ov.report


# an overlay's per-vertex fields, compacted with its vertices by _without_caps_of_a
OVERLAY_VERTEX_FIELDS = ("vertices_a", "vertices_b", "bary_a", "bary_b", "vface_a", "vface_b",
                         "directions", "kind", "source")
OVERLAY_FACE_FIELDS = ("face_a", "face_b", "corner_bary_a", "corner_bary_b")


def _without_caps_of_a(ov, m_a):
    """The overlay without its triangles in A's hole caps (A's face ids m_a and up): the new
    object is A exactly, holes and all. Its vertices are compacted."""
    keep = np.asarray(ov.face_a) < m_a
    if keep.all():
        return ov
    used, T = np.unique(np.asarray(ov.triangles)[keep], return_inverse=True)
    out = copy.copy(ov)
    for name in OVERLAY_VERTEX_FIELDS:
        setattr(out, name, np.asarray(getattr(ov, name))[used])
    for name in OVERLAY_FACE_FIELDS:
        setattr(out, name, np.asarray(getattr(ov, name))[keep])
    out.triangles = T.reshape(-1, 3)
    out.report = dict(ov.report, vertices=int(len(used)), triangles=int(keep.sum()),
                      triangles_in_source_holes=int((~keep).sum()))
    return out


def _write_exact(obj, target, sa, A, sb, B, ov, two_step, space):
    keys = [(MORPH_PREFIX + target.name, _target_space(obj, target, ov.vertices_b, space))]
    if two_step:
        sphere = np.asarray(A.center, float) + float(A.radius) * np.asarray(ov.directions)
        keys.insert(0, (MORPH_PREFIX + target.name + SPHERE_SUFFIX, sphere))
    return write_overlay_object(obj, target, sa, A, sb, B, ov, keys)


class ExactTask(_WorkerTask):
    """The exact morph with the overlay in a worker process (the modal operator), like MapTask:
    the maps are taken (or computed) now; step() polls; finish() writes the new object after
    checking that neither mesh changed meanwhile; cancel() ends the worker, nothing is made."""

    def __init__(self, obj, target, two_step=False, use_landmarks=True, space='OBJECT'):
        self.sa, self.A, self.sb, self.B, lm = _two_maps(obj, target, use_landmarks, space, None)
        self.names = (obj.name, target.name)
        self.uids = (object_uid(obj), object_uid(target))
        self.digests = (self.sa.digest(), self.sb.digest())
        self.two_step, self.space = two_step, space
        self._start("overlay", {"map_a": worker.pack(self.A), "map_b": worker.pack(self.B),
                                "landmarks": lm})

    what = "exact morph"

    def finish(self):
        self._result()
        objs = [find_object(u, n) for u, n in zip(self.uids, self.names)]
        if any(o is None or o.type != 'MESH' for o in objs) or \
                tuple(MeshArrays(o).digest() for o in objs) != self.digests:
            raise MapError("a mesh changed during the exact morph; nothing was made. Run it again")
        ov = _without_caps_of_a(self.payload["overlay"], len(self.sa.triangles))
        return _write_exact(objs[0], objs[1], self.sa, self.A, self.sb, self.B, ov, self.two_step,
                            self.space), ov.report


def carry_objects(domain_obj, objects):
    """Objects inside the domain follow its volumetric map: each gets its own 'DM Sphere' key
    with its vertices sent through DomainMap.to_ball (in the domain's object space).

    Parameters
    ----------
    domain_obj : bpy.types.Object
        The domain (its interior map is computed if missing).
    objects : iterable of bpy.types.Object
        Candidates; mesh objects other than the domain are carried.

    Returns
    -------
    list of str
        The names of the objects carried.

    Raises
    ------
    MapError
        An object not inside the domain; no object is changed.
    """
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
        with ObjectMode(o):
            write_shape_key(o, SPHERE_KEY, co)
        o["dm_carried_by"] = domain_obj.name
    return [o.name for o, _ in todo]


# -- atlas export -----------------------------------------------------------------------------

def export_atlas(obj, filepath, size=1024):
    """Write the phi-theta atlas (u = theta/2pi horizontal, v = phi/pi up) as SVG or PNG,
    triangle edges colored by part (south cap, north cap, path peel, shell).

    Parameters
    ----------
    obj : bpy.types.Object
        A mapped mesh object (its 'DM Atlas' UV map); Edit Mode is fine.
    filepath : str
        Ends in .svg or .png; '//' is the folder of the saved .blend file.
    size : int
        Width in pixels (the height is half).

    Returns
    -------
    str
        The absolute path written.

    Raises
    ------
    MapError
        No atlas, a mesh changed since Map, another file type, or '//' in an unsaved file.
    """
    check_unchanged(obj)
    if filepath.startswith("//") and not bpy.data.filepath:
        raise MapError(f"the atlas path {filepath!r} is relative to the .blend file, which is not "
                       "saved yet: save the file or give an absolute path")
    filepath = os.path.abspath(bpy.path.abspath(filepath))
    ext = os.path.splitext(filepath)[1].lower()
    if ext not in (".svg", ".png"):
        raise MapError(f"atlas file must end in .svg or .png, got {filepath!r}")
    seg, slab, tri_uv, tlab = atlas_segments(obj)
    d = os.path.dirname(filepath)
    if d:
        os.makedirs(d, exist_ok=True)
    atlas_export.write_file(filepath, seg, slab, size)
    return filepath
