"""Mesh checks and repairs: the input contract of the boundary map (paper Sec. 2: a closed genus-0
surface).

A closed, oriented, 2-manifold, connected triangle mesh with Euler characteristic 2 is accepted.
Exactly coincident vertices on boundary edges are welded (that closes unwelded exports and
triangle soups; coincident vertices of an already closed surface stay distinct, and a weld that
glued a soup's self-touching point into a non-manifold vertex is undone, _unweld_pinches) and
inconsistent or inward winding is re-oriented (both reported); everything else raises `MeshError`
naming the problem with counts.
"""
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .linalg import corners, cross, triangle_areas, unique_edges, unique_rows


class MeshError(ValueError):
    """Bad input mesh. The message names the problem and gives counts."""


class TimeBudgetExceeded(RuntimeError):
    """A stage ran out of the caller's time budget; the message names the stage."""


def _sample(idx, k=5):
    idx = np.asarray(idx).ravel()
    s = ", ".join(str(int(i)) for i in idx[:k])
    return s + (", ..." if idx.size > k else "")


def as_points(points, name):
    """float64 (n, 3) array of `points`, or MeshError naming them (`name`, plural)."""
    try:
        X = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise MeshError(f"{name} are not numeric: {e}") from None
    if X.ndim != 2 or X.shape[1] != 3:
        raise MeshError(f"{name} must be an (n, 3) array of 3-D points, got shape {X.shape}")
    return X


def as_indices(C, n, cells, points, point):
    """int64 copy of the cell table C whose entries index n points, or MeshError naming the
    `cells` and `points` (plural, `point` singular): non-integral entries, or indices outside
    0..n-1."""
    if C.dtype.kind not in "iu":
        if not (C.dtype.kind == "f" and np.all(np.isfinite(C)) and np.all(C == np.round(C))):
            raise MeshError(f"{cells} must hold integer {point} indices, got dtype {C.dtype}")
    C = C.astype(np.int64)
    out = ((C < 0) | (C >= n)).any(axis=1)
    if out.any():
        rows = np.flatnonzero(out)
        raise MeshError(f"{rows.size} {cells} index {points} outside 0..{n - 1} "
                        f"(e.g. {cells} {_sample(rows)})")
    return C


def validate_arrays(vertices, triangles):
    """Return float64 (n,3) vertices and int64 (m,3) triangles, or raise MeshError."""
    V = as_points(vertices, "vertices")
    T = np.asarray(triangles)
    if V.shape[0] == 0:
        raise MeshError("empty mesh: 0 vertices")
    if T.ndim != 2 or T.shape[1] != 3:
        raise MeshError(f"triangles must be an (m, 3) array, got shape {T.shape}")
    if T.shape[0] == 0:
        raise MeshError("empty mesh: 0 triangles")
    T = as_indices(T, V.shape[0], "triangles", "vertices", "vertex")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} vertices have NaN or inf coordinates (e.g. {_sample(np.flatnonzero(bad))})")
    rep = (T[:, 0] == T[:, 1]) | (T[:, 1] == T[:, 2]) | (T[:, 0] == T[:, 2])
    if rep.any():
        rows = np.flatnonzero(rep)
        raise MeshError(f"{rows.size} triangles repeat a vertex index (e.g. triangles {_sample(rows)})")
    return V, T


def weld_coincident(V, T, mask=None):
    """Merge exactly coincident vertices, among those with mask True (all if None). Returns
    (V, T, n_welded, vertex_map); surviving vertices keep their first-occurrence order."""
    n = V.shape[0]
    idx = np.arange(n) if mask is None else np.flatnonzero(mask)
    rep = np.arange(n)
    if idx.size:
        uniq, inv = np.unique(V[idx], axis=0, return_inverse=True)
        inv = inv.ravel()
        first = np.full(uniq.shape[0], n, dtype=np.int64)
        np.minimum.at(first, inv, idx)
        rep[idx] = first[inv]
    keep = rep == np.arange(n)
    if keep.all():
        return V, T, 0, np.arange(n)
    rank = np.cumsum(keep) - 1
    vmap = rank[rep]
    return V[keep], vmap[T], int(n - keep.sum()), vmap


def edge_table(T):
    """Undirected edges of T: (edges (e,2) sorted, tri_edge (m,3) the id of edge T[:,i] -> T[:,i+1],
    counts (e,) triangles per edge, half-edges (3m,2))."""
    he = np.stack([T, np.roll(T, -1, axis=1)], axis=2).reshape(-1, 2)  # half-edges v_i -> v_{i+1}
    key = np.sort(he, axis=1)
    edges, inv, counts = unique_rows(key, return_inverse=True, return_counts=True)
    return edges, inv.reshape(-1, 3), counts, he


def edge_triangles(T):
    """(edges, tri_edge, edge_tris) of a closed manifold mesh, whose every edge has exactly two
    triangles: edge_table's edges and tri_edge, and edge_tris (e, 2) the two triangles of each
    edge. map_surface builds it once for the passes that need the mesh's edge structure
    (dissection.make_shell_disc, linalg.ElementAssembly, the relaxation's preconditioner), which
    each sorted the 3m half-edges (or the 9m corner pairs) again."""
    edges, tri_edge, _, _ = edge_table(T)
    o = np.argsort(tri_edge.ravel(), kind="stable")
    return edges, tri_edge, (o // 3).reshape(-1, 2)


def components(n, T, edges=None):
    """(count, vertex labels) of the edge-connected components of T; `edges` (unique_edges(T))
    if known: the graph of the edges, not the product of the triangle-vertex incidence with its
    transpose, which costs several times as much (the same components, so the same labels)."""
    e = unique_edges(T) if edges is None else edges
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(A, directed=False)


def _boundary_loops(edges, counts):
    b = edges[counts == 1]
    if b.size == 0:
        return 0
    nv = int(b.max()) + 1
    A = sp.coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(nv, nv))
    used = np.unique(b)
    ncomp, lab = connected_components(A, directed=False)
    return np.unique(lab[used]).size


def orient_consistently(T, edges, tri_edge, he, order=None):
    """Flip triangles so every interior edge is traversed once each way. Returns (T, n_flipped) or
    raises MeshError if the surface is not orientable. T must be connected (check_closed_genus0
    checks that first). `order`: np.argsort(tri_edge.ravel(), kind="stable"), if known."""
    m = T.shape[0]
    e = tri_edge.ravel()
    t = np.repeat(np.arange(m), 3)
    fwd = (he[:, 0] < he[:, 1])  # direction of half-edge relative to sorted edge
    order = np.argsort(e, kind="stable") if order is None else order
    t_s, f_s = t[order], fwd[order]
    # every edge has exactly 2 half-edges here (manifold checked before)
    t1, t2 = t_s[0::2], t_s[1::2]
    same = f_s[0::2] == f_s[1::2]  # same direction -> the two triangles disagree
    if not same.any():
        # consistent already (the usual input): on a connected mesh the 2-colouring below keeps
        # every triangle, so it is skipped
        return T.copy(), 0
    # Orientation as a 2-colouring: triangle t in state s (0 kept, 1 flipped) is node 2t+s. A pair of
    # triangles that disagree on a shared edge must take opposite states, otherwise equal ones.
    s = same.astype(np.int64)
    r = np.concatenate([2 * t1, 2 * t1 + 1])
    c = np.concatenate([2 * t2 + s, 2 * t2 + 1 - s])
    A = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(2 * m, 2 * m))
    _, lab = connected_components(A, directed=False)
    if (lab[0::2] == lab[1::2]).any():
        bad = int((lab[0::2] == lab[1::2]).sum())
        raise MeshError(f"surface is not orientable: {bad} triangles cannot be oriented consistently")
    flip = lab[0::2] != lab[0]
    T = T.copy()
    T[flip] = T[flip][:, ::-1]
    return T, int(flip.sum())


def signed_volume(V, T):
    a, b, c = corners(V, T)
    return float(np.einsum("ij,ij->i", a, cross(b, c)).sum() / 6.0)


def check_closed_genus0(vertices, triangles, with_table=False):
    """Validate and repair the input of the boundary map.

    Parameters
    ----------
    vertices : (n, 3) array; triangles : (m, 3) integer array.
    with_table : also return the edge table of the returned T (edge_triangles' layout).

    Returns
    -------
    (V, T, info) or, with `with_table`, (V, T, info, (edges, tri_edge, edge_tris)): the welded
    vertices, the consistently outward triangles, and info listing the repairs made
    (welded_vertices, vertex_map, reoriented_triangles, degenerate_input_triangles). Raises
    MeshError naming the problem with counts.
    """
    V, T = validate_arrays(vertices, triangles)
    info = {"welded_vertices": 0, "reoriented_triangles": 0, "degenerate_input_triangles": 0}
    scale = float(np.ptp(V, axis=0).max())
    if not scale > 0:
        raise MeshError("all vertices coincide: the mesh has zero extent")
    V, T, vmap, table = _weld_cracks(V, T)
    info["welded_vertices"], info["vertex_map"] = int(len(vmap) - len(V)), vmap
    edges, tri_edge, counts, he = table
    _check_closed(V, T, edges, counts, scale)
    order = _check_manifold(V, T, edges, tri_edge, counts)
    T0 = T
    T, nf = orient_consistently(T, edges, tri_edge, he, order)
    flipped = T[:, 0] != T0[:, 0]
    if signed_volume(V, T) < 0:
        T = T[:, ::-1].copy()
        nf = T.shape[0] - nf
        flipped = ~flipped
    info["reoriented_triangles"] = int(nf)
    info["degenerate_input_triangles"] = int(zero_area(V, T, scale).sum())
    if not with_table:
        return V, T, info
    # a reversed triangle (c, b, a) has the sides (c, b), (b, a), (a, c): the ids of the
    # original's sides 1, 0, 2; each edge keeps its two triangles
    tri_edge = np.where(flipped[:, None], tri_edge[:, [1, 0, 2]], tri_edge)
    return V, T, info, (edges, tri_edge, (order // 3).reshape(-1, 2))


def _weld_cracks(V, T):
    """(V, T, vertex_map, edge_table(T)) with coincident vertices on boundary edges welded (an
    unwelded export, a triangle soup). Vertices the connectivity already keeps apart stay apart,
    e.g. a closed surface that touches itself at a point (welding would make it non-manifold)."""
    table = edge_table(T)
    e0, c0 = table[0], table[2]
    on_boundary = np.zeros(V.shape[0], dtype=bool)
    on_boundary[e0[c0 == 1].ravel()] = True
    T_in = T
    V, T, nw, vmap = weld_coincident(V, T, on_boundary)
    rep = (T[:, 0] == T[:, 1]) | (T[:, 1] == T[:, 2]) | (T[:, 0] == T[:, 2])
    if rep.any():
        raise MeshError(f"{int(rep.sum())} triangles collapse to an edge after welding coincident vertices")
    st = np.sort(T, axis=1)
    _, cnt = unique_rows(st, return_counts=True)
    if (cnt > 1).any():
        raise MeshError(f"non-manifold: {int((cnt > 1).sum())} duplicate faces (the same three vertices twice)")
    # nothing welded (the usual closed input): T is unchanged, so is its edge table
    if nw == 0:
        return V, T, vmap, table
    table = edge_table(T)
    if not (table[2] > 2).any():
        V, T, vmap, ns = _unweld_pinches(V, T, table[1], T_in, vmap)
        if ns:
            table = edge_table(T)
    return V, T, vmap, table


def _check_closed(V, T, edges, counts, scale):
    """Refuse holes (with any zero-area triangles named) and loose vertices."""
    nb = int((counts == 1).sum())
    if nb:
        loops = _boundary_loops(edges, counts)
        zero = np.flatnonzero(zero_area(V, T, scale))
        also = (f"; it also has {zero.size} zero-area triangle{'s' if zero.size != 1 else ''} "
                f"(e.g. {_sample(zero)})") if zero.size else ""
        raise MeshError(f"open surface: {loops} hole{'s' if loops != 1 else ''} ({nb} boundary edges); "
                        f"the mesh must be closed{also}; core.map_parts caps holes")
    n = V.shape[0]
    used = np.zeros(n, dtype=bool); used[T.ravel()] = True
    if not used.all():
        loose = np.flatnonzero(~used)
        raise MeshError(f"{loose.size} loose vertices are not used by any triangle (e.g. {_sample(loose)})")


def _check_manifold(V, T, edges, tri_edge, counts):
    """Refuse non-manifold edges, several components, touching sheets and genus > 0. Returns
    np.argsort(tri_edge.ravel(), kind="stable"): one sort of the half-edges by edge for the fans,
    the orientation and the returned table."""
    n = V.shape[0]
    nn = int((counts > 2).sum())
    ncomp, lab = components(n, T, edges)
    if nn:
        bad = edges[counts > 2]
        raise MeshError(f"non-manifold: {nn} edges are shared by more than two triangles (e.g. edge {tuple(int(x) for x in bad[0])})")
    if ncomp > 1:
        sizes = np.bincount(lab)
        raise MeshError(f"{ncomp} separate components (vertex counts {_sample(np.sort(sizes)[::-1])}); pick one part, or "
                        "map each on its own sphere with core.map_parts")
    # non-manifold vertices: the triangle fan around a vertex must be one cycle
    order = np.argsort(tri_edge.ravel(), kind="stable")
    nv_fan = np.bincount(_vertex_fans(n, T, tri_edge, order)[1], minlength=n)
    if (nv_fan > 1).any():
        bad = np.flatnonzero(nv_fan > 1)
        raise MeshError(f"non-manifold: {bad.size} vertices where separate sheets touch (e.g. vertices {_sample(bad)}); "
                        "core.map_parts splits them")
    chi = n - edges.shape[0] + T.shape[0]
    if chi != 2:
        g = (2 - chi) / 2
        gs = f"{int(g)}" if g == int(g) else f"{g}"
        raise MeshError(f"genus {gs}, needs genus 0 (Euler characteristic {chi}: V={n}, E={edges.shape[0]}, F={T.shape[0]})")
    return order


def zero_area(V, T, scale, area=None):
    """Triangles of zero area up to round-off (scale = the mesh's largest extent); `area`:
    triangle_areas(V, T), if known."""
    return 2 * (triangle_areas(V, T) if area is None else area) <= 1e-14 * scale * scale


def _unweld_pinches(V, T, tri_edge, T_in, vmap):
    """Undo the welds that glued a closed surface to itself at a point: an unwelded export (a
    triangle soup) of a surface that touches itself has all its corners on the boundary, so the
    weld also merges the touching point, which then has two fans (non-manifold). Such a welded
    vertex gets one vertex per fan again (never weld what the connectivity keeps apart).
    A vertex that was already non-manifold in the input is left for the check to refuse.
    Returns (V, T, vertex_map, number of vertices split off)."""
    n = V.shape[0]
    lab, fan_vertex = _vertex_fans(n, T, tri_edge)
    welded = np.bincount(vmap, minlength=n) > 1
    bad = (np.bincount(fan_vertex, minlength=n) > 1) & welded
    if not bad.any():
        return V, T, vmap, 0
    orig = np.asarray(T_in, dtype=np.int64).ravel()
    at = bad[fan_vertex[lab]]
    # an input vertex with corners in two fans was non-manifold as given: keep its weld (refused)
    pairs = unique_rows(np.stack([orig[at], lab[at]], axis=1))
    split_input = np.bincount(pairs[:, 0], minlength=vmap.size) > 1
    bad[vmap[split_input]] = False
    fans = np.flatnonzero(bad[fan_vertex])
    if fans.size == 0:
        return V, T, vmap, 0
    fans = fans[np.argsort(fan_vertex[fans], kind="stable")]
    fv = fan_vertex[fans]
    extra = fans[np.r_[False, fv[1:] == fv[:-1]]]      # every fan but a vertex's first
    target = fan_vertex.copy()
    target[extra] = n + np.arange(extra.size)
    T = target[lab].reshape(-1, 3)
    vmap = vmap.copy()
    vmap[orig] = T.ravel()
    return np.vstack([V, V[fan_vertex[extra]]]), T, vmap, int(extra.size)


def vertex_fan_count(n, T, tri_edge):
    """Number of edge-connected triangle fans around each vertex (1 for a manifold vertex)."""
    return np.bincount(_vertex_fans(n, T, tri_edge)[1], minlength=n)


def _vertex_fans(n, T, tri_edge, order=None):
    """(fan label of each corner 3t+c, vertex of each fan): the edge-connected triangle fans
    around each vertex of T, a mesh whose edges have at most two triangles each (every caller's:
    the closed manifold input, or part of it). The two half-edges of an edge join the corners at
    its two ends pairwise, found by one sort of the 3m half-edges (`order`, if known:
    np.argsort(tri_edge.ravel(), kind="stable"))."""
    m = T.shape[0]
    corner_v = T.ravel()
    e = tri_edge.ravel()
    o = np.argsort(e, kind="stable") if order is None else order
    pair = e[o[1:]] == e[o[:-1]]
    if (pair[1:] & pair[:-1]).any():
        raise ValueError("_vertex_fans needs every edge in at most two triangles")
    h1, h2 = o[:-1][pair], o[1:][pair]
    nxt = lambda h: h - h % 3 + (h % 3 + 1) % 3     # the corner at the half-edge's end
    same = corner_v[h1] == corner_v[h2]              # both half-edges run the same way
    r = np.concatenate([h1, nxt(h1)])
    c = np.concatenate([np.where(same, h2, nxt(h2)), np.where(same, nxt(h2), h2)])
    A = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(3 * m, 3 * m))
    k, lab = connected_components(A, directed=False)
    # a fan joins corners of one vertex only: each label names its vertex
    fan_vertex = np.empty(k, dtype=np.int64)
    fan_vertex[lab] = corner_v
    return lab, fan_vertex
