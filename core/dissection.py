"""Dissection of the surface (paper Sec. 2.1; docs/method.md steps 1-4).

Poles S and N at the extremes of an axis; caps = BFS rings 0..K around each pole; a shortest path
S -> N (Dijkstra, edge-length weights) that becomes the meridian theta = 0; the path peel (triangles
touching a path vertex outside the caps); and the cut-out shell, made a topological disc.

The region between the caps ("band" = peel + shell), cut open along the path, is a disc whose
boundary is the rectangle of the plane of stretch; `cut_band` builds it with the path vertices
duplicated (left copy theta = 0, right copy theta = 2 pi).
"""
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra, connected_components

from .mesh import MeshError, unique_rows, unique_edges
from .linalg import row_norm


class DissectionError(RuntimeError):
    """The chosen poles / cap layers do not give a valid dissection (caller retries)."""


def adjacency(n, T, V=None, edges=None):
    """(edge-length adjacency, unique edges) of T; `edges`: unique_edges(T), if known."""
    e = unique_edges(T) if edges is None else edges
    w = np.ones(len(e)) if V is None else row_norm(V[e[:, 0]] - V[e[:, 1]])
    A = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return A.tocsr(), e


def bfs_distance(A, src):
    """Hop distance (int64) of every vertex from `src` in the graph A; -1 where unreachable."""
    d = dijkstra(A, unweighted=True, indices=src)
    return np.where(np.isfinite(d), d, -1).astype(np.int64)


def branch_tips(A, src):
    """Number of tips the surface has seen from vertex `src`: connected plateaus of local maxima
    of the hop distance from it (vertices no neighbour of which is farther). A tube, however bent
    or coiled, has one (its other end), and so has a round shape; a shape with limbs has one per
    limb at least."""
    A = A.tocsr()
    d = bfs_distance(A, src)
    has = np.diff(A.indptr) > 0
    far = np.full(len(d), -1)
    far[has] = np.maximum.reduceat(d[A.indices], A.indptr[:-1][has])
    top = np.flatnonzero(d >= far)
    return int(connected_components(A[top][:, top], directed=False)[0])


# principal moments within this share of the largest are one: their axis is not the shape's
AXIS_TIE = 1e-8


def _principal_axis(V):
    """The axis of the largest principal moment. The moments are summed without BLAS (whose
    kernels and threads sum in other orders), and where the largest is shared (a round or a
    cubic shape) the axis is the first of z, y, x nearest its eigenspace, not one rounding picks."""
    X = V - V.mean(axis=0)
    C = np.array([[float((X[:, i] * X[:, j]).sum()) for j in range(3)] for i in range(3)])
    w, U = np.linalg.eigh(C)
    top = U[:, w >= w[-1] - AXIS_TIE * abs(w[-1])]
    if top.shape[1] == 1:
        return top[:, 0]
    if top.shape[1] == 3:
        return np.array([0.0, 0.0, 1.0])
    proj = [top @ (top.T @ e) for e in np.eye(3)[::-1]]
    k = int(np.argmax([np.sqrt((p * p).sum()) for p in proj]))
    return proj[k] / np.sqrt((proj[k] * proj[k]).sum())


def pole_frame(V, axis):
    """Unit axis vector from the user's choice: None (principal axis), 'x'/'y'/'z', or a 3-vector."""
    if axis is None:
        a = _principal_axis(V)
        # a deterministic sign: prefer the larger positive component
        if a[np.argmax(np.abs(a))] < 0:
            a = -a
        return a
    if isinstance(axis, str):
        key = axis.lower().lstrip("+")
        if key not in ("x", "y", "z"):
            raise MeshError(f"axis must be None, 'x', 'y', 'z' or a 3-vector, got {axis!r}")
        return np.eye(3)["xyz".index(key)]
    a = np.asarray(axis, dtype=float).ravel()
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise MeshError(f"axis must be a non-zero 3-vector, got {axis!r}")
    return a / np.linalg.norm(a)


def boundary_loop(T_sub):
    """Ordered vertices of the single boundary loop of a triangle set, or None if the boundary is
    not exactly one simple loop. Half-edges keep the triangles' winding."""
    he = np.concatenate([T_sub[:, [0, 1]], T_sub[:, [1, 2]], T_sub[:, [2, 0]]])
    key = np.sort(he, axis=1)
    _, inv, cnt = unique_rows(key, return_inverse=True, return_counts=True)
    b = he[cnt[inv.ravel()] == 1]
    if len(b) < 3 or np.unique(b[:, 0]).size != len(b):
        return None
    nxt = dict(zip(b[:, 0].tolist(), b[:, 1].tolist()))
    loop = [int(b[0, 0])]
    for _ in range(len(b)):
        v = nxt[loop[-1]]
        if v == loop[0]:
            break
        loop.append(v)
    return np.array(loop) if len(loop) == len(b) else None


def _disc_loop(T_sub):
    """The boundary loop of T_sub (boundary_loop) if T_sub is a disc, else None."""
    if len(T_sub) == 0:
        return None
    vs = np.unique(T_sub)
    e = unique_edges(T_sub)
    return boundary_loop(T_sub) if vs.size - len(e) + len(T_sub) == 1 else None


def _is_disc(T_sub):
    return _disc_loop(T_sub) is not None


def cap_rings(T, dist, K, edges):
    """Check the cap of K layers around a pole.

    Parameters
    ----------
    T : (m, 3) int array
    dist : (n,) int array
        Hop distance from the pole (bfs_distance).
    K : int
        Layers.
    edges : (e, 2) int array, optional
        unique_edges(T), if known.

    Returns
    -------
    list of int arrays
        Rings 1..K, each ordered in the cap boundary's winding; DissectionError says why not.
    """
    rings = []
    tri_d = dist[T]
    for k in range(1, K + 1):
        inside = (tri_d <= k).all(axis=1)
        loop = _disc_loop(T[inside])
        if loop is None:
            raise DissectionError(f"cap of {k} layers is not a disc")
        ring = np.flatnonzero(dist == k)
        if loop.size != ring.size or not np.all(dist[loop] == k):
            raise DissectionError(f"ring {k} is not a simple cycle")
        # no chord: the only edges among ring-k vertices are the loop's own edges
        both = (dist[edges[:, 0]] == k) & (dist[edges[:, 1]] == k)
        if int(both.sum()) != ring.size:
            raise DissectionError(f"ring {k} has {int(both.sum()) - ring.size} chords")
        if ((tri_d == k).all(axis=1)).any():
            raise DissectionError(f"ring {k} bounds a triangle")
        rings.append(loop)
    return rings


def band_path(A_len, T, dS, dN, KS, KN, south, north):
    """Shortest path S -> N that descends the caps ring by ring and crosses the band between the
    outer rings without touching them elsewhere.

    Parameters
    ----------
    A_len : sparse (n, n)
        Edge-length adjacency (adjacency).
    T : (m, 3) int array
    dS, dN : (n,) int arrays
        Hop distances from the poles.
    KS, KN : int
        The caps' layers.
    south, north : int
        The poles.

    Returns
    -------
    (p,) int array
        The path's vertices, south to north.
    """
    n = A_len.shape[0]
    ringS, ringN = dS == KS, dN == KN
    allowed = (dS >= KS) & (dN >= KN)
    A = A_len.tocoo()
    keep = allowed[A.row] & allowed[A.col] & ~(ringS[A.row] & ringS[A.col]) & ~(ringN[A.row] & ringN[A.col])
    # ring-to-ring edges may only be used directly when the rings are adjacent (keep them)
    r, c, w = A.row[keep], A.col[keep], A.data[keep]
    # A super source joined to ring KS, each edge costing that vertex's distance from S, so the
    # whole path (descent + band + ascent) is short, not just the part in the band.
    dSw = dijkstra(A_len, indices=south)
    dNw = dijkstra(A_len, indices=north)
    VpS = np.flatnonzero(ringS)
    G = sp.coo_matrix((np.r_[w, dSw[VpS] + 1e-12], (np.r_[r, np.full(VpS.size, n)], np.r_[c, VpS])),
                      shape=(n + 1, n + 1)).tocsr()
    d, pred = dijkstra(G, directed=True, indices=n, return_predecessors=True)
    VpN = np.flatnonzero(ringN)
    if not np.isfinite(d[VpN]).any():
        raise DissectionError("the band between the caps does not connect them")
    b = VpN[np.argmin(d[VpN] + dNw[VpN])]
    mid = [int(b)]
    while pred[mid[-1]] != n:
        mid.append(int(pred[mid[-1]]))
    mid = mid[::-1]
    return np.r_[_descend(A_len, dS, mid[0])[::-1], np.asarray(mid[1:-1], dtype=np.int64),
                 _descend(A_len, dN, mid[-1])].astype(np.int64)


def _descend(A, dist, v):
    """Monotone walk v -> pole choosing a neighbour one ring closer each step (so path vertex k of
    the cap lies on ring k)."""
    out = [int(v)]
    indptr, ind, w = A.indptr, A.indices, A.data
    while dist[out[-1]] > 0:
        u = out[-1]
        nb = ind[indptr[u]:indptr[u + 1]]
        ww = w[indptr[u]:indptr[u + 1]]
        ok = dist[nb] == dist[u] - 1
        out.append(int(nb[ok][np.argmin(ww[ok])]))
    return np.array(out)


def path_sides(T, path):
    """Which side of the path each triangle corner on it lies: triangles around a path vertex split
    into two fans at the two path edges, found as components of the corner graph.

    Parameters
    ----------
    T : (m, 3) int array
    path : (p,) int array
        Vertex indices S .. N.

    Returns
    -------
    (m, 3) int array
        Per corner that is an inner path vertex (not a pole): +1 if its triangle lies left of
        the directed path S -> N, -1 if right; 0 elsewhere. DissectionError if the path does not
        split the triangles around it into two sides.
    """
    m = T.shape[0]
    n = int(T.max()) + 1
    on_path = np.zeros(n, dtype=bool); on_path[path[1:-1]] = True
    pe = np.sort(np.stack([path[:-1], path[1:]], axis=1), axis=1)
    pkey = set((pe[:, 0] * n + pe[:, 1]).tolist())
    pkeys = np.array(sorted(pkey), dtype=np.int64)
    t_idx, c_idx = np.nonzero(on_path[T])
    side = np.zeros((m, 3), dtype=np.int8)
    if t_idx.size == 0:
        return side
    v = T[t_idx, c_idx]
    a = T[t_idx, (c_idx + 1) % 3]  # the corner's two incident edges: (v, a) and (v, b)
    b = T[t_idx, (c_idx + 2) % 3]
    nodes = np.arange(t_idx.size)
    ka = np.minimum(v, a) * n + np.maximum(v, a)
    kb = np.minimum(v, b) * n + np.maximum(v, b)
    # join corners sharing the same (vertex, non-path edge)
    keys = np.r_[ka, kb]
    ok = ~np.isin(keys, pkeys)
    keys, nid = keys[ok], np.r_[nodes, nodes][ok]
    o = np.argsort(keys, kind="stable")
    ks, ns = keys[o], nid[o]
    same = ks[1:] == ks[:-1]
    G = sp.coo_matrix((np.ones(int(same.sum())), (ns[:-1][same], ns[1:][same])), shape=(nodes.size,) * 2)
    _, lab = connected_components(G, directed=False)
    # seeds: a triangle whose winding contains the directed path edge p_i -> p_{i+1} lies on its left
    nxt = np.full(n, -1); nxt[path[:-1]] = path[1:]
    prv = np.full(n, -1); prv[path[1:]] = path[:-1]
    left_seed = (nxt[v] == a) | (prv[v] == b)   # edge v->a is p_i->p_{i+1}, or b->v is p_{i-1}->p_i
    right_seed = (nxt[v] == b) | (prv[v] == a)
    is_left = np.zeros(lab.max() + 1, dtype=bool); is_left[lab[left_seed]] = True
    is_right = np.zeros(lab.max() + 1, dtype=bool); is_right[lab[right_seed]] = True
    if (is_left & is_right).any():
        raise DissectionError("the path does not split the triangles around it into two sides")
    side[t_idx, c_idx] = np.where(is_left[lab], 1, -1)
    return side


def make_shell_disc(T, labels, shell_label, peel_label, max_rounds=50, table=None):
    """Move shell triangles into the peel until the shell is one disc: keep the largest component
    and release triangles at pinched (non-manifold) vertices.

    Parameters
    ----------
    T : (m, 3) int array
    labels : (m,) int array
        Part labels, changed in place and returned.
    shell_label, peel_label : int
    max_rounds : int
    table : (edges, tri_edge, edge_tris), optional
        mesh.edge_triangles of the whole closed mesh T: a round then counts the shell's edges
        per mesh edge instead of sorting its half-edges (the same labels, faster).

    Returns
    -------
    (m,) int array
        The labels.
    """
    from .mesh import edge_table, vertex_fan_count
    nv = int(T.max()) + 1 if table is not None else 0
    for _ in range(max_rounds):
        idx = np.flatnonzero(labels == shell_label)
        if idx.size == 0:
            return labels
        sub = T[idx]
        if table is None:
            vs, inv = np.unique(sub, return_inverse=True)
            sub = inv.reshape(-1, 3)
            edges, tri_edge, counts, _ = edge_table(sub)
            # edge-connected components of the shell triangles
            te = tri_edge.ravel(); tt = np.repeat(np.arange(len(sub)), 3)
            o = np.argsort(te, kind="stable"); s_e, s_t = te[o], tt[o]
            same = s_e[1:] == s_e[:-1]
            pairs = s_t[:-1][same], s_t[1:][same]
            n_verts, n_edges, nv = vs.size, len(edges), vs.size
        else:
            edges, te_all, edge_tris = table
            tri_edge = te_all[idx]
            counts = np.bincount(tri_edge.ravel(), minlength=len(edges))
            # an edge with both its triangles in the shell joins them (local indices)
            local = np.full(len(T), -1); local[idx] = np.arange(idx.size)
            both = edge_tris[counts == 2]
            pairs = local[both[:, 0]], local[both[:, 1]]
            used = np.zeros(nv, dtype=bool); used[sub] = True
            n_verts, n_edges = int(used.sum()), int(np.count_nonzero(counts))
        G = sp.coo_matrix((np.ones(pairs[0].size), pairs), shape=(len(sub),) * 2)
        nc, lab = connected_components(G, directed=False)
        changed = False
        if nc > 1:
            big = np.argmax(np.bincount(lab))
            labels[idx[lab != big]] = peel_label
            changed = True
        else:
            # a pinch is on the shell's boundary (inside, every edge has both triangles): only
            # the triangles there are searched
            b = np.unique(edges[counts == 1])
            near = np.isin(sub, b).any(axis=1)
            fans = vertex_fan_count(nv, sub[near], tri_edge[near])
            pinched = b[fans[b] > 1]
            if pinched.size:
                labels[idx[np.isin(sub, pinched).any(axis=1)]] = peel_label
                changed = True
            elif n_verts - n_edges + len(sub) != 1:
                raise DissectionError("shell is not a disc")
        if not changed:
            return labels
    raise DissectionError("could not make the shell a disc")
