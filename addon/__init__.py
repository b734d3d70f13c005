"""Domain Mapper add-on: the only package that imports bpy (operators, panel, properties,
mesh <-> arrays, writers, the worker-process job runner)."""
import bpy

from . import api, jobs, operators, panel, props  # noqa: F401

CLASSES = props.CLASSES + operators.CLASSES + panel.CLASSES


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    props.register()


def unregister():
    for job in list(operators.RUNNING):
        operators.RUNNING.pop(job, None)
    props.unregister()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
