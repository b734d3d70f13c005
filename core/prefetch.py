"""Conforming tets begun before the surface map (goes past the paper: a matter of time only).

The solid's tets (tetrahedra.conforming_tets) depend on the welded surface and the tet size, not
on the sphere map, and TetGen runs in its own process: begun first, it meshes the solid on one
core while the surface map runs on the other. map_domain takes the tets begun for exactly its
surface and volume bound (the same bytes) and meshes anew otherwise, so a prefetch never changes
a map, only when its tets are ready.
"""
import hashlib
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from . import tetrahedra as tt
from .mesh import TimeBudgetExceeded

MAX_PENDING = 2          # older prefetches are cancelled: a caller maps one solid at a time
HEARTBEAT = 0.5          # seconds between progress calls while the tets are awaited


class Cancelled(Exception):
    """Raised inside a prefetch's heartbeat so that run_mesher ends its worker."""


@dataclass
class _Pending:
    future: Future
    cancel: threading.Event


_PENDING = {}            # key -> _Pending
_LOCK = threading.Lock()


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
    """Begin TetGen's conforming tets of the closed surface in a background thread (the mesher
    itself in its worker process); a later map_domain of this surface at this tet size takes
    them (take_tets). Bad input is left for map_surface to refuse: nothing is begun.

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
    cancel = threading.Event()

    def beat(stage, fraction):
        if cancel.is_set():
            raise Cancelled("the prefetch was cancelled")

    fut = Future()

    def run():
        try:
            fut.set_result(tt.conforming_tets(V, T, max_volume=vol, progress=beat))
        except BaseException as e:          # kept for the taker to raise
            fut.set_exception(e)

    with _LOCK:
        if key in _PENDING:
            return key
        while len(_PENDING) >= MAX_PENDING:
            _PENDING.pop(next(iter(_PENDING))).cancel.set()
        _PENDING[key] = _Pending(fut, cancel)
    threading.Thread(target=run, name="dm-prefetch-tets", daemon=True).start()
    return key


def take_tets(V, T, vol, deadline=None, progress=None):
    """The prefetched tets of (V, T) at volume bound `vol`, waiting for them until `deadline`
    (a time.perf_counter() value; past it the prefetch is cancelled and TimeBudgetExceeded
    raised) with progress("tetrahedralize", 0) as a heartbeat, or None when none was begun.
    The mesher's own errors (MesherFailed) are raised."""
    with _LOCK:
        p = _PENDING.pop(_key(V, T, vol), None)
    if p is None:
        return None
    try:
        while True:
            left = None if deadline is None else deadline - time.perf_counter()
            if left is not None and left <= 0:
                raise TimeBudgetExceeded("TetGen (begun before the surface map) was stopped")
            try:
                return p.future.result(timeout=HEARTBEAT if left is None else min(HEARTBEAT, left))
            except TimeoutError:
                if progress is not None:
                    progress("tetrahedralize", 0.0)
    except BaseException:            # the deadline, or a progress callback that cancels
        p.cancel.set()
        raise


def discard(key):
    """Cancel the prefetch `key` if it was not taken (the map went another way)."""
    with _LOCK:
        p = _PENDING.pop(key, None)
    if p is not None:
        p.cancel.set()


def cancel_all():
    """Cancel every prefetch not taken (e.g. when the surface map failed)."""
    with _LOCK:
        while _PENDING:
            _PENDING.popitem()[1].cancel.set()
