"""Operators: thin wrappers over api.py. execute() runs synchronously (headless scripts);
invoke() of Map runs the core in a worker process with progress in the status bar, Esc cancels."""
import json
import os

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatVectorProperty, IntProperty, StringProperty

from .. import core
from . import api, jobs, props

RUNNING = {}   # object name -> {"stage", "fraction"} for the panel


def _selected_meshes(context):
    return [o for o in (getattr(context, "selected_objects", None) or ()) if o.type == 'MESH']


def _active_mesh(context):
    """The active object if it is a mesh, else the one selected mesh (an Empty or a camera may
    be active while the mesh is selected), else None."""
    obj = context.active_object
    if obj is not None and obj.type == 'MESH':
        return obj
    sel = _selected_meshes(context)
    return sel[0] if len(sel) == 1 else None


def _no_mesh_message(context):
    act, sel = context.active_object, _selected_meshes(context)
    if act is None:
        return "Select a mesh object"
    if sel:
        return (f"The active object {act.name!r} is not a mesh; make one of the {len(sel)} "
                "selected meshes active")
    return f"The active object {act.name!r} is not a mesh; select a mesh object"


def _plural(n, one, many):
    return f"{n} {one if n == 1 else many}"


def _modifier_note(obj):
    """'2 modifiers not applied (...)' for the modifiers shown in the viewport, or ''."""
    mods = [m.name for m in obj.modifiers if m.show_viewport]
    if not mods:
        return ""
    return (_plural(len(mods), "modifier", "modifiers") + " not applied ("
            + ", ".join(repr(m) for m in mods) + ")")


def _poll_mesh(cls, context):
    obj = _active_mesh(context)
    if obj is None:
        cls.poll_message_set(_no_mesh_message(context))
        return False
    if len(obj.data.vertices) == 0:
        cls.poll_message_set("The mesh is empty")
        return False
    return True


def _target(op):
    """The morph operators' target object, or None after reporting that it is missing."""
    tgt = bpy.data.objects.get(op.target)
    if tgt is None:
        op.report({'ERROR'}, f"target object {op.target!r} not found")
    return tgt


def _carry_list(context, obj, mode, collection):
    if mode == "CHILDREN":
        return [o for o in obj.children_recursive if o.type == 'MESH']
    if mode == "COLLECTION":
        col = bpy.data.collections.get(collection) if isinstance(collection, str) else collection
        if col is None:
            raise api.MapError(f"collection {collection!r} not found")
        return [o for o in col.all_objects if o.type == 'MESH' and o != obj]
    return []


class _WorkerModal:
    """The modal half shared by operators whose core job runs in a worker process: a timer polls
    the task, the status bar and the progress cursor show its stage, Esc cancels it. Subclasses
    set `_cancelled` (the message) and `_finish(context, task)`, and may override `_on_step`."""
    _task = None
    _timer = None
    _cancelled = "Cancelled; nothing was changed"

    def _start_modal(self, context, task):
        self._task = task
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _cleanup(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def _on_step(self, context, stage, frac):
        pass

    def modal(self, context, event):
        task = self._task
        if event.type == 'ESC':
            task.cancel()
            self._cleanup(context)
            self.report({'WARNING'}, self._cancelled)
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        stage, frac, done = task.step()
        context.window_manager.progress_update(int(100 * frac))
        if context.workspace is not None:
            context.workspace.status_text_set(f"Domain Mapper: {stage} {100 * frac:.0f}%  (Esc to cancel)")
        self._on_step(context, stage, frac)
        if not done:
            return {'RUNNING_MODAL'}
        self._cleanup(context)
        try:
            return self._finish(context, task)
        except api.MapError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}


class DMAP_OT_map_domain(_WorkerModal, bpy.types.Operator):
    """Map the active mesh onto the sphere, each loose part onto its own with its holes capped (and the solid onto the ball): writes the 'DM Sphere' shape key, the 'DM Atlas' UV map and the 'dm_part' face attribute"""
    bl_idname = "dmap.map_domain"
    bl_label = "Map Domain"
    bl_options = {'REGISTER', 'UNDO'}
    __annotations__ = dict(props.map_option_props(), **props.carry_props())

    @classmethod
    def poll(cls, context):
        if not _poll_mesh(cls, context):
            return False
        if api.object_uid(_active_mesh(context)) in RUNNING:
            cls.poll_message_set("A map of this object is already running")
            return False
        return True

    def _options(self):
        return props.options_from(self)

    def _after_write(self, context, obj, rep):
        carried = []
        if self.carry != "NONE":
            carried = api.carry_objects(obj, _carry_list(context, obj, self.carry, self.carry_collection))
        sr = (rep or {}).get("surface", {})
        parts, holes = sr.get("parts", 1), sr.get("holes_closed", 0)
        solid = holes and (rep or {}).get("domain")
        shape = (f"{parts} parts, each on its own sphere, " if parts > 1 else "") + (
            f"{holes} hole{'s' if holes != 1 else ''} capped, " if holes else "") + (
            "the interior is the solid the caps close, " if solid else "")
        msg = (f"Mapped {obj.name!r}: {shape}{sr.get('flipped', '?')} flipped triangles, "
               f"{(rep or {}).get('seconds', 0):.2f} s")
        if carried:
            msg += f"; carried {len(carried)} objects"
        split = int(sr.get("split_vertices", 0))
        # a mesh vertex has one place in the shape key: the sheets' copies cannot all show
        touch = ([f"{split} vertices where separate sheets touch were split for the map; in "
                  f"'DM Sphere' each follows one of its sheets"] if split else [])
        self.report({'INFO'}, "; ".join([msg] + touch + self._notes(context, obj)))
        return {'FINISHED'}

    def _notes(self, context, obj):
        """What the user might not expect: modifiers, other selected meshes, shared mesh data."""
        notes = []
        mods = _modifier_note(obj)
        if mods:
            notes.append(f"mapped the cage; {mods}")
        others = [o for o in _selected_meshes(context) if o != obj]
        if others:
            notes.append(_plural(len(others), "other selected mesh was", "other selected meshes were")
                         + " not mapped (Map works on the active object)")
        twins = api.mesh_users(obj)[1:]
        if twins:
            notes.append(f"mesh {obj.data.name!r} is shared with "
                         + ", ".join(repr(o.name) for o in twins) + ": it shows the same outputs")
        return notes

    def _error(self, obj, e):
        mods = _modifier_note(obj) if obj is not None else ""
        self.report({'ERROR'}, f"{e} ({mods}: Map uses the mesh without them)" if mods else str(e))
        return {'CANCELLED'}

    def execute(self, context):
        obj = _active_mesh(context)
        try:
            arrays, res = api.compute_map(obj, self._options())
            rep = api.write_map(obj, arrays, res, self._options())
            return self._after_write(context, obj, rep)
        except api.MapError as e:
            return self._error(obj, e)

    def invoke(self, context, event):
        if context.window is None or bpy.app.background:
            return self.execute(context)
        obj = _active_mesh(context)
        try:
            self._task = api.MapTask(obj, self._options())
        except (api.MapError, core.MeshError) as e:
            return self._error(obj, e)
        RUNNING[self._task.uid] = {"stage": "starting", "fraction": 0.0}
        return self._start_modal(context, self._task)

    _cancelled = "Domain mapping cancelled; the object is unchanged"

    def _redraw(self, context):
        for area in context.screen.areas if context.screen else ():
            if area.type == 'VIEW_3D':
                area.tag_redraw()

    def _on_step(self, context, stage, frac):
        RUNNING[self._task.uid] = {"stage": stage, "fraction": frac}
        self._redraw(context)

    def _cleanup(self, context):
        _WorkerModal._cleanup(self, context)
        RUNNING.pop(self._task.uid, None)
        self._redraw(context)

    def _finish(self, context, task):
        try:
            obj, rep = task.finish()
        except api.MapError as e:
            return self._error(api.find_object(task.uid, task.obj_name), e)
        return self._after_write(context, obj, rep)


class DMAP_OT_plan_path(bpy.types.Operator):
    """Plan a path inside the domain: a straight segment in the ball mapped back, as the curve object '<object> DM Path' (clearance per point in its 'dm_clearance' property)"""
    bl_idname = "dmap.plan_path"
    bl_label = "Plan Path"
    bl_options = {'REGISTER', 'UNDO'}

    start: FloatVectorProperty(name="Start", size=3, subtype='XYZ', description="Start point")
    end: FloatVectorProperty(name="End", size=3, subtype='XYZ', description="End point")
    space: EnumProperty(name="Space", items=(("OBJECT", "Object", "Points in the domain's object space"),
                                             ("WORLD", "World", "Points in world space")),
                        default="OBJECT", description="Coordinate space of start and end")
    use_scene: BoolProperty(name="From Panel Picks", default=False,
                            description="Take start/end from the panel's Empties (or the 3D cursor)")
    samples: IntProperty(name="Samples", default=200, min=2, max=10000)
    smooth: BoolProperty(name="Smooth", default=True,
                         description="Smooth curve fitted to the mapped segment (checked to stay "
                                     "inside); off: the raw piecewise-linear image")

    @classmethod
    def poll(cls, context):
        if not _poll_mesh(cls, context):
            return False
        if not jobs.worker.has_tet_mesher():
            cls.poll_message_set("Path planning needs a tet mesher (tetgen or pytetwild), "
                                 "not available on this platform")
            return False
        return True

    def execute(self, context):
        obj = _active_mesh(context)
        if not jobs.worker.has_tet_mesher():
            self.report({'ERROR'}, "Path planning needs the interior map, which needs a tet "
                                   "mesher (tetgen or pytetwild); neither is available here")
            return {'CANCELLED'}
        start, end, space = tuple(self.start), tuple(self.end), self.space
        if self.use_scene:
            s = context.scene.dmap
            cur = tuple(context.scene.cursor.location)
            start = tuple(s.start_object.matrix_world.translation) if s.start_object else cur
            end = tuple(s.end_object.matrix_world.translation) if s.end_object else cur
            space = "WORLD"
        if space == "WORLD":
            start, end = api.world_to_object(obj, start), api.world_to_object(obj, end)
        try:
            cob = api.plan_path(obj, start, end, samples=self.samples, smooth=self.smooth)
        except api.MapError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        r = json.loads(obj["dm_path_report"])
        self.report({'INFO'}, f"Path {cob.name!r} ({'smooth' if r['smooth'] else 'raw'}): length "
                              f"{r['length']:.3g}, min clearance {r['min_clearance']:.3g}, max "
                              f"curvature {r['max_curvature']:.3g} (raw {r['raw_max_curvature']:.3g})")
        return {'FINISHED'}


class DMAP_OT_animate_morph(bpy.types.Operator):
    """Keyframe the morph: 'DM Sphere' (or 'DM Morph:<target>') 0 -> 1 -> 0 over the frame range"""
    bl_idname = "dmap.animate_morph"
    bl_label = "Animate Morph"
    bl_options = {'REGISTER', 'UNDO'}

    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=100)
    target: StringProperty(name="Target", default="",
                           description="Key 'DM Morph:<target>' instead of 'DM Sphere'")
    two_step: BoolProperty(name="Two-step", default=False,
                           description="A -> sphere -> B -> sphere -> A (needs a two-step Morph to Target)")
    carried: BoolProperty(name="Carried Objects", default=True,
                          description="Also key the 'DM Sphere' of objects carried by this domain")

    @classmethod
    def poll(cls, context):
        obj = _active_mesh(context)
        if obj is None:
            cls.poll_message_set(_no_mesh_message(context))
            return False
        sk = obj.data.shape_keys
        if sk is None or not any(k.name == api.SPHERE_KEY or k.name.startswith(api.MORPH_PREFIX)
                                 for k in sk.key_blocks):
            cls.poll_message_set("Run Map (or Morph to Target) first")
            return False
        return True

    def execute(self, context):
        try:
            done = api.animate_morph(_active_mesh(context), self.frame_start, self.frame_end,
                                     target=self.target, two_step=self.two_step, carried=self.carried)
        except api.MapError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Keyed the morph of {', '.join(done)} over frames "
                              f"{self.frame_start}-{self.frame_end}")
        return {'FINISHED'}


class DMAP_OT_morph_to_target(bpy.types.Operator):
    """Morph the active mesh onto another mesh of any topology through their common sphere: writes the shape key 'DM Morph:<target>'"""
    bl_idname = "dmap.morph_to_target"
    bl_label = "Morph to Target"
    bl_options = {'REGISTER', 'UNDO'}

    __annotations__ = dict(props.morph_props(), **props.carry_props())

    @classmethod
    def poll(cls, context):
        return _poll_mesh(cls, context)

    def execute(self, context):
        obj = _active_mesh(context)
        tgt = _target(self)
        if tgt is None:
            return {'CANCELLED'}
        try:
            kb = api.morph_to_target(obj, tgt, two_step=self.two_step, use_landmarks=self.use_landmarks,
                                     space=self.space)
            carried = []
            if self.carry != "NONE":
                carried = api.carry_objects(obj, _carry_list(context, obj, self.carry, self.carry_collection))
        except api.MapError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote shape key {kb.name!r}" + (f"; carried {len(carried)} objects" if carried else ""))
        return {'FINISHED'}


class DMAP_OT_morph_exact(_WorkerModal, bpy.types.Operator):
    """Exact morph into another mesh of any topology: a NEW object '<active> to <target>' built from the overlay of both sphere maps, whose Basis is the active mesh exactly and whose key 'DM Morph:<target>' is the target exactly. Both objects stay unchanged"""
    bl_idname = "dmap.morph_exact"
    bl_label = "Exact Morph (New Object)"
    bl_options = {'REGISTER', 'UNDO'}

    __annotations__ = props.morph_props()

    @classmethod
    def poll(cls, context):
        if not _poll_mesh(cls, context):
            return False
        if _active_mesh(context).mode != 'OBJECT':
            cls.poll_message_set("Switch to Object Mode")
            return False
        return True

    def execute(self, context):
        obj = _active_mesh(context)
        tgt = _target(self)
        if tgt is None:
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)      # the cursor shows the overlay's progress (no-op headless)
        try:
            cob, rep = api.morph_exact(obj, tgt, two_step=self.two_step, use_landmarks=self.use_landmarks,
                                       space=self.space, progress=lambda s, f: wm.progress_update(f or 0.0))
        except api.MapError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            wm.progress_end()
        return self._done(cob, rep)

    def _done(self, cob, rep):
        self.report({'INFO'}, f"Created {cob.name!r}: {rep['triangles']} triangles "
                              f"({rep['crossings']} edge crossings) in {rep['seconds']['total']:.1f} s")
        return {'FINISHED'}

    def invoke(self, context, event):
        """The overlay in a worker process, progress in the status bar, Esc cancels."""
        if context.window is None or bpy.app.background:
            return self.execute(context)
        tgt = _target(self)
        if tgt is None:
            return {'CANCELLED'}
        try:
            self._task = api.ExactTask(_active_mesh(context), tgt, two_step=self.two_step,
                                       use_landmarks=self.use_landmarks, space=self.space)
        except (api.MapError, core.MeshError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        return self._start_modal(context, self._task)

    _cancelled = "Exact morph cancelled; nothing was made"

    def _finish(self, context, task):
        return self._done(*task.finish())


class DMAP_OT_export_atlas(bpy.types.Operator):
    """Write the phi-theta atlas layout ('DM Atlas', edges colored by part) as an SVG or PNG file"""
    bl_idname = "dmap.export_atlas"
    bl_label = "Export Atlas"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', default="//atlas.svg",
                             options=props.BLEND_RELATIVE)
    size: IntProperty(name="Width", default=1024, min=64, max=16384)
    filter_glob: StringProperty(default="*.svg;*.png", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        obj = _active_mesh(context)
        if obj is None or obj.data.uv_layers.get(api.UV_NAME) is None:
            cls.poll_message_set("Run Map first (no 'DM Atlas' UV map)")
            return False
        return True

    def invoke(self, context, event):
        """Ask for a file (as Blender's exporters do) when none is given, or when it is relative
        to a .blend file that is not saved yet."""
        if not self.filepath or (self.filepath.startswith("//") and not bpy.data.filepath):
            self.filepath = os.path.basename(self.filepath) or "atlas.svg"
            context.window_manager.fileselect_add(self)
            return {'RUNNING_MODAL'}
        return self.execute(context)

    def execute(self, context):
        try:
            path = api.export_atlas(_active_mesh(context), self.filepath, size=self.size)
        except (api.MapError, OSError, RuntimeError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Atlas written to {path}")
        return {'FINISHED'}


CLASSES = (DMAP_OT_map_domain, DMAP_OT_plan_path, DMAP_OT_animate_morph, DMAP_OT_morph_to_target,
           DMAP_OT_morph_exact, DMAP_OT_export_atlas)
