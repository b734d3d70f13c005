"""The bench's cost unit, the "floor": one sparse factorisation and solve of a mesh's graph
Laplacian, timed. The time rule of bench/surface.py is 30 floors + 1 s per map; map_surface's
own budget counts the same rule in relaxation steps, never by the clock."""
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from core.linalg import unique_edges


def laplacian_floor(T, n, repeats=1, edges=None):
    """Seconds of one SuperLU factorisation (COLAMD) + one solve of the graph Laplacian of the
    triangles T on n vertices (best of `repeats`; the matrix build is not timed): the cost unit of
    the bench's time rule, 30 of these plus 1 s per map. `edges`: T's unique edges, if known."""
    e = unique_edges(T) if edges is None else edges
    W = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    L = (sp.diags(np.asarray(W.sum(axis=1)).ravel() * (1 + 1e-3)) - W).tocsc()
    b = np.random.default_rng(0).normal(size=n)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        spla.splu(L, permc_spec="COLAMD").solve(b)
        best = min(best, time.perf_counter() - t0)
    return best
