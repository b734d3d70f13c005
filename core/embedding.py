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
3. `embed`: levels are undone coarse to fine. Each re-inserted vertex v starts just off the
   vertex u it was collapsed into, inside the kernel of its 1-ring polygon on the sphere, then
   moves toward the kernel's analytic centre weighted by rest areas (damped Newton on
   sum_i w_i log det[p, a_i, b_i]). Every constraint det[p, a, b] > 0 (one per ring edge a-b) is
   linear in p and p moves along straight segments (normalised afterwards, which keeps the sign),
   so the largest valid step is exact: no triangle ever gets det <= 0. The vertices of one level
   are independent (their rings are already placed), so a level is one vectorised step.
4. Per level, a Gauss-Seidel smoothing sweep (the same analytic-centre move, one independent set
   of vertices at a time: exactly flip-free) and, on the coarse levels, a few membrane steps, so
   that area goes where the surface has it and coarse crowding is not inherited exponentially by
   the finer levels (the root cause of the crushed Tutte charts).

The result goes to the flip-free membrane relaxation on the sphere (membrane.newton_sphere).
"""
import numpy as np
import scipy.sparse as sp


class EmbeddingError(RuntimeError):
    """The mesh could not be simplified to a tetrahedron (not a closed genus-0 triangulation)."""


def _cross(a, b):
    """Row-wise cross product (np.cross costs ~50 us of axis handling per call on small arrays)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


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
    return np.einsum("ij,ij->i", P[T[:, 0]], _cross(P[T[:, 1]], P[T[:, 2]]))


def _wedge_start(P, c, a, b, N, v, u, slot):
    """Points just off u inside the kernel of v's ring: u sits on the kernel's boundary (its two
    ring edges pass through it), every other constraint is strict there (the fan from u is valid),
    so half the largest step along the wedge's bisector is strictly inside."""
    k = slot[c]
    pu = P[u]
    on_u = (a == u[k]) | (b == u[k])
    Nn = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    d = np.zeros((v.size, 3))
    np.add.at(d, k[on_u], Nn[on_u])
    d -= pu * np.einsum("ij,ij->i", d, pu)[:, None]
    base = np.where(on_u, 0.0, np.einsum("ij,ij->i", pu[k], N))
    rate = np.einsum("ij,ij->i", d[k], N)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = np.where(rate < 0, -base / rate, np.inf)
    tt = np.where(on_u & ~(rate > 0), 0.0, tt)       # a wedge that does not open: no step
    tmax = np.full(v.size, np.inf)
    np.minimum.at(tmax, k, tt)
    tmax = np.minimum(tmax, 1.0 / np.maximum(np.linalg.norm(d, axis=1), 1e-300))
    p = pu + 0.5 * tmax[:, None] * d
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _stars(T, weight, centre_ok):
    """Star rows (c, a, b, w) of every triangle corner whose vertex c passes `centre_ok`, with the
    triangle's winding kept (det[p_c, p_a, p_b] > 0 in a valid embedding), sorted by c."""
    c = T.T.ravel()
    a = T[:, [1, 2, 0]].T.ravel()
    b = T[:, [2, 0, 1]].T.ravel()
    w = np.tile(weight, 3)
    keep = centre_ok[c]
    c, a, b, w = c[keep], a[keep], b[keep], w[keep]
    o = np.argsort(c, kind="stable")
    return c[o], a[o], b[o], w[o]


def _centre(P, c, a, b, w, iters=3):
    """Move each vertex c (an independent set; its ring fixed) toward the weighted analytic centre
    of its ring's kernel, argmax sum_i w_i log det[p, a_i, b_i] (w = rest areas, so the star's chord
    areas follow the surface's). Damped Newton in the tangent plane; det_i is linear along each
    straight step, so the step is capped exactly before any det reaches 0. Rows sorted by c."""
    if c.size == 0:
        return P
    start = np.r_[0, np.flatnonzero(c[1:] != c[:-1]) + 1]
    verts = c[start]
    k = np.repeat(np.arange(start.size), np.diff(np.r_[start, c.size]))
    seg = lambda x: np.add.reduceat(x, start, axis=0)
    N = _cross(P[a], P[b])
    w = w / np.maximum(seg(w)[k], 1e-300)
    p = P[verts].copy()
    for _ in range(iters):
        d = np.einsum("ij,ij->i", p[k], N)
        if (d <= 0).any():      # never: every accepted step keeps d > 0
            break
        e = np.where(np.abs(p[:, [0]]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        q1 = _cross(p, e); q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
        q2 = _cross(p, q1)
        n1 = np.einsum("ij,ij->i", N, q1[k]) / d     # gradient of log d_i in the tangent plane
        n2 = np.einsum("ij,ij->i", N, q2[k]) / d
        g1, g2 = seg(-w * n1), seg(-w * n2)
        h11, h12, h22 = seg(w * n1 * n1), seg(w * n1 * n2), seg(w * n2 * n2)
        det2 = h11 * h22 - h12 * h12
        ok = det2 > 1e-300
        det2 = np.where(ok, det2, 1.0)
        x1 = np.where(ok, -(h22 * g1 - h12 * g2) / det2, -g1)
        x2 = np.where(ok, -(-h12 * g1 + h11 * g2) / det2, -g2)
        lam = np.sqrt(np.maximum(-(g1 * x1 + g2 * x2), 0.0))      # Newton decrement
        step = x1[:, None] * q1 + x2[:, None] * q2
        rate = np.einsum("ij,ij->i", step[k], N)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(rate < 0, -d / rate, np.inf)
        tmax = np.minimum.reduceat(tt, start)
        tau = np.minimum(1.0 / (1.0 + lam), 0.5 * tmax)
        p = p + tau[:, None] * step
        p /= np.linalg.norm(p, axis=1, keepdims=True)
    d = np.einsum("ij,ij->i", p[k], N)
    good = np.logical_and.reduceat(d > 0, start)
    P[verts[good]] = p[good]
    return P


def _insert(P, T, v, u, weight, iters=4):
    """Place the vertices v (independent, rings already placed): off u into the kernel, then toward
    the kernel's weighted analytic centre."""
    n = P.shape[0]
    mark = np.zeros(n, dtype=bool); mark[v] = True
    c, a, b, w = _stars(T, weight, mark)
    slot = np.full(n, -1); slot[v] = np.arange(v.size)
    P[v] = _wedge_start(P, c, a, b, _cross(P[a], P[b]), v, u, slot)
    return _centre(P, c, a, b, w, iters)


def _colour_classes(A, verts, seed=0):
    """Partition `verts` into independent sets of the graph A (Luby rounds, random priorities)."""
    n = A.shape[0]
    rng = np.random.default_rng(seed)
    left = np.zeros(n, dtype=bool); left[verts] = True
    prio = rng.random(n)
    out = []
    while left.any():
        p = np.where(left, prio, np.inf)
        win = left & (p < _row_min(A, p))
        out.append(np.flatnonzero(win))
        left &= ~win
    return out


def _smooth(P, T, A, verts, weight, sweeps=1, iters=2):
    """Flip-free smoothing: Gauss-Seidel sweeps over independent sets, each vertex toward the
    weighted analytic centre of its ring's kernel (exactly flip-free, see _centre)."""
    n = P.shape[0]
    classes = _colour_classes(A, verts)
    colour = np.full(n, -1)
    for j, cls in enumerate(classes):
        colour[cls] = j
    c, a, b, w = _stars(T, weight, colour >= 0)
    o = np.argsort(colour[c], kind="stable")     # by colour, then (stable) by vertex
    c, a, b, w = c[o], a[o], b[o], w[o]
    cuts = np.searchsorted(colour[c], np.arange(len(classes) + 1))
    for _ in range(sweeps):
        for j in range(len(classes)):
            sl = slice(cuts[j], cuts[j + 1])
            P = _centre(P, c[sl], a[sl], b[sl], w[sl], iters)
    return P


_TET = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)


def _relax_level(P, Tk, V, material, iters):
    """A few flip-free membrane steps on one level's mesh (its own vertices, rest shapes from their
    3D positions): spreads area to where the 3D surface has it before the next level is inserted."""
    from . import membrane
    idx, Tl = np.unique(Tk, return_inverse=True)
    Tl = Tl.reshape(-1, 3)
    Vl = V[idx]
    A3 = 0.5 * np.linalg.norm(_cross(Vl[Tl[:, 1]] - Vl[Tl[:, 0]], Vl[Tl[:, 2]] - Vl[Tl[:, 0]]), axis=1).sum()
    B, Ar, _ = membrane.rest_shapes(Vl, Tl, np.sqrt(4 * np.pi / max(A3, 1e-300)))
    Q, _, _ = membrane.newton_sphere(P[idx], Tl, B, Ar, material, max_steps=iters, tol=1e-4)
    if (_det(Q, Tl) > 0).all():
        P[idx] = Q
    return P


def _rest_weight(V, T):
    """Rest areas of a level's triangles (its surviving vertices keep their 3D positions), floored
    so that flat coarse triangles still get a share."""
    if V is None:
        return np.ones(len(T))
    ar = 0.5 * np.linalg.norm(_cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    return np.maximum(ar, 1e-3 * ar.mean() if ar.size else 1.0)


def embed(T, n, V=None, material=(1.0, 0.1), sweeps=2, relax_iters=8, relax_share=0.05,
          relax_max=1000, progress=None, seed=0):
    """Fold-free embedding of the closed genus-0 triangulation (T, n vertices) on the unit sphere:
    (n,3) positions with det[p0, p1, p2] > 0 for every triangle. Returns (P, info).

    With the 3D vertices V, the local solves weight triangles by their rest area, and levels with
    at most relax_share of the triangles (and at most relax_max) also get relax_iters membrane
    steps: the coarse levels are cheap and decide how area is shared between parts (on a
    12k-triangle quadruped, membrane steps on every level up to 10% of the triangles lowered the
    start energy 576 -> 310 but cost 1 s; up to 1000 triangles they cost ~0.1-0.3 s). The
    smoothing sweeps matter most on the finest levels: on a 99k-triangle octopus, no sweep on the
    two finest levels left a start energy of 8.4e6, one sweep 1.1e4, two sweeps 1.0e3."""
    T = np.asarray(T, dtype=np.int64)
    levels, T4 = simplify(T, n, seed)
    if progress:
        progress(0.15)    # simplification costs about a sixth of the whole (measured at 12k-99k)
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
        w = _rest_weight(V, Tk)
        P = _insert(P, Tk, v, u, w)
        alive[v] = True
        if sweeps:
            P = _smooth(P, Tk, _adjacency(n, Tk), np.flatnonzero(alive), w, sweeps)
        if V is not None and relax_iters and len(Tk) <= min(relax_share * len(T), relax_max):
            P = _relax_level(P, Tk, V, material, relax_iters)
        if progress:
            progress(0.15 + 0.85 * (i + 1) / L)
    d = _det(P, T)
    info = {"levels": L, "min_det": float(d.min()) if d.size else 0.0,
            "folded": int((d <= 0).sum())}
    return P, info
