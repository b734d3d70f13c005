"""View3D > Sidebar > 'Domain Map' tab."""
import bpy

from .. import core
from . import api, operators, props, worker

_HINTS = {
    "flipped": "folds on the sphere: try Relax, other poles or more cap layers",
    "degenerate": "degenerate sphere triangles: refine or clean the mesh",
    "inverted_tets": "inverted tets: try a smaller Tet Size",
    "inverted_final": "inverted tets remain: try a smaller Tet Size",
    "boundary_flipped": "flipped boundary faces on the sphere: try a smaller Tet Size",
    "uv_flipped": "flipped atlas triangles: try more cap layers",
}
# area p95 above the fair target (core.surface.FAIR_AREA_P95): the automatic budget stops the
# relaxation anywhere up to it, so only past it is a longer Relax Time worth a try
_LIMITS = {"area_distortion_p95": (core.surface.FAIR_AREA_P95,
                                   "high area distortion: try a longer Relax Time or other poles"),
           "angle_distortion_max_deg": (80.0, "large angle distortion: try Relax or other poles")}


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in list(v.items())[:4])
    return str(v)


def _report_rows(rep):
    """(label, value, hint or None) rows of a stored report, for drawing and for tests."""
    rows = []
    if not rep:
        return rows
    sr = rep.get("surface") or {}
    dr = rep.get("domain") or {}
    for part, r in (("", sr), ("ball ", dr)):
        for k, v in r.items():
            if isinstance(v, list) or (isinstance(v, str) and k not in ("route", "conforming_reason")):
                continue
            if k == "seconds" and isinstance(v, dict):   # time per stage
                rows += [(f"{part}time {st}", f"{t:.2f} s", None) for st, t in v.items()
                         if isinstance(t, (int, float))]
                continue
            hint = None
            if k in _HINTS and isinstance(v, (int, float)) and v > 0:
                hint = _HINTS[k]
            if k in _LIMITS and isinstance(v, (int, float)) and v > _LIMITS[k][0]:
                hint = _LIMITS[k][1]
            if k == "coverage" and isinstance(v, (int, float)) and abs(v - 1.0) > 1e-3:
                hint = "coverage is not 1: the sphere image overlaps or leaves holes"
            rows.append((part + k.replace("_", " "), _fmt(v), hint))
    rows.append(("total time", f"{rep.get('seconds', 0):.2f} s", None))
    return rows


def animated_morph(obj, s):
    """(target, two_step) of the morph the Animate Morph button animates: the picked target's
    if obj has its key, else the last Morph to Target made; ('', False) is the sphere alone."""
    key = obj.data.shape_keys if obj is not None else None
    if key is None:
        return "", False
    kbs = key.key_blocks
    if s.target is not None and kbs.get(api.MORPH_PREFIX + s.target.name) is not None:
        return s.target.name, bool(s.two_step and kbs.get(api.MORPH_PREFIX + s.target.name
                                                         + api.SPHERE_SUFFIX) is not None)
    last = api.last_morph(obj)
    return last if last else ("", False)


class DMAP_PT_panel(bpy.types.Panel):
    bl_label = "Domain Map"
    bl_idname = "DMAP_PT_panel"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Domain Map"

    @classmethod
    def poll(cls, context):
        return hasattr(context.scene, "dmap")

    def draw(self, context):
        layout = self.layout
        s = context.scene.dmap
        obj = operators._active_mesh(context)
        if obj is None:
            layout.label(text="Select a mesh", icon='INFO')
        _draw_map(layout, s, obj)
        _draw_path(layout.box(), s)
        _draw_morph(layout.box(), s, obj)
        box = layout.box()
        box.prop(s, "atlas_path")
        box.prop(s, "atlas_size")
        op = box.operator("dmap.export_atlas", text="Export Atlas", icon='UV')
        op.filepath, op.size = s.atlas_path, s.atlas_size
        if obj is not None:
            _draw_report(layout, obj)


def _draw_map(layout, s, obj):
    col = layout.column(align=True)
    col.prop(s, "axis")
    col.prop(s, "pole_source")
    if s.pole_source == "GROUP" and obj is not None:
        col.prop_search(s, "pole_group", obj, "vertex_groups")
    col.prop(s, "cap_layers")
    col.prop(s, "area_ratio")
    col.prop(s, "relax")
    if s.relax:
        col.prop(s, "relax_time")
    row = col.row(align=True)
    row.enabled = worker.has_tet_mesher()
    row.prop(s, "interior")
    if s.interior:
        col.prop(s, "tet_edge_length")
        col.prop(s, "time_budget")
        col.prop(s, "carry")
        if s.carry == "COLLECTION":
            col.prop(s, "carry_collection")
    if not worker.has_tet_mesher():
        col.label(text="Interior needs tetgen or pytetwild (not on this platform)", icon='ERROR')
    mods = operators._modifier_note(obj) if obj is not None else ""
    col.label(text=f"Uses the mesh data: {mods}" if mods else "Uses the mesh data; modifiers are not applied",
              icon='MODIFIER')
    run = operators.RUNNING.get(api.object_uid(obj)) if obj is not None else None
    if run:
        layout.label(text=f"{run['stage']}: {100 * run['fraction']:.0f}%  (Esc cancels)", icon='TIME')
        return
    op = layout.operator("dmap.map_domain", text="Map", icon='SPHERE')
    opts = dict(props.options_from(s), carry=s.carry if s.interior else "NONE",
                carry_collection=s.carry_collection.name if s.carry_collection else "")
    for k, v in opts.items():
        setattr(op, k, v)


def _draw_path(box, s):
    box.label(text="Path (Empties; none = 3D cursor)")
    box.prop(s, "start_object")
    box.prop(s, "end_object")
    box.prop(s, "samples")
    box.prop(s, "smooth_path")
    op = box.operator("dmap.plan_path", text="Plan Path", icon='CURVE_PATH')
    op.use_scene, op.samples, op.smooth = True, s.samples, s.smooth_path


def _draw_morph(box, s, obj):
    box.label(text="Morph")
    box.prop(s, "target")
    box.prop(s, "two_step")
    box.prop(s, "use_landmarks")
    row = box.row(align=True)
    row.enabled = s.target is not None
    # in place keeps this object's own mesh; exact builds a new object from both meshes
    for idname, text, icon in (("dmap.morph_to_target", "Morph to Target", 'SHAPEKEY_DATA'),
                               ("dmap.morph_exact", "Exact Morph", 'MOD_DATA_TRANSFER')):
        op = row.operator(idname, text=text, icon=icon)
        if s.target is not None:
            op.target = s.target.name
        op.two_step, op.use_landmarks = s.two_step, s.use_landmarks
    row = box.row(align=True)
    row.prop(s, "frame_start")
    row.prop(s, "frame_end")
    op = box.operator("dmap.animate_morph", text="Animate Morph", icon='ANIM')
    op.frame_start, op.frame_end = s.frame_start, s.frame_end
    op.target, op.two_step = animated_morph(obj, s)


def _draw_report(layout, obj):
    """The last report, or instead of it the warning that the mesh changed since."""
    changed = api.changed_since(obj)
    rep = api.report_of(obj)
    if changed:
        box = layout.box()
        box.label(text="mesh changed since Map: outputs no longer fit", icon='ERROR')
        box.label(text=changed)
    elif rep:
        box = layout.box()
        box.label(text="Last report")
        for label, value, hint in _report_rows(rep):
            row = box.row()
            row.label(text=f"{label}: {value}", icon='ERROR' if hint else 'NONE')
            if hint:
                box.label(text="   " + hint)


CLASSES = (DMAP_PT_panel,)
