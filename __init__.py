"""Domain Mapper: Blender extension entry point (register/unregister come from addon/)."""
# Blender imports this file as a package (bl_ext.<repo>.domain_mapper). pytest imports it as a
# plain module when the checkout's folder name is not an identifier (e.g. 'domain-mapper'); the
# relative import would then fail and break the whole test run.
if __package__:
    from .addon import register, unregister  # noqa: F401
