"""Domain Mapper: Blender extension entry point (register/unregister come from addon/)."""
from .addon import register, unregister  # noqa: F401
