"""Properties: the map options (shared by the operator and the panel's scene settings)."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

AXIS_ITEMS = (("AUTO", "Principal", "Poles at the extremes of the principal axis"),
              ("X", "X", "Poles at the extremes along X"),
              ("Y", "Y", "Poles at the extremes along Y"),
              ("Z", "Z", "Poles at the extremes along Z"))
POLE_ITEMS = (("AUTO", "Axis", "Poles at the two extremes along the axis"),
              ("SELECTED", "Selected", "The two selected vertices (Edit Mode) are the poles"),
              ("GROUP", "Vertex Group", "The two vertices of a vertex group are the poles"))
CARRY_ITEMS = (("NONE", "None", "Only the domain itself"),
               ("CHILDREN", "Children", "Mesh children inside the domain follow its volumetric map"),
               ("COLLECTION", "Collection", "Meshes of a collection inside the domain follow its volumetric map"))


# Blender 5 warns about a '//' path unless the property says it is relative to the .blend file
BLEND_RELATIVE = ({'PATH_SUPPORTS_BLEND_RELATIVE'}
                  if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else set())


def map_option_props():
    """Annotations shared by DMAP_OT_map_domain and the scene settings."""
    return {
        "axis": EnumProperty(name="Axis", items=AXIS_ITEMS, default="AUTO",
                             description="Axis whose extremes are the south and north poles"),
        "pole_source": EnumProperty(name="Poles", items=POLE_ITEMS, default="AUTO",
                                    description="Where the two poles come from"),
        "pole_group": StringProperty(name="Pole Group", default="",
                                     description="Vertex group holding exactly two pole vertices"),
        "cap_layers": IntProperty(name="Cap Layers", default=3, min=1, max=20,
                                  description="Rings of vertices around each pole that form the caps (paper: 3)"),
        "area_ratio": FloatProperty(name="Area Ratio", default=1.0, min=1e-3, max=1e3,
                                    description="Sphere area / surface area (lambda; the radius follows 4 pi r^2 = lambda A)"),
        "relax": BoolProperty(name="Relax on Sphere", default=True,
                              description="Relax the map on the sphere to cut distortion (keeps zero flips)"),
        "relax_time": FloatProperty(name="Relax Time", default=0.0, min=0.0, max=600.0,
                                    subtype='TIME_ABSOLUTE', unit='TIME_ABSOLUTE',
                                    description="Seconds the relaxation may take (0 = automatic: it stops "
                                                "once the area distortion is low and the map's time budget is "
                                                "used, or when it converges). More time lowers the distortion"),
        "interior": BoolProperty(name="Interior (Ball)", default=False,
                                 description="Also map the enclosed solid onto the ball (tetrahedra; "
                                             "needed for path planning and carrying objects)"),
        "tet_edge_length": FloatProperty(name="Tet Size", default=0.05, min=0.005, max=0.5,
                                         description="Tetrahedron edge length relative to the bounding-box diagonal "
                                                     "(smaller = denser, slower)"),
        "time_budget": FloatProperty(name="Time Budget", default=120.0, min=1.0, max=3600.0,
                                     subtype='TIME_ABSOLUTE', unit='TIME_ABSOLUTE',
                                     description="Seconds the interior map may take; when they run "
                                                 "out the map stops with an error and nothing is written"),
    }


def carry_props():
    """Annotations of the operators that can carry objects inside the domain along."""
    return {
        "carry": EnumProperty(name="Carry", items=CARRY_ITEMS, default="NONE",
                              description="Objects inside the domain that follow its volumetric map"),
        "carry_collection": StringProperty(name="Carry Collection", default=""),
    }


def morph_props():
    """Annotations shared by Morph to Target and Exact Morph."""
    return {
        "target": StringProperty(name="Target", default="", description="Name of the target mesh object"),
        "two_step": BoolProperty(name="Two-step", default=False,
                                 description="Also write 'DM Morph:<target> sphere' (this object's own "
                                             "sphere) for A -> sphere -> B"),
        "use_landmarks": BoolProperty(name="Landmarks", default=True,
                                      description="Align with the 'DM Landmark' vertex groups of both objects"),
        "space": EnumProperty(name="Space", default="OBJECT", items=(
            ("OBJECT", "Shape", "The target as modelled: its object-space coordinates, at this "
                                "object's place, not turned by the alignment"),
            ("WORLD", "In Place", "Land on the target where it stands in the scene")),
            description="Where the last key lands; the two-step sphere key is always this object's own sphere"),
    }


def options_from(src):
    keys = ("axis", "pole_source", "pole_group", "cap_layers", "area_ratio", "relax", "relax_time", "interior",
            "tet_edge_length", "time_budget")
    return {k: getattr(src, k) for k in keys}


def _mesh_poll(self, obj):
    return obj.type == 'MESH'


class DMAP_PG_settings(bpy.types.PropertyGroup):
    __annotations__ = dict(map_option_props(), **{
        "carry": EnumProperty(name="Carry", items=CARRY_ITEMS, default="NONE",
                              description="Objects inside the domain that follow its volumetric map"),
        "carry_collection": PointerProperty(type=bpy.types.Collection, name="Carry Collection"),
        "start_object": PointerProperty(type=bpy.types.Object, name="Start",
                                        description="Empty (or any object) at the path's start; "
                                                    "none = 3D cursor"),
        "end_object": PointerProperty(type=bpy.types.Object, name="End",
                                      description="Empty (or any object) at the path's end; none = 3D cursor"),
        "samples": IntProperty(name="Samples", default=200, min=2, max=10000,
                               description="Points sampled along the path"),
        "smooth_path": BoolProperty(name="Smooth Path", default=True,
                                    description="A smooth curve fitted to the mapped segment (checked to "
                                                "stay inside); off: the raw piecewise-linear image, whose "
                                                "curvature spikes at tet faces"),
        "frame_start": IntProperty(name="Start", default=1, description="First frame of the morph animation"),
        "frame_end": IntProperty(name="End", default=100, description="Last frame of the morph animation"),
        "target": PointerProperty(type=bpy.types.Object, name="Target", poll=_mesh_poll,
                                  description="Mesh to morph the active object into"),
        "two_step": BoolProperty(name="Two-step (via sphere)", default=True,
                                 description="Also write the intermediate sphere key: A -> sphere -> B"),
        "use_landmarks": BoolProperty(name="Landmarks", default=True,
                                      description="Align with 'DM Landmark' vertex groups on both objects, paired by order"),
        "atlas_path": StringProperty(name="Atlas File", subtype='FILE_PATH', default="//atlas.svg",
                                     options=BLEND_RELATIVE,
                                     description="Where Export Atlas writes (.svg or .png); '//' is "
                                                 "the folder of the saved .blend file"),
        "atlas_size": IntProperty(name="Size", default=1024, min=64, max=16384,
                                  description="Atlas width in pixels (height is half)"),
    })


CLASSES = (DMAP_PG_settings,)


def register():
    bpy.types.Scene.dmap = PointerProperty(type=DMAP_PG_settings)


def unregister():
    if hasattr(bpy.types.Scene, "dmap"):
        del bpy.types.Scene.dmap
