"""Map a tet mesh the user already has onto the ball: the paper's own input ("We used 4-noded
tetrahedron elements for discretization", Patro et al., Sec. 3).

The boundary is found by the paper's sharing test (a triangular face shared by only one
tetrahedron is a boundary face); it must be a closed genus-0 surface, checked as any input
surface (core.mesh). The boundary is mapped onto the sphere (map_surface), and the interior is
solved on the user's own tets with every boundary node fixed at its sphere position. Tets that
cannot be valid with a fixed boundary are split; the user's nodes keep their numbers (new nodes
come after them) and every tet of the result names the user's tet it lies in (its parent).
"""
import time
import warnings

import numpy as np

from .mesh import MeshError, _sample, as_indices, as_points
from . import tetrahedra as tt

ZERO_VOLUME = 1e-12   # |6 vol| / (longest edge)^3 at or below this counts as zero volume


def _row_groups(A):
    """Equal rows of A by one stable sort: (first, inverse, counts), `first` True on each group's
    first row in A's order. Rows of small non-negative ints sort as one int64 key (np.unique's
    axis=0 sorts a structured view, several times slower)."""
    base = int(A.max()) + 1 if A.dtype.kind in "iu" and A.min() >= 0 else 0
    if 0 < base and base ** A.shape[1] < 2 ** 63:
        key = np.zeros(len(A), np.int64)
        for j in range(A.shape[1]):
            key = key * base + A[:, j]
        o = np.argsort(key, kind="stable")
        new = np.r_[True, key[o[1:]] != key[o[:-1]]]
    else:
        o = np.lexsort(A.T[::-1])
        As = A[o]
        new = np.r_[True, (As[1:] != As[:-1]).any(axis=1)]
    gid = np.cumsum(new) - 1
    inv = np.empty(len(A), np.int64)
    inv[o] = gid
    first = np.zeros(len(A), bool)
    first[o[new]] = True         # a stable sort: a group's first sorted row is its first in A
    return first, inv, np.bincount(gid)


def _as_arrays(nodes, tets):
    """float64 (n,3) nodes and int64 (t,4) tets, or MeshError (shapes, NaN, indices)."""
    X = as_points(nodes, "nodes")
    K = np.asarray(tets)
    if K.ndim != 2 or K.shape[1] != 4:
        raise MeshError(f"tets must be a (t, 4) array of node indices, got shape {K.shape}")
    if X.shape[0] == 0 or K.shape[0] == 0:
        raise MeshError(f"empty tet mesh: {X.shape[0]} nodes, {K.shape[0]} tets")
    K = as_indices(K, X.shape[0], "tets", "nodes", "node")
    bad = ~np.isfinite(X).all(axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} nodes have NaN or inf coordinates "
                        f"(e.g. nodes {_sample(np.flatnonzero(bad))})")
    return X, K


def _check_topology(X, K):
    """Repeated corners, duplicate tets, unused and coincident nodes: MeshError with counts."""
    S = np.sort(K, axis=1)
    rep = (S[:, 1:] == S[:, :-1]).any(axis=1)
    if rep.any():
        raise MeshError(f"{int(rep.sum())} tets repeat a node "
                        f"(e.g. tets {_sample(np.flatnonzero(rep))})")
    first, _, _ = _row_groups(S)
    if not first.all():
        extra = np.flatnonzero(~first)
        raise MeshError(f"{extra.size} duplicate tets (the same four nodes as an earlier tet, "
                        f"e.g. tets {_sample(extra)})")
    used = np.zeros(X.shape[0], bool)
    used[K.ravel()] = True
    if not used.all():
        loose = np.flatnonzero(~used)
        raise MeshError(f"{loose.size} unused nodes are in no tet (e.g. nodes {_sample(loose)})")
    first, _, _ = _row_groups(X)
    twin = np.flatnonzero(~first)
    if twin.size:
        raise MeshError(f"{twin.size} nodes coincide with another node "
                        f"(e.g. nodes {_sample(twin)}); "
                        "merge them first")


def _check_volumes(X, K):
    """Zero-volume and inverted tets: MeshError with counts. A mesh whose every tet is
    negatively oriented (a file's convention) is turned around (corners 2 and 3 swapped).
    Returns the positively oriented tets and how many were turned."""
    P = X[K]
    e = P[:, 1:] - P[:, :1]                                    # edges from corner 0
    vol6 = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2]))
    d = [e[:, 0], e[:, 1], e[:, 2], e[:, 1] - e[:, 0], e[:, 2] - e[:, 0], e[:, 2] - e[:, 1]]
    longest2 = np.max([np.einsum("ij,ij->i", x, x) for x in d], axis=0)    # all six edges
    zero = vol6 * vol6 <= ZERO_VOLUME ** 2 * longest2 ** 3
    if zero.any():
        raise MeshError(f"{int(zero.sum())} of {len(K)} tets have zero volume (flat: all four "
                        f"nodes in a plane, e.g. tets {_sample(np.flatnonzero(zero))})")
    neg = vol6 < 0
    if neg.all():
        K = K[:, [0, 1, 3, 2]]
        return K, len(K)
    if neg.any():
        raise MeshError(f"{int(neg.sum())} of {len(K)} tets are inverted (negative volume, "
                        "against the others' orientation, "
                        f"e.g. tets {_sample(np.flatnonzero(neg))})")
    return K, 0


def check_tet_mesh(nodes, tets):
    """Check a tet mesh before it is mapped.

    Parameters
    ----------
    nodes : (n, 3) array_like of float
    tets : (t, 4) array_like of int, node indices of each tetrahedron

    Returns
    -------
    X : (n, 3) float64 nodes
    K : (t, 4) int64 tets, positively oriented
    reoriented : int, the tets turned around (all, when every tet was negatively oriented)

    Raises
    ------
    MeshError naming the problem with counts: shapes, NaN, indices outside the nodes, repeated
    corners, duplicate tets, unused or coincident nodes, zero-volume or inverted tets.
    """
    X, K = _as_arrays(nodes, tets)
    _check_topology(X, K)
    K, reoriented = _check_volumes(X, K)
    return X, K, reoriented


def sharing_faces(tets):
    """The paper's sharing test: the faces in exactly one tet, oriented outward.

    Parameters
    ----------
    tets : (t, 4) int array, positively oriented

    Returns
    -------
    faces : (f, 3) int64, the boundary triangles in node numbers, facing out of the solid

    Raises
    ------
    MeshError if a face is shared by more than two tets (the solid is not a 3-manifold there).
    """
    F = tets[:, tt._FACES].reshape(-1, 3)
    _, inv, cnt = _row_groups(np.sort(F, axis=1))
    if (cnt > 2).any():
        raise MeshError(f"non-manifold: {int((cnt > 2).sum())} faces are shared by more than two "
                        "tets")
    return F[cnt[inv] == 1]


def _interior(X, K, boundary, targets, progress, deadline):
    """The interior on the user's tets with the boundary fixed at `targets` (the conforming
    interior's solve, interior.fixed_interior): (vertices, tets, ball, parent, report)."""
    from .interior import fixed_interior
    it = fixed_interior(X, K, boundary, targets, progress=progress, deadline=deadline)
    return it.vertices, it.tets, it.ball, it.parent, it.report.as_dict()


def map_tet_mesh(nodes, tets, *, time_budget=120.0, progress=None, **surface_options):
    """Map a tet mesh onto the ball (paper, Sec. 3, on the user's own discretisation).

    Parameters
    ----------
    nodes : (n, 3) array_like, the user's nodes
    tets : (t, 4) array_like of int, the user's tetrahedra (either orientation, all alike)
    time_budget : float or None, seconds the whole call may take (None: unlimited); past it
        core.TimeBudgetExceeded says where it stopped
    progress : callable(stage, fraction) or None
    **surface_options : passed to map_surface (axis, poles, relax, ...)

    Returns
    -------
    DomainMap whose first n `tet_vertices` are the user's nodes and `ball[:n]` their images;
    new nodes (from split tets) come after them. `tets` are the user's tets in their order
    where none was split; report["parent"][i] is the user's tet that tet i lies in,
    report["split_tets"] the number of user tets split, report["boundary_deviation"] the
    largest distance of a boundary node from its sphere-map position (over the radius).

    Raises
    ------
    MeshError (check_tet_mesh; a boundary that is not a closed genus-0 surface, with the
    surface checks' message).
    """
    from .surface import map_surface
    from .domain import DomainMap
    t_start = time.perf_counter()
    deadline = None if time_budget is None else t_start + float(time_budget)
    sec = {}
    if progress:
        progress("checking tet mesh", 0.0)
    X, K, reoriented = check_tet_mesh(nodes, tets)
    faces = sharing_faces(K)
    sec["check"] = time.perf_counter() - t_start
    bidx, local = np.unique(faces, return_inverse=True)
    t0 = time.perf_counter()
    try:
        surface = map_surface(X[bidx], local.reshape(-1, 3), progress=progress, **surface_options)
    except MeshError as e:
        raise MeshError(f"the tet mesh's boundary (the faces in exactly one tet; numbers are "
                        f"boundary nodes): {e}") from None
    sec["surface"] = time.perf_counter() - t0
    boundary = np.zeros(len(X), bool)
    boundary[bidx] = True
    targets = surface.sphere[surface.vertex_map]
    t0 = time.perf_counter()
    V, T, Y, parent, irep = _interior(X, K, boundary, targets, progress, deadline)
    if (parent < 0).any():
        raise RuntimeError(f"map_tet_mesh: {int((parent < 0).sum())} tets of the interior lie in "
                           "none of the input tets")
    order = np.argsort(parent, kind="stable")      # the user's tet order, children together
    T, parent = T[order], parent[order]
    sec["interior"] = time.perf_counter() - t0
    on_sphere = np.zeros(len(V), bool)
    on_sphere[:len(X)] = boundary
    dev = np.linalg.norm(Y[bidx] - targets, axis=1).max() / surface.radius
    inverted = int((tt.signed_volumes(Y, T) <= 0).sum())
    rep = {"nodes": len(X), "tets": len(K), "boundary_faces": len(faces),
           "boundary_nodes": int(bidx.size), "reoriented_tets": int(reoriented),
           "split_tets": int((np.bincount(parent, minlength=len(K)) > 1).sum()),
           "new_nodes": int(len(V) - len(X)), "new_tets": int(len(T) - len(K)),
           "parent": parent, "inverted_final": inverted,
           "min_volume_ratio": irep["min_volume_ratio"],
           "p5_volume_ratio": irep["p5_volume_ratio"], "boundary_deviation": float(dev),
           "valid": inverted == 0, "interior": irep, "seconds": sec}
    if inverted:
        msg = (f"map_tet_mesh: {inverted} of {len(T)} tets are still inverted in the ball; the "
               "map is NOT bijective there (report['valid'] is False)")
        rep["warnings"] = [msg]
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    sec["total"] = time.perf_counter() - t_start
    if progress:
        progress("done", 1.0)
    return DomainMap(surface=surface, tet_vertices=V, tets=T, ball=Y, boundary=on_sphere,
                     boundary_faces=faces, report=rep)
