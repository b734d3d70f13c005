"""Conforming tets begun before the surface map (goes past the paper: a matter of time only).

The solid's tets (tetrahedra.conforming_tets) depend on the welded surface and the tet size, not
on the sphere map, and TetGen runs in its own worker process: begun first (no thread waits for
it), it meshes the solid on one core while the surface map runs on the other. map_domain takes
the tets begun for exactly its surface and volume bound (the same bytes) and meshes anew
otherwise, so a prefetch never changes a map, only when its tets are ready.
"""
import hashlib

import numpy as np

from . import tetrahedra as tt
from .mesh import TimeBudgetExceeded

MAX_PENDING = 2          # older prefetches are cancelled: a caller maps one solid at a time

_PENDING = {}            # key -> tetrahedra.MesherJob


def max_volume(vertices, tet_edge_length):
    """A regular tet's volume at an edge of tet_edge_length times the bbox diagonal."""
    edge = float(tet_edge_length) * float(np.linalg.norm(np.ptp(vertices, axis=0)))
    return edge ** 3 / (6.0 * np.sqrt(2.0))


def _key(V, T, vol):
    h = hashlib.sha256()
    for a in (np.ascontiguousarray(V, np.float64), np.ascontiguousarray(T, np.int64)):
        h.update(str(a.shape).encode()); h.update(a.tobytes())
    h.update(repr(float(vol)).encode())
    return h.hexdigest()


def prefetch_tets(vertices, triangles, tet_edge_length=0.05):
    """Begin TetGen's conforming tets of the closed surface in its worker process and return
    at once; a later map_domain of this surface at this tet size takes them (take_tets). Bad
    input is left for map_surface to refuse: nothing is begun.

    Parameters
    ----------
    vertices, triangles : the closed surface as given (welded as map_surface welds it).
    tet_edge_length : the tet size relative to the bbox diagonal, as map_domain's.

    Returns
    -------
    str or None : the prefetch's key (for discard), None when nothing was begun.
    """
    import importlib.util
    from .mesh import MeshError, check_closed_genus0
    if importlib.util.find_spec("tetgen") is None:
        return None
    try:
        V, T, _ = check_closed_genus0(vertices, triangles)
    except (MeshError, ValueError):
        return None
    vol = max_volume(V, tet_edge_length)
    key = _key(V, T, vol)
    if key not in _PENDING:
        while len(_PENDING) >= MAX_PENDING:
            tt.cancel_mesher(_PENDING.pop(next(iter(_PENDING))))
        _PENDING[key] = tt.begin_conforming(V, T, max_volume=vol)
    return key


def take_tets(V, T, vol, deadline=None, progress=None):
    """The prefetched tets of (V, T) at volume bound `vol` (tetrahedra.conforming_tets'),
    waiting for them until `deadline` (a time.perf_counter() value; past it, or when
    `progress` raises, TetGen is ended) with progress("tetrahedralize", 0) as a heartbeat, or
    None when none was begun. The mesher's own errors (MesherFailed) are raised."""
    job = _PENDING.pop(_key(V, T, vol), None)
    if job is None:
        return None
    try:
        return tt.finish_conforming(job, V, T, deadline=deadline, progress=progress)
    except TimeBudgetExceeded as e:
        raise TimeBudgetExceeded(f"TetGen (begun before the surface map) was stopped: {e}") from None


def discard(key):
    """Cancel the prefetch `key` if it was not taken (the map went another way)."""
    job = _PENDING.pop(key, None)
    if job is not None:
        tt.cancel_mesher(job)


def cancel_all():
    """Cancel every prefetch not taken (e.g. when the surface map failed)."""
    while _PENDING:
        tt.cancel_mesher(_PENDING.popitem()[1])
