"""Domain Mapper core: maps a closed genus-0 surface onto the sphere and its solid onto the ball
(Patro, Voruganti, Dasgupta, Basu, "Domain Mapping using Nonlinear Finite Element Formulation").

Pure numpy/scipy (+ pytetwild for tetrahedra). Never imports bpy.
"""
from .mesh import MeshError
from .surface import SurfaceMap, map_surface, SOUTH_CAP, NORTH_CAP, PEEL, SHELL, PART_NAMES

__all__ = ["MeshError", "SurfaceMap", "map_surface", "SOUTH_CAP", "NORTH_CAP", "PEEL", "SHELL",
           "PART_NAMES"]

try:  # interior and morph modules land with their issues
    from .domain import DomainMap, Path, map_domain  # noqa: F401
    __all__ += ["DomainMap", "Path", "map_domain"]
except ImportError:
    pass
try:
    from .morph import morph_targets  # noqa: F401
    __all__ += ["morph_targets"]
except ImportError:
    pass
