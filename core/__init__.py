"""Domain Mapper core: maps a closed genus-0 surface onto the sphere and its solid onto the ball
(Patro, Voruganti, Dasgupta, Basu, "Domain Mapping using Nonlinear Finite Element Formulation").

Pure numpy/scipy (+ tetgen and pytetwild for tetrahedra). Never imports bpy.
"""
from .mesh import MeshError
from .surface import SurfaceMap, map_surface, SOUTH_CAP, NORTH_CAP, PEEL, SHELL, PART_NAMES

from .domain import DomainMap, Path, map_domain
from .mesh import TimeBudgetExceeded
from .morph import morph_targets
from .overlay import Overlay, overlay
from .tetmesh import map_tet_mesh
from .parts import Part, PartsMap, map_parts
from .prefetch import prefetch_tets

__all__ = ["MeshError", "SurfaceMap", "map_surface", "SOUTH_CAP", "NORTH_CAP", "PEEL", "SHELL",
           "PART_NAMES", "DomainMap", "Path", "map_domain", "TimeBudgetExceeded", "morph_targets",
           "overlay", "Overlay", "map_tet_mesh", "map_parts", "PartsMap", "Part", "prefetch_tets"]
