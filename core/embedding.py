"""A sphere embedding that is fold-free by construction (the fallback start of the boundary map).

The paper's lat-long chart (Sec. 2) crushes long protrusions: its Tutte start shrinks them
exponentially and the membrane solve cannot decompress them in bounded time. This module builds
a start that never folds, by a multi-resolution embedding (Shapiro & Tal 1998, "Polyhedron
realization for shape transformation"; Praun & Hoppe 2003, "Spherical parametrization and
remeshing"; Schmidt, Pieper & Kobbelt 2023, "Surface maps via adaptive triangulations"):

1. `simplify`: half-edge collapses v -> u that keep the link condition (u and v share exactly the
   two opposite vertices of their edge), one independent set of vertices per level (no two
   adjacent, low degree first), checked and applied with array operations, until a tetrahedron
   is left. A collapse only replaces v by u in v's star, so a level's result is a valid
   triangulated sphere exactly when no two collapses create the same edge (checked; clashing
   collapses are postponed to the next level).
2. The tetrahedron is placed on the unit sphere, positively oriented.
3. `embed`: levels are undone coarse to fine. Each re-inserted vertex v starts at the vertex u it
   was collapsed into, is pushed into the kernel of its 1-ring polygon on the sphere, then moved
   toward the ring's centroid direction. Every constraint det[p, a, b] > 0 (one per ring edge a-b)
   is linear in p, and p moves along straight segments (normalised afterwards, which keeps the
   sign), so the largest valid step is exact: no triangle ever gets det <= 0. The vertices of
   one level are independent (their rings are already placed), so a level is one vectorised step.
4. A few flip-free smoothing steps per level (each vertex toward its neighbours' mean; a move is
   kept only if none of its triangles drops below a floor relative to the mean), so that
   coarse-level crowding is not inherited exponentially by the finer levels.

The result goes to the flip-free membrane relaxation on the sphere (membrane.newton_sphere).
"""
import numpy as np
import scipy.sparse as sp


class EmbeddingError(RuntimeError):
    """The mesh could not be simplified to a tetrahedron (not a closed genus-0 triangulation)."""


def _adjacency(n, T):
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    A = ((A + A.T) > 0).astype(np.float64)
    return A.tocsr()


def _row_min(A, values, empty=np.inf):
    """min over each row's neighbours of `values` (CSR pattern of A)."""
    out = np.full(A.shape[0], empty)
    nz = np.diff(A.indptr) > 0
    if nz.any():
        out[nz] = np.minimum.reduceat(values[A.indices], A.indptr[:-1][nz])
    return out


def _edge_counts_ok(T, n):
    """Per triangle: True if each of its edges is used by exactly two triangles, once each way."""
    he = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    key_d = he[:, 0] * n + he[:, 1]
    key_u = np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1])
    _, inv_d, cnt_d = np.unique(key_d, return_inverse=True, return_counts=True)
    _, inv_u, cnt_u = np.unique(key_u, return_inverse=True, return_counts=True)
    ok = (cnt_d[inv_d] == 1) & (cnt_u[inv_u] == 2)
    return ok.reshape(3, -1).all(axis=0)


def simplify(T, n, seed=0):
    """Collapse the closed genus-0 triangulation (T, n vertices) to a tetrahedron.

    Returns (levels, T4): levels[k] = (v, u, T_k) from fine to coarse, where T_k are the
    triangles before the level's collapses v[i] -> u[i]; T4 is the remaining tetrahedron."""
    rng = np.random.default_rng(seed)
    T = np.asarray(T, dtype=np.int64)
    levels = []
    alive = np.zeros(n, dtype=bool); alive[np.unique(T)] = True
    jitter = rng.random(n)
    while alive.sum() > 4:
        A = _adjacency(n, T)
        deg = np.asarray(A.sum(axis=1)).ravel()
        # link condition per half-edge (v, u): exactly two common neighbours
        common = (A @ A).multiply(A).tocsr()
        Ac = A.tocoo()
        cnt = np.asarray(common[Ac.row, Ac.col]).ravel()
        ok_he = cnt == 2
        v_he, u_he = Ac.row[ok_he], Ac.col[ok_he]
        collapsible = np.zeros(n, dtype=bool); collapsible[v_he] = True
        if not collapsible.any():
            raise EmbeddingError(f"no collapse keeps the link condition with {int(alive.sum())} vertices left")
        # independent set: a collapsible vertex whose priority beats every collapsible neighbour;
        # three rounds, each excluding the chosen vertices and their neighbours
        prio = np.where(collapsible, deg + jitter, np.inf)
        chosen = np.zeros(n, dtype=bool)
        blocked = ~collapsible
        for _ in range(3):
            p = np.where(blocked, np.inf, prio)
            win = ~blocked & (p < _row_min(A, p))
            if not win.any():
                break
            chosen |= win
            blocked |= win | (A @ win.astype(np.float64) > 0)
        room = int(alive.sum()) - 4
        if chosen.sum() > room:
            keep = np.flatnonzero(chosen)[np.argsort(prio[chosen], kind="stable")[:room]]
            chosen[:] = False; chosen[keep] = True
        # target u: the valid neighbour of lowest degree
        sel = chosen[v_he]
        vv, uu = v_he[sel], u_he[sel]
        o = np.lexsort((deg[uu] + jitter[uu], vv))
        vv, uu = vv[o], uu[o]
        first = np.r_[True, vv[1:] != vv[:-1]]
        vv, uu = vv[first], uu[first]
        # apply; a collapse that clashes with another (a doubled edge) waits for the next level
        src = np.full(n, -1); src[vv] = np.arange(vv.size)
        tri_src = src[T].max(axis=1)
        act = np.ones(vv.size, dtype=bool)
        while True:
            mp = np.arange(n); mp[vv[act]] = uu[act]
            T2 = mp[T]
            keep = (T2[:, 0] != T2[:, 1]) & (T2[:, 1] != T2[:, 2]) & (T2[:, 2] != T2[:, 0])
            T2, ts = T2[keep], tri_src[keep]
            ok = _edge_counts_ok(T2, n)
            if ok.all():
                break
            bad = np.unique(ts[~ok & (ts >= 0)])
            if bad.size == 0:
                raise EmbeddingError("a level of collapses left a non-manifold edge")
            act[bad[1:]] = False    # the first of the clashing collapses stays (alone it is valid)
            if bad.size == 1:
                act[bad] = False
        if not act.any():
            raise EmbeddingError(f"no independent collapse left with {int(alive.sum())} vertices")
        levels.append((vv[act], uu[act], T))
        alive[vv[act]] = False
        T = T2
    return levels, T


def _det(P, T):
    return np.einsum("ij,ij->i", P[T[:, 0]], np.cross(P[T[:, 1]], P[T[:, 2]]))


def _star_rows(T, v_mask):
    """For the triangles of T that contain a marked vertex (one per triangle): (vertex, a, b) with
    the triangle's winding kept, i.e. det[p_vertex, p_a, p_b] > 0 in a valid embedding."""
    hit = v_mask[T]
    rows = np.flatnonzero(hit.any(axis=1))
    col = np.argmax(hit[rows], axis=1)
    t = T[rows]
    r = np.arange(rows.size)
    return t[r, col], t[r, (col + 1) % 3], t[r, (col + 2) % 3]


def _insert(P, T, v, u):
    """Place the vertices v (independent, rings already placed) inside the kernels of their rings."""
    n = P.shape[0]
    mark = np.zeros(n, dtype=bool); mark[v] = True
    c, a, b = _star_rows(T, mark)
    N = np.cross(P[a], P[b])                      # det[p, a, b] = p . N
    slot = np.full(n, -1); slot[v] = np.arange(v.size)
    k = slot[c]
    pu = P[u]
    # 1) off u into the wedge between u's two ring edges (the triangles with u in their ring edge)
    on_u = (a == u[k]) | (b == u[k])
    Nn = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    d = np.zeros((v.size, 3))
    np.add.at(d, k[on_u], Nn[on_u])
    d -= pu * np.einsum("ij,ij->i", d, pu)[:, None]
    base = np.where(on_u, 0.0, np.einsum("ij,ij->i", pu[k], N))   # 0 on the two wedge triangles
    rate = np.einsum("ij,ij->i", d[k], N)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = np.where(rate < 0, -base / rate, np.inf)
        tt = np.where(on_u & (rate <= 0), 0.0, tt)  # a wedge that does not open (degenerate)
    tmax = np.full(v.size, np.inf)
    np.minimum.at(tmax, k, tt)
    tmax = np.minimum(tmax, 1.0 / np.maximum(np.linalg.norm(d, axis=1), 1e-300))
    p0 = pu + 0.5 * tmax[:, None] * d
    # 2) toward the ring's centroid direction, by the largest valid step (constraints are linear)
    cen = np.zeros((v.size, 3))
    np.add.at(cen, k, P[a] + P[b])
    al = np.einsum("ij,ij->i", p0[k], N)
    be = np.einsum("ij,ij->i", cen[k], N) / np.maximum(np.linalg.norm(cen[k], axis=1), 1e-300)
    p0n = np.linalg.norm(p0, axis=1)
    al = al / p0n[k]
    with np.errstate(divide="ignore", invalid="ignore"):
        ss = np.where(be <= 0, al / (al - be), np.inf)   # be = 0: reaching it would flatten
    smax = np.full(v.size, np.inf)
    np.minimum.at(smax, k, ss)
    s = np.clip(0.5 * smax, 0.0, 1.0)[:, None]
    cn = cen / np.maximum(np.linalg.norm(cen, axis=1, keepdims=True), 1e-300)
    p = (1 - s) * (p0 / p0n[:, None]) + s * cn
    P[v] = p / np.linalg.norm(p, axis=1, keepdims=True)
    return P


def _smooth(P, T, A, verts, steps=3, omega=0.5, floor=0.05):
    """Flip-free smoothing: every vertex moves toward the normalised mean of its neighbours; a
    move is undone if one of its triangles would fall below min(its det, floor * mean det)."""
    if steps <= 0 or len(T) == 0:
        return P
    n = P.shape[0]
    det = _det(P, T)
    thr = np.minimum(det, floor * det.mean())
    for _ in range(steps):
        q = A @ P
        q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-300)
        # tangent part only: on a coarse level the neighbours' mean can point through the centre
        step = q[verts] - np.einsum("ij,ij->i", q[verts], P[verts])[:, None] * P[verts]
        Pn = P.copy()
        Pn[verts] = P[verts] + omega * step
        Pn[verts] /= np.linalg.norm(Pn[verts], axis=1, keepdims=True)
        moved = np.zeros(n, dtype=bool); moved[verts] = True
        for _ in range(50):
            dn = _det(Pn, T)
            bad = dn < thr
            if not bad.any():
                break
            back = np.unique(T[bad])
            back = back[moved[back]]
            if back.size == 0:
                break
            Pn[back] = P[back]; moved[back] = False
        else:
            Pn, dn = P, det
        if (dn < thr).any():  # cannot happen once every vertex is back; kept as a guard
            break
        P, det = Pn, dn
        thr = np.minimum(det, floor * det.mean())
    return P


_TET = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)


def _relax_level(P, Tk, V, material, iters):
    """A few flip-free membrane steps on one level's mesh (its own vertices, rest shapes from their
    3D positions): spreads area to where the 3D surface has it before the next level is inserted."""
    from . import membrane
    idx, Tl = np.unique(Tk, return_inverse=True)
    Tl = Tl.reshape(-1, 3)
    Vl = V[idx]
    A3 = 0.5 * np.linalg.norm(np.cross(Vl[Tl[:, 1]] - Vl[Tl[:, 0]], Vl[Tl[:, 2]] - Vl[Tl[:, 0]]), axis=1).sum()
    B, Ar, _ = membrane.rest_shapes(Vl, Tl, np.sqrt(4 * np.pi / max(A3, 1e-300)))
    Q, _, _ = membrane.newton_sphere(P[idx], Tl, B, Ar, material, iters=iters, tol=1e-4)
    if (_det(Q, Tl) > 0).all():
        P[idx] = Q
    return P


def embed(T, n, V=None, material=(1.0, 0.1), smooth_steps=3, relax_iters=5, relax_share=0.25,
          progress=None, seed=0):
    """Fold-free embedding of the closed genus-0 triangulation (T, n vertices) on the unit sphere:
    (n,3) positions with det[p0, p1, p2] > 0 for every triangle. Returns (P, info).

    With the 3D vertices V, levels with at most relax_share of the triangles also get relax_iters
    membrane steps (the coarse levels are cheap; they decide how area is shared between parts)."""
    T = np.asarray(T, dtype=np.int64)
    levels, T4 = simplify(T, n, seed)
    P = np.zeros((n, 3))
    vs = np.unique(T4)
    P[vs] = _TET
    if (_det(P, T4) <= 0).any():      # mirror: swap two corners
        P[vs[[0, 1]]] = P[vs[[1, 0]]]
    if (_det(P, T4) <= 0).any():
        raise EmbeddingError("the coarsest mesh is not a tetrahedron")
    alive = np.zeros(n, dtype=bool); alive[vs] = True
    L = len(levels)
    for i, (v, u, Tk) in enumerate(reversed(levels)):
        P = _insert(P, Tk, v, u)
        alive[v] = True
        if smooth_steps:
            A = _adjacency(n, Tk)
            P = _smooth(P, Tk, A, np.flatnonzero(alive), steps=smooth_steps)
        if V is not None and relax_iters and len(Tk) <= relax_share * len(T):
            P = _relax_level(P, Tk, V, material, relax_iters)
        if progress:
            progress((i + 1) / L)
    d = _det(P, T)
    info = {"levels": L, "min_det": float(d.min()) if d.size else 0.0,
            "folded": int((d <= 0).sum())}
    return P, info
