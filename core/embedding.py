"""A sphere embedding that is fold-free by construction (the fallback start of the boundary map).

The paper's lat-long chart (Sec. 2) crushes long protrusions: its Tutte start shrinks them
exponentially and the membrane solve cannot decompress them in bounded time. This module builds
a start that never folds, by a multi-resolution embedding (Shapiro & Tal 1998, "Polyhedron
realization for shape transformation"; Praun & Hoppe 2003, "Spherical parametrization and
remeshing"; Schmidt, Pieper & Kobbelt 2023, "Surface maps via adaptive triangulations"):

1. `simplify`: half-edge collapses v -> u that keep the link condition (u and v share exactly the
   two opposite vertices of their edge), one independent set of vertices per level (no two
   adjacent, the cheapest collapses first, u the valid neighbour of least quadric error: Garland
   & Heckbert 1997), checked and applied with array operations, until a tetrahedron is left. A
   collapse only replaces v by u in v's star, so a level's result is a valid triangulated sphere
   exactly when no two collapses create the same edge (checked; clashing collapses are postponed
   to the next level). Only vertices standing for at most a few times the median area collapse
   (1.5 times on the coarse levels), so the coarse levels spend their vertices on the surface's
   area, not on where it was finely cut.
2. The tetrahedron is placed on the unit sphere, positively oriented.
3. `embed`: levels are undone coarse to fine, each with its own membrane energy (paper Sec. 2.2,
   the energy of membrane.newton_sphere): rest shapes from the surviving vertices, rest areas
   from the fine surface each coarse triangle stands for (area mass carried through the
   collapses). Each re-inserted vertex v starts just off the vertex u it was collapsed into,
   inside the kernel of its 1-ring polygon on the sphere, moves to the kernel's analytic centre
   (damped Newton on sum_i w_i log det[p, a_i, b_i]) and then to the minimum of its star's
   membrane energy plus an area term (the relaxation's, kappa). Every constraint det[p, a, b] > 0
   (one per ring edge a-b) is linear in p and p moves along straight segments (normalised
   afterwards, which keeps the sign), so the largest valid step is exact: no triangle ever gets
   det <= 0. The vertices of one level are independent (their rings are already placed), so a
   level is one vectorised step.
4. Per level, Gauss-Seidel sweeps of the same local energy minimisation (one independent set of
   vertices at a time: exactly flip-free) and, on the small levels, membrane steps on the whole
   level (newton_sphere, with the same area term), which move area between parts: so coarse
   crowding is not inherited exponentially by the finer levels (the root cause of the crushed
   Tutte charts) and the start is near the rest shape.

The result goes to the flip-free membrane relaxation on the sphere (membrane.newton_sphere).
"""
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import membrane
from .linalg import cross as _cross, row_norm, triangle_areas


class EmbeddingError(RuntimeError):
    """The mesh could not be simplified to a tetrahedron (not a closed genus-0 triangulation)."""


def _take(X, i):
    """X[i] along the first axis (np.take is much faster than fancy indexing on (r, 3) arrays)."""
    return X.take(i, axis=0)


def _run_starts(c):
    """Where the runs of equal values of the non-empty sorted c start (without np.r_, whose
    fixed cost shows on the small calls of a colour class)."""
    return np.flatnonzero(np.concatenate(([True], c[1:] != c[:-1])))


def _adjacency(n, T, oriented=False):
    """Vertex adjacency (n, n) of the triangles T (CSR, sorted indices, entries 1.0). `oriented`:
    T is known to use every edge exactly once each way (a closed oriented manifold, as every level
    of simplify is), so its half-edges alone are the symmetric pattern: no transpose and sum."""
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    if oriented:
        return A
    A = ((A + A.T) > 0).astype(np.float64)
    return A.tocsr()


def _neighbours(A, rows):
    """The CSR pattern of A on `rows`: (column indices, each row's offset into them, counts)."""
    cnt = A.indptr[rows + 1] - A.indptr[rows]
    off = np.cumsum(cnt) - cnt
    return A.indices[np.arange(cnt.sum()) + np.repeat(A.indptr[rows] - off, cnt)], off, cnt


def _edge_counts_ok(T, n):
    """Per triangle: True if each of its edges is used by exactly two triangles, once each way."""
    a, b = T.T.ravel(), T[:, [1, 2, 0]].T.ravel()          # half-edges a -> b
    key = np.minimum(a, b) * n + np.maximum(a, b)
    o = np.argsort(key)
    ks = key[o]
    run = np.cumsum(np.r_[True, ks[1:] != ks[:-1]]) - 1
    # two half-edges per edge, one each way (one sort instead of a unique per direction)
    ok_run = (np.bincount(run) == 2) & (np.bincount(run, (a < b)[o]) == 1)
    ok = np.empty(key.size, dtype=bool)
    ok[o] = ok_run[run]
    return ok.reshape(3, -1).all(axis=0)


_QI, _QJ = np.triu_indices(4)          # the 10 entries of a symmetric 4x4 quadric


def _quadrics(V, T, n):
    """Per vertex the quadric sum_t area_t p_t p_t' of the planes p_t = [normal, -normal.x0] of
    its triangles (Garland & Heckbert 1997), as its 10 upper entries (n, 10)."""
    nrm = _cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    a2 = np.linalg.norm(nrm, axis=1)
    unit = nrm / np.maximum(a2, 1e-300)[:, None]
    p = np.concatenate([unit, -np.einsum("ij,ij->i", unit, V[T[:, 0]])[:, None]], axis=1)
    K = (0.5 * a2)[:, None] * p[:, _QI] * p[:, _QJ]
    idx = T.T.ravel()
    return np.stack([np.bincount(idx, np.tile(K[:, c], 3), minlength=n) for c in range(10)], axis=1)


def _monomials(V):
    """Per vertex x = [V, 1]: the products x_i x_j (i <= j, doubled off the diagonal), so that
    x' Q x is a row-wise dot product with the 10 upper entries of Q."""
    X = np.concatenate([V, np.ones((len(V), 1))], axis=1)
    return X[:, _QI] * X[:, _QJ] * np.where(_QI == _QJ, 1.0, 2.0)


_DIAG3 = [int(np.flatnonzero((_QI == k) & (_QJ == k))[0]) for k in range(3)]


def _vertex_terms(Q, M, idx=slice(None)):
    """Per vertex (of idx): its quadric error x' Q x and the area its quadric carries. M is read
    in its own column-major layout, so an update gives the bits of a full evaluation."""
    Qi = Q[idx]
    return np.einsum("ij,ij->i", Qi, np.asfortranarray(M[idx])), Qi[:, _DIAG3].sum(axis=1)


def _collapse_cost(Q, M, V, v, u, own, area):
    """Per half-edge v -> u: the area-weighted RMS distance of u from the planes v and u stand
    for, plus 1e-3 x the edge length (ties on flat parts go to the shorter edge). u's own
    terms (its error u' Q_u u and area: `own`, `area`, _vertex_terms) are per vertex: only v's
    quadric is gathered per half-edge."""
    err = np.einsum("ij,ij->i", _take(Q, v), _take(M, u)) + own[u]
    d = _take(V, v) - _take(V, u)
    return (np.sqrt(np.maximum(err, 0) / np.maximum(area[v] + area[u], 1e-300))
            + 1e-3 * np.sqrt(np.einsum("ij,ij->i", d, d)))


@dataclass
class _Quadrics:
    """The quadrics of simplify's vertices: Q (n, 10) upper entries, M the monomials of the
    positions V, and per vertex its own error and the area its quadric stands for."""
    V: np.ndarray
    Q: np.ndarray
    M: np.ndarray
    own: np.ndarray
    stands: np.ndarray

    @classmethod
    def of(cls, V, T, n):
        Q, M = _quadrics(V, T, n), _monomials(V)
        return cls(V, Q, M, *_vertex_terms(Q, M))

    def merge(self, v, u):
        """u now stands for v's triangles too."""
        np.add.at(self.Q, u, self.Q[v])
        changed = np.unique(u)
        self.own[changed], self.stands[changed] = _vertex_terms(self.Q, self.M, changed)


def simplify(T, n, seed=0, V=None, rounds=6, adjacency=None, area_cap=1.5):
    """Collapse the closed genus-0 triangulation (T, n vertices) to a tetrahedron.

    Parameters
    ----------
    T : (m, 3) int array
        Triangles of a closed genus-0 triangulation on n vertices.
    n : int
        Number of vertices.
    seed : int
        Seed of the tie-breaking jitter.
    V : (n, 3) array, optional
        Vertex positions. With them each vertex goes into the valid neighbour of least quadric
        error (Garland & Heckbert 1997; ties by edge length) and cheap collapses go first among
        vertices of equal degree, so the coarse levels keep the surface's shape. Without them,
        into the neighbour of lowest degree (topology only).
    rounds : int
        Rounds of the independent-set selection per level.
    adjacency : list, optional
        Receives each level's vertex adjacency (of T_k).
    area_cap : float
        With V, a level collapses only vertices that stand for at most area_cap (1 + s / 2)
        times the median area of the live vertices (s: the share of the input's vertices still
        live), so the coarse levels spend their vertices on area, not on where the input was
        finely cut. None or 0: no cap.

    Returns
    -------
    levels : list of (v, u, T_k)
        From fine to coarse: T_k are the triangles before the level's collapses v[i] -> u[i].
    T4 : (4, 3) int array
        The remaining tetrahedron.
    """
    rng = np.random.default_rng(seed)
    T = np.asarray(T, dtype=np.int64)
    levels = []
    alive = np.zeros(n, dtype=bool); alive[np.unique(T)] = True
    n_live = int(alive.sum())
    jitter = rng.random(n)
    quad = None if V is None else _Quadrics.of(V, T, n)
    oriented = bool(_edge_counts_ok(T, n).all())    # then so is every level (checked below)
    while alive.sum() > 4:
        A = _adjacency(n, T, oriented)
        deg = np.diff(A.indptr).astype(np.float64)
        cap = None
        if area_cap and quad is not None:
            cap = area_cap * (1 + 0.5 * alive.sum() / n_live) * np.median(quad.stands[alive])
        v_he, u_he, collapsible = _collapsible(A, n, quad, cap)
        if not collapsible.any():
            raise EmbeddingError(f"no collapse keeps the link condition with {int(alive.sum())} vertices left")
        prio, key = _priorities(deg, jitter, collapsible, v_he, u_he, quad, n)
        chosen = _independent_set(A, prio, collapsible, rounds, int(alive.sum()) - 4)
        sel = chosen[v_he]
        vv, uu = _targets(v_he[sel], u_he[sel], key[sel])
        act, T2 = _apply_collapses(T, vv, uu, n)
        if not act.any():
            raise EmbeddingError(f"no independent collapse left with {int(alive.sum())} vertices")
        levels.append((vv[act], uu[act], T))
        if adjacency is not None:
            adjacency.append(A)
        alive[vv[act]] = False
        if quad is not None:
            quad.merge(vv[act], uu[act])
        T = T2
    return levels, T


def _collapsible(A, n, quad, cap):
    """The half-edges v -> u that keep the link condition (u and v share exactly two
    neighbours), only from vertices standing for at most `cap` area when any does; and the mask
    of their v."""
    common = (A @ A).multiply(A).tocsr()
    Ac = A.tocoo()
    common.sort_indices()
    if common.nnz == A.nnz and A.has_sorted_indices:   # a subset of A's pattern, as large
        cnt = common.data        # in A's order
    else:
        cnt = np.asarray(common[Ac.row, Ac.col]).ravel()
    ok_he = cnt == 2
    collapsible = np.zeros(n, dtype=bool); collapsible[Ac.row[ok_he]] = True
    if cap is not None:
        small = collapsible & (quad.stands <= cap)
        if small.any():      # else every collapsible vertex is large: the level takes them
            collapsible = small
            ok_he &= small[Ac.row]
    return Ac.row[ok_he], Ac.col[ok_he], collapsible


def _priorities(deg, jitter, collapsible, v_he, u_he, quad, n):
    """Per vertex its priority for the independent set (degree first, which keeps the levels'
    valences even, then its cheapest collapse), and per half-edge the key of its target u (the
    cheapest valid neighbour; without positions the one of lowest degree)."""
    if quad is None:
        return np.where(collapsible, deg + jitter, np.inf), deg[u_he] + jitter[u_he]
    cost = _collapse_cost(quad.Q, quad.M, quad.V, v_he, u_he, quad.own, quad.stands)
    short = np.full(n, np.inf)     # v_he is sorted (A's row order): runs, not ufunc.at
    if v_he.size:
        st = _run_starts(v_he)
        short[v_he[st]] = np.minimum.reduceat(cost, st)
    rel = np.minimum(short / max(np.median(cost), 1e-300), 3.0)
    return np.where(collapsible, deg + rel + 1e-3 * jitter, np.inf), cost


def _independent_set(A, prio, collapsible, rounds, room):
    """Collapsible vertices whose priority beats every open neighbour's, in a few rounds, each
    excluding the chosen vertices and their neighbours; at most `room` of them."""
    chosen = np.zeros(len(prio), dtype=bool)
    blocked = ~collapsible
    for _ in range(rounds):
        # only the rows still open (after the first round a few)
        p = np.where(blocked, np.inf, prio)
        cand = np.flatnonzero(~blocked)
        nb, off, cnt = _neighbours(A, cand)
        nbmin = np.full(cand.size, np.inf)
        has = cnt > 0
        if has.any():
            nbmin[has] = np.minimum.reduceat(p[nb], off[has])
        w = cand[p[cand] < nbmin]
        if not w.size:
            break
        chosen[w] = True
        blocked[w] = True
        blocked[_neighbours(A, w)[0]] = True
    if chosen.sum() > room:
        keep = np.flatnonzero(chosen)[np.argsort(prio[chosen], kind="stable")[:room]]
        chosen[:] = False; chosen[keep] = True
    return chosen


def _targets(vv, uu, key):
    """Per v (vv sorted: runs) its first half-edge of least key, as a stable sort would pick."""
    if not vv.size:
        return vv, uu
    head = np.empty(vv.size, dtype=bool)
    head[0] = True
    np.not_equal(vv[1:], vv[:-1], out=head[1:])
    st = np.flatnonzero(head)
    run = np.cumsum(head) - 1
    hit = np.flatnonzero(key == np.minimum.reduceat(key, st)[run])
    pick = hit[_run_starts(run[hit])]
    return vv[pick], uu[pick]


def _apply_collapses(T, vv, uu, n):
    """Apply the collapses vv -> uu to T; one that clashes with another (a doubled edge) waits
    for the next level. Returns (mask of the collapses applied, the new triangles)."""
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
            return act, T2
        bad = np.unique(ts[~ok & (ts >= 0)])
        if bad.size == 0:
            raise EmbeddingError("a level of collapses left a non-manifold edge")
        act[bad[1:]] = False    # the first of the clashing collapses stays (alone it is valid)
        if bad.size == 1:
            act[bad] = False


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
    d = np.empty((v.size, 3))
    ku, Nu = k[on_u], Nn[on_u]
    for j in range(3):          # (bincount: the sums of np.add.at, in a fraction of its time)
        d[:, j] = np.bincount(ku, Nu[:, j], minlength=v.size)
    d -= pu * np.einsum("ij,ij->i", d, pu)[:, None]
    base = np.where(on_u, 0.0, np.einsum("ij,ij->i", _take(pu, k), N))
    rate = np.einsum("ij,ij->i", _take(d, k), N)
    tt = np.divide(-base, rate, out=np.full(rate.size, np.inf), where=rate < 0)
    tt = np.where(on_u & ~(rate > 0), 0.0, tt)       # a wedge that does not open: no step
    tmax = np.full(v.size, np.inf)
    st = _run_starts(k)         # each vertex's rows are contiguous
    tmax[k[st]] = np.minimum.reduceat(tt, st)
    tmax = np.minimum(tmax, 1.0 / np.maximum(np.linalg.norm(d, axis=1), 1e-300))
    p = pu + 0.5 * tmax[:, None] * d
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _tangent_frames(p):
    """Orthonormal tangent frames (q1, q2) at the unit vectors p: q1 = p x e normalised, with
    e = (1, 0, 0) where |p_x| < 0.9, else (0, 1, 0); q2 = p x q1. The cross with e written out
    (the same numbers as the general cross product and norm, in half the time)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    m = np.abs(x) < 0.9
    q1 = np.empty_like(p)
    q1[:, 0] = np.where(m, 0.0, -z)
    q1[:, 1] = np.where(m, z, 0.0)
    q1[:, 2] = np.where(m, -y, x)
    q1 /= row_norm(q1)[:, None]
    return q1, _cross(p, q1)


def _centre(P, c, a, b, w, iters=3):
    """Move each vertex c (an independent set; its ring fixed) toward the weighted analytic centre
    of its ring's kernel, argmax sum_i w_i log det[p, a_i, b_i] (w = rest areas, so the star's chord
    areas follow the surface's). Damped Newton in the tangent plane; det_i is linear along each
    straight step, so the step is capped exactly before any det reaches 0. Each c's rows are
    contiguous."""
    if c.size == 0:
        return P
    start = _run_starts(c)
    verts = c[start]
    k = np.repeat(np.arange(start.size), np.diff(np.append(start, c.size)))
    seg = lambda x: np.add.reduceat(x, start, axis=0)
    N = _cross(_take(P, a), _take(P, b))
    w = w / np.maximum(seg(w)[k], 1e-300)
    p = P[verts].copy()
    for _ in range(iters):
        d = np.einsum("ij,ij->i", _take(p, k), N)
        if (d <= 0).any():      # never: every accepted step keeps d > 0
            break
        q1, q2 = _tangent_frames(p)
        n1 = np.einsum("ij,ij->i", N, _take(q1, k)) / d     # gradient of log d_i in the tangent plane
        n2 = np.einsum("ij,ij->i", N, _take(q2, k)) / d
        g1, g2 = seg(-w * n1), seg(-w * n2)
        h11, h12, h22 = seg(w * n1 * n1), seg(w * n1 * n2), seg(w * n2 * n2)
        det2 = h11 * h22 - h12 * h12
        ok = det2 > 1e-300
        det2 = np.where(ok, det2, 1.0)
        x1 = np.where(ok, -(h22 * g1 - h12 * g2) / det2, -g1)
        x2 = np.where(ok, -(-h12 * g1 + h11 * g2) / det2, -g2)
        lam = np.sqrt(np.maximum(-(g1 * x1 + g2 * x2), 0.0))      # Newton decrement
        step = x1[:, None] * q1 + x2[:, None] * q2
        rate = np.einsum("ij,ij->i", _take(step, k), N)
        tt = np.divide(-d, rate, out=np.full(rate.size, np.inf), where=rate < 0)
        tmax = np.minimum.reduceat(tt, start)
        tau = np.minimum(1.0 / (1.0 + lam), 0.5 * tmax)
        p = p + tau[:, None] * step
        p /= np.linalg.norm(p, axis=1, keepdims=True)
    d = np.einsum("ij,ij->i", _take(p, k), N)
    good = np.logical_and.reduceat(d > 0, start)
    P[verts[good]] = p[good]
    return P


def _colour_classes(A, verts, seed=0):
    """Partition `verts` into independent sets of the graph A: greedy colouring in parallel
    rounds (Jones & Plassmann 1993): each round, the uncoloured vertices whose random priority
    beats every uncoloured neighbour take the smallest colour no neighbour has (a bit mask per
    vertex). Fewer, larger sets than one set per Luby round, so fewer passes of the local moves.
    Each round works on the graph of the still uncoloured vertices, which shrinks geometrically."""
    n = A.shape[0]
    rng = np.random.default_rng(seed)
    prio_all = rng.random(n)
    verts = np.asarray(verts)
    colour = np.full(n, -1, dtype=np.int64)
    # the induced subgraph on the uncoloured vertices: ids (global), its CSR pattern
    ids = np.unique(verts)
    cnt = np.diff(A.indptr)[ids]
    off = np.cumsum(cnt) - cnt
    ind = A.indices[np.arange(cnt.sum()) + np.repeat(A.indptr[ids] - off, cnt)]
    new = np.full(n, -1); new[ids] = np.arange(ids.size)
    ind = new[ind]
    inside = ind >= 0
    row = np.repeat(np.arange(ids.size), cnt)[inside]
    ind = ind[inside]
    ptr = np.r_[0, np.cumsum(np.bincount(row, minlength=ids.size))]
    prio = prio_all[ids]
    used = np.zeros(ids.size, dtype=np.uint64)
    for rnd in range(n + 1):
        if ids.size == 0:
            break
        m = ids.size
        deg = np.diff(ptr)
        nbmin = np.full(m, np.inf)
        nz = deg > 0
        if nz.any():
            nbmin[nz] = np.minimum.reduceat(prio[ind], ptr[:-1][nz])
        win = prio < nbmin
        w = np.flatnonzero(win)
        free = ~used[w]
        low = free & (~free + np.uint64(1))               # lowest clear bit of `used`
        c = np.where(free > 0, np.log2(np.maximum(low, 1).astype(np.float64)).astype(np.int64),
                     64 + rnd)       # 64 neighbour colours taken: a colour of this round alone
        colour[ids[w]] = c
        row = np.repeat(np.arange(m), deg)
        cw = np.full(m, -1, dtype=np.int64); cw[w] = c
        cn = cw[ind]              # the colour each edge's head took this round (-1: none)
        hit = (cn >= 0) & (cn < 64)
        bits = np.zeros(m, dtype=np.uint64)
        np.bitwise_or.at(bits, row[hit], np.left_shift(np.uint64(1), cn[hit].astype(np.uint64)))
        used |= bits
        # drop the coloured vertices: keep the rows and columns of the others
        keep = ~win
        new = np.cumsum(keep) - 1
        ek = keep[row] & keep[ind]
        ind = new[ind[ek]]
        ptr = np.r_[0, np.cumsum(np.bincount(new[row[ek]], minlength=int(keep.sum())))]
        ids, prio, used = ids[keep], prio[keep], used[keep]
    cols = colour[verts]
    o = np.argsort(cols, kind="stable")
    cols, vs = cols[o], verts[o]
    cut = np.flatnonzero(np.r_[True, cols[1:] != cols[:-1], True])
    return [np.sort(vs[a:b]) for a, b in zip(cut[:-1], cut[1:])]


def _colour_inserted(A, colour, v, spare):
    """Colour the vertices v just re-inserted (independent; every neighbour coloured) with the
    lowest colour none of their neighbours has (`spare` when all 64 are taken: the v are
    independent, so they may share it). A collapse v -> u only adds edges between the surviving
    vertices, so a colouring of the coarser level stays proper on the finer one: each level's
    colouring is the last one plus its inserted vertices, one pass over their rows instead of a
    colouring of the whole level (_colour_classes)."""
    nb, off, _ = _neighbours(A, v)
    cn = colour[nb]
    bit = np.where((cn >= 0) & (cn < 64), np.left_shift(np.uint64(1), np.clip(cn, 0, 63).astype(np.uint64)),
                   np.uint64(0))
    used = np.bitwise_or.reduceat(bit, off) if v.size else bit[:0]
    free = ~used
    low = free & (~free + np.uint64(1))               # lowest clear bit of `used`
    colour[v] = np.where(free > 0, np.log2(np.maximum(low, 1).astype(np.float64)).astype(np.int64), spare)
    return colour


_TET = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)
_EQUILATERAL = np.array([[1.0, 0.5], [0.0, np.sqrt(3) / 2]])


def _level_masses(T, levels, area):
    """Per level, the fine area each triangle stands for: a collapse v -> u removes the two
    triangles on the edge u-v and hands their area to the triangles of v's star that survive (in
    proportion to their own), so every level holds the whole surface's area and a coarse
    triangle's share is that of the fine triangles it replaced. Returns [mass of T_k] per level."""
    out = []
    mass = area
    for v, u, Tk in levels:
        out.append(mass)
        n = int(max(Tk.max(), v.max()) + 1)
        mp = np.arange(n); mp[v] = u
        T2 = mp[Tk]
        keep = (T2[:, 0] != T2[:, 1]) & (T2[:, 1] != T2[:, 2]) & (T2[:, 2] != T2[:, 0])
        src = np.full(n, -1); src[v] = np.arange(v.size)
        owner = src[Tk].max(axis=1)          # a triangle holds at most one v (independent set)
        lost = np.bincount(owner[~keep], mass[~keep], minlength=v.size)
        fan = keep & (owner >= 0)
        fan_mass = np.bincount(owner[fan], mass[fan], minlength=v.size)
        grow = np.ones(len(Tk))
        grow[fan] += lost[owner[fan]] / np.maximum(fan_mass[owner[fan]], 1e-300)
        mass = (mass * grow)[keep]
    return out


def _level_rest(V, Tk, mass):
    """Rest shapes (B, areas) of one level's triangles for the membrane energy, scaled to a total of
    4 pi (the unit sphere). Shapes come from the surviving vertices' 3D positions (equilateral
    without V); areas are the fine areas the triangles stand for (_level_masses). With their own
    3D area instead, a thin limb's coarse triangles are slivers of small area, the limb is crushed
    on the coarse levels and every finer level inherits it."""
    m = len(Tk)
    if V is None:
        B = np.broadcast_to(np.linalg.inv(_EQUILATERAL), (m, 2, 2)).copy()
        Ar = np.full(m, np.sqrt(3) / 4)
    else:
        B, Ar, _ = membrane.rest_shapes(V, Tk)
    target = mass * (4 * np.pi / mass.sum())
    B = B / np.sqrt(target / Ar)[:, None, None]
    return B, target


def _corner_rows(Tk, B, Ar, centre_ok, colour=None):
    """Corner rows of the triangles around the vertices c passing `centre_ok`, sorted by c (with
    `colour`, a per-vertex colour: by colour, then by c, as _smooth takes them; one sort instead
    of two): (c, a, b) keeps the winding (det[p_c, p_a, p_b] > 0 in a valid embedding); with
    F = [p1-p0, p2-p0] B = p_c g' + p_a g_a' + p_b g_b' (rows of [-(B0+B1); B0; B1]), the row also
    holds A and the products of g, g_a, g_b that _membrane_move needs (so |F|^2 is a quadratic in
    p_c without forming F). Each vertex's rows are contiguous, in the order of its corners."""
    m = len(Tk)
    c = Tk.T.ravel()
    keep = np.flatnonzero(centre_ok[c])
    ck = c[keep]
    if colour is not None:
        ck = colour[ck] * np.int64(len(centre_ok)) + ck
    # made unique by the position, so the default sort gives the stable order (in a quarter of
    # a stable sort's time)
    keep = keep[np.argsort(ck * np.int64(keep.size) + np.arange(keep.size))]
    t = keep % m
    G = [-(B[:, 0] + B[:, 1]), B[:, 0], B[:, 1]]            # g of each corner, (m, 2) each
    dot = lambda x, y: x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1]
    sq = [dot(g, g) for g in G]
    pr = [dot(G[1], G[2]), dot(G[2], G[0]), dot(G[0], G[1])]  # pr[i]: the two corners other than i
    # per corner j: |g|^2, g.g_a, g.g_b, |g_a|^2, |g_b|^2, g_a.g_b with a = j+1, b = j+2
    tab = np.empty((3, m, 6))
    for i in range(3):
        for col, x in enumerate((sq[i], pr[(i + 2) % 3], pr[(i + 1) % 3], sq[(i + 1) % 3],
                                 sq[(i + 2) % 3], pr[i])):
            tab[i, :, col] = x
    # corner j * m + t of triangle t: its c, and a, b the next two corners of t
    nxt = np.concatenate([Tk[:, 1], Tk[:, 2], Tk[:, 0]])
    nxt2 = np.concatenate([Tk[:, 2], Tk[:, 0], Tk[:, 1]])
    return c[keep], nxt.take(keep), nxt2.take(keep), Ar.take(t), _take(tab.reshape(3 * m, 6), keep)


def _star_energy(s, J, A, start, C10, C01, kappa):
    """Per vertex (rows sorted by it, `start` its first rows): its star's membrane energy from the
    rows' |F|^2 = s and J, plus _membrane_move's area term; inf if a J <= 0. (In-place updates of
    fresh temporaries, in the order of W = (C10 + C01 J^-2) s + C10 (J^-2 - 3) + C01 (J^2 - 3)
    + kappa (J + 1/J - 2): the same numbers with fewer allocations.)"""
    pos = J > 0
    valid = pos.all()          # (usually: then no masks)
    Js = J if valid else np.where(pos, J, 1.0)
    Js2 = Js * Js
    Jm2 = 1.0 / Js2
    W = C01 * Jm2
    W += C10
    W *= s
    t = Jm2 - 3
    if C10 != 1.0:             # (a product with 1.0 is exact)
        t *= C10
    W += t
    Js2 -= 3
    Js2 *= C01
    W += Js2
    if kappa:
        Jk = 1.0 / Js
        Jk += Js
        Jk -= 2.0
        Jk *= kappa
        W += Jk
    W *= A
    return np.add.reduceat(W if valid else np.where(pos, W, np.inf), start)


@dataclass
class _Stars:
    """The stars of _membrane_move's vertices, per corner row: k its vertex (0 .. nv - 1), start
    each vertex's first row, A the rest areas, N = dJ/dp, gg = |g|^2, Rg = R g and RRg = |R|^2 +
    |g|^2 (R = p_a g_a' + p_b g_b'), so |F|^2 = RRg + 2 x.Rg for a unit x; seg sums rows per vertex."""
    k: np.ndarray
    start: np.ndarray
    verts: np.ndarray
    A: np.ndarray
    A2: np.ndarray
    N: np.ndarray
    gg: np.ndarray
    Rg: np.ndarray
    RRg: np.ndarray
    seg: object

    @classmethod
    def of(cls, P, rows):
        c, a, b, A, gp = rows
        head = np.empty(c.size, dtype=bool)
        head[0] = True
        np.not_equal(c[1:], c[:-1], out=head[1:])
        start = np.flatnonzero(head)
        k = np.cumsum(head) - 1
        pa, pb = P.take(a, axis=0), P.take(b, axis=0)
        A2 = 2 * A
        N = _cross(pa, pb)
        N /= A2[:, None]
        Rg = pa * gp[:, 1:2]
        Rg += pb * gp[:, 2:3]
        RRg = 2 * np.einsum("ij,ij->i", pa, pb)
        RRg *= gp[:, 5]
        RRg += gp[:, 3] + gp[:, 4]
        RRg += gp[:, 0]
        # (in-place updates of fresh temporaries: the same numbers with fewer allocations)
        return cls(k, start, c[start], A, A2, N, gp[:, 0], Rg, RRg, _row_sums(k, start, c.size))


def _row_sums(k, start, rows):
    """Per-vertex sums of (rows, w) arrays whose rows are grouped by vertex: a sparse product
    (much faster than np.add.reduceat here), or below 800 vertices a bincount per column, the
    same sums without the cost of building the matrix."""
    nv = start.size
    if nv > 800:
        ind = np.arange(rows, dtype=np.int32)       # (int32: scipy copies no indices)
        S = sp.csr_matrix((np.ones(rows), ind, np.append(start, rows).astype(np.int32)),
                          shape=(nv, rows))
        return lambda x: S @ x

    def seg(x):
        out = np.empty((nv, x.shape[1]))
        for j in range(x.shape[1]):
            out[:, j] = np.bincount(k, x[:, j], minlength=nv)
        return out
    return seg


def _membrane_move(P, rows, material, iters, gain=None, kappa=0.0):
    """Move each vertex c (an independent set: no triangle holds two of them) toward the minimum of
    the membrane energy of its star, the others fixed: damped Gauss-Newton in the tangent plane
    (the same Hessian terms as newton_sphere, per vertex in closed form). J = det[p, a, b] / (2 A)
    is linear in p, so the step is capped exactly before any J reaches 0, and a trial is
    accepted only if the star's energy drops (Armijo): no triangle ever folds. `kappa` adds an
    area term kappa (J + 1/J - 2) = 2 kappa (cosh log J - 1), which is newton_sphere's kappa
    (log J)^2 near J = 1, convex in J and free of logarithms. `gain` (per vertex, optional)
    receives the relative energy decrease. Returns P."""
    if rows[0].size == 0:
        return P
    st = _Stars.of(P, rows)
    p = P.take(st.verts, axis=0)
    pk = p.take(st.k, axis=0)
    s = 2 * np.einsum("ij,ij->i", st.Rg, pk)
    s += st.RRg                                           # |F|^2
    J = np.einsum("ij,ij->i", st.N, pk)
    e = _star_energy(s, J, st.A, st.start, *material, kappa)
    e0 = e.copy() if gain is not None else None
    for it in range(iters):
        if it:
            pk = p.take(st.k, axis=0)
        step, dd, dec, good = _move_direction(st, p, pk, s, J, np.isfinite(e), material, kappa)
        took = _move_search(st, step, dd, dec, good, s, J, e, material, kappa)
        mv = took > 0
        if mv.all():     # (usually: the same formula without the masks)
            p = (p + took[:, None] * step) / np.sqrt(1.0 + took ** 2 * dd)[:, None]
        else:
            p[mv] = ((p[mv] + took[mv, None] * step[mv])
                     / np.sqrt(1.0 + took[mv] ** 2 * dd[mv])[:, None])
    P[st.verts] = p
    if gain is not None:
        gain[st.verts] = 1.0 - e / np.where(e0 > 0, e0, 1.0)
    return P


def _move_direction(st, p, pk, s, J, ok, material, kappa):
    """The Gauss-Newton step of each vertex in its tangent plane: (step (nv, 3), its squared
    length, the decrement g.x, where it is usable)."""
    C10, C01 = material
    k = st.k
    Js = J if ok.all() else np.where(ok[k], J, 1.0)
    Jm2 = 1.0 / (Js * Js)
    Jm3 = Jm2 / Js
    Ws = C01 * Jm2
    Ws += C10
    WJ = 2 * Js
    WJ -= 2 * s * Jm3
    WJ *= C01
    WJ += -2 * C10 * Jm3
    WJJ = 6 * s * Jm2
    WJJ *= Jm2
    WJJ += 2
    WJJ *= C01
    WJJ += 6 * C10 * Jm2 * Jm2
    np.multiply(WJJ, 1 / 3, out=WJJ, where=Js < 1)
    # as newton_sphere: a third of the barrier's curvature lets a crushed J double per step
    if kappa:
        WJ += kappa * (1.0 - Jm2)
        WJJ += 2.0 * kappa * Jm3
    q1, q2 = _tangent_frames(p)
    N, A = st.N, st.A
    n1, n2 = np.einsum("ij,ij->i", N, q1.take(k, axis=0)), np.einsum("ij,ij->i", N, q2.take(k, axis=0))
    AWs2 = st.A2 * Ws
    cols = np.empty((k.size, 7))     # row-major: the sparse product reads it faster
    gv = st.gg[:, None] * pk
    gv += st.Rg
    gv *= AWs2[:, None]
    np.multiply(N, (A * WJ)[:, None], out=cols[:, :3])
    cols[:, :3] += gv
    aw = A * WJJ
    np.multiply(AWs2, st.gg, out=cols[:, 3])
    an1 = aw * n1
    np.multiply(an1, n1, out=cols[:, 4])
    aw *= n2
    np.multiply(aw, n2, out=cols[:, 5])
    np.multiply(an1, n2, out=cols[:, 6])
    sums = st.seg(cols)
    grad, iso = sums[:, :3], sums[:, 3]
    h11, h22, h12 = iso + sums[:, 4], iso + sums[:, 5], sums[:, 6]
    g1, g2 = np.einsum("ij,ij->i", grad, q1), np.einsum("ij,ij->i", grad, q2)
    det2 = h11 * h22 - h12 * h12
    good = ok & (det2 > 1e-300)
    det2 = np.where(good, det2, 1.0)
    x1 = np.where(good, -(h22 * g1 - h12 * g2) / det2, 0.0)
    x2 = np.where(good, -(-h12 * g1 + h11 * g2) / det2, 0.0)
    step = x1[:, None] * q1 + x2[:, None] * q2
    return step, x1 * x1 + x2 * x2, g1 * x1 + g2 * x2, good


def _move_search(st, step, dd, dec, good, s, J, e, material, kappa):
    """Armijo backtracking of every vertex along its step from the largest flip-free one; the
    trial x = (p + t d) / sqrt(1 + t^2 |d|^2) gives J and |F|^2 in closed form from per-row
    scalars. Updates s, J and e in place where a trial is taken; returns each vertex's step."""
    k, start, A, RRg = st.k, st.start, st.A, st.RRg
    nv = start.size
    stepk = step.take(k, axis=0)
    rate, rgs2 = np.einsum("ij,ij->i", stepk, st.N), 2 * np.einsum("ij,ij->i", stepk, st.Rg)
    # (np.divide's `where` instead of np.errstate, whose context costs a call's time)
    tt = np.divide(-J, rate, out=np.full(k.size, np.inf), where=rate < 0)
    tau = np.minimum(1.0, 0.9 * np.minimum.reduceat(tt, start))
    todo = good & (dec < 0)
    took = np.zeros(nv)
    ds = s - RRg         # s moves only where a vertex is placed, and then it leaves `todo`
    for ls in range(6):
        if not todo.any():
            break
        nr = (1.0 / np.sqrt(1.0 + tau * tau * dd))     # per vertex, then per row
        if ls == 0:
            vi, ri, kk, sti = slice(None), slice(None), k, start
        else:     # only the rows of the vertices still to place
            vi = np.flatnonzero(todo)
            ri = np.flatnonzero(todo[k])
            kk = k[ri]
            sti = _run_starts(kk)
        tk, nr = tau.take(kk), nr.take(kk)
        Jn = tk * rate[ri]
        Jn += J[ri]
        Jn *= nr
        sn = tk * rgs2[ri]
        sn += ds[ri]
        sn *= nr
        sn += RRg[ri]
        en = _star_energy(sn, Jn, A[ri], sti, *material, kappa)
        acc = todo[vi] & (en <= e[vi] + 1e-4 * tau[vi] * dec[vi])
        if ls == 0:
            e[acc], took[acc] = en[acc], tau[acc]
            r = acc.take(k)
            s[r], J[r] = sn[r], Jn[r]
            todo[acc] = False
        else:
            av = vi[acc]
            e[av], took[av] = en[acc], tau[av]
            mark = np.zeros(nv, dtype=bool); mark[av] = True
            r = mark[kk]
            s[ri[r]], J[ri[r]] = sn[r], Jn[r]
            todo[av] = False
        tau *= 0.5
    return took


def _smooth(P, Tk, B, Ar, A, verts, material, sweeps, iters=1, tol=None, rows=None, colour=None,
            kappa=0.0):
    """Nonlinear Gauss-Seidel on the membrane energy: sweeps over independent sets of `verts`,
    each vertex to the energy minimum of its star (exactly flip-free, see _membrane_move). It
    removes the local (high-frequency) excess of an insertion; the global share of area between
    parts is left to the membrane steps on whole levels (embed). With `tol`, a sweep after the
    first moves only the vertices whose star energy fell by more than the fraction `tol` in the
    sweep before (the others are near their local minimum). `rows`: _corner_rows of Tk for all
    its vertices when `verts` are all of them (embed builds them once per level for _insert too).
    `colour`: a proper colouring of A on `verts` (embed's, see _colour_inserted), whose colour
    classes are the independent sets (None: _colour_classes). `kappa`: _membrane_move's area term."""
    n = P.shape[0]
    if colour is None:
        classes = _colour_classes(A, verts)
    else:
        cv = colour[verts]
        o = np.argsort(cv, kind="stable")
        cut = np.flatnonzero(np.r_[True, cv[o][1:] != cv[o][:-1], True])
        classes = [verts[o[a:b]] for a, b in zip(cut[:-1], cut[1:])]
    colour = np.full(n, -1)
    for j, cls in enumerate(classes):
        colour[cls] = j
    if rows is None:
        rows = _corner_rows(Tk, B, Ar, colour >= 0)
    cr = colour[rows[0]]
    if (cr[1:] < cr[:-1]).any():     # by colour, then (stable) by vertex (embed's come so)
        o = np.argsort(cr, kind="stable")
        rows = tuple(_take(r, o) for r in rows)
        cr = cr[o]
    cuts = np.searchsorted(cr, np.arange(len(classes) + 1))
    first = np.zeros(n, dtype=np.int64)
    count = np.bincount(rows[0], minlength=n)
    c = rows[0]
    head = np.r_[True, c[1:] != c[:-1]]
    first[c[head]] = np.flatnonzero(head)
    active = np.ones(n, dtype=bool)
    gain = np.zeros(n) if tol is not None else None
    for sweep in range(sweeps):
        if sweep == 0 or tol is None:      # every vertex moves: the colour classes in order
            for j in range(len(classes)):
                r = tuple(x[cuts[j]:cuts[j + 1]] for x in rows)
                P = _membrane_move(P, r, material, iters, gain, kappa)
        else:
            for sub in _stages(A, classes, active):
                cnt = count[sub]
                off = np.cumsum(cnt) - cnt
                idx = np.arange(cnt.sum()) + np.repeat(first[sub] - off, cnt)
                r = tuple(_take(x, idx) for x in rows)
                P = _membrane_move(P, r, material, iters, gain, kappa)
        if tol is None or sweep == sweeps - 1:
            continue
        moved = gain > tol
        # only the vertices that still gained: gains are spread, not concentrated where the
        # excess is, so adding their neighbours would keep nearly all of them active
        active = moved
        gain[:] = 0.0
        if not active[verts].any():
            break
    return P


def _stages(A, classes, active):
    """The active vertices of the colour classes, regrouped into as few independent sets as the
    sweep's order allows: a vertex goes into the stage after the latest of its active neighbours
    of earlier colours. Each vertex then sees exactly the neighbour positions it sees colour by
    colour (earlier colours moved, later ones not), so the sweep is the same to the bit, in fewer
    calls: the later sweeps move a few scattered vertices per colour, and a call has a fixed
    overhead whatever its size."""
    stage = np.full(A.shape[0], -1, dtype=np.int64)
    subs = []
    for cls in classes:
        sub = cls[active[cls]]
        if sub.size == 0:
            continue
        nb, off, _ = _neighbours(A, sub)      # (every vertex of a closed mesh has some)
        stage[sub] = np.maximum.reduceat(stage[nb], off) + 1   # later colours: still -1
        subs.append(sub)
    if not subs:
        return []
    allv = np.concatenate(subs)
    st = stage[allv]
    o = np.argsort(st, kind="stable")
    allv, st = allv[o], st[o]
    cut = np.flatnonzero(np.concatenate(([True], st[1:] != st[:-1], [True])))
    return [allv[a:b] for a, b in zip(cut[:-1], cut[1:])]


def _insert(P, Tk, B, Ar, v, u, material, iters=2, rows=None, kappa=0.0):
    """Place the vertices v (independent, rings already placed): off u into the kernel, to the
    kernel's analytic centre weighted by rest areas (well inside it), then to the minimum of their
    stars' membrane energy (`iters` iterations each). `rows`: _corner_rows of all of Tk's
    vertices, of which v's are taken (each vertex's rows stay contiguous). `kappa`:
    _membrane_move's area term. The stars (c, a, b, rest area) are the corner rows' first four
    columns."""
    n = P.shape[0]
    mark = np.zeros(n, dtype=bool); mark[v] = True
    if rows is None:
        rows = _corner_rows(Tk, B, Ar, mark)
    else:
        sel = np.flatnonzero(mark[rows[0]])
        rows = tuple(_take(r, sel) for r in rows)
    c, a, b, w = rows[:4]
    slot = np.full(n, -1); slot[v] = np.arange(v.size)
    P[v] = _wedge_start(P, c, a, b, _cross(_take(P, a), _take(P, b)), v, u, slot)
    P = _centre(P, c, a, b, w, iters)
    return _membrane_move(P, rows, material, iters, kappa=kappa)


def _relax_level(P, Tk, B, Ar, material, max_steps, time_budget, area=0.0, tol=1e-3):
    """Membrane steps (membrane.newton_sphere, with its area term of weight `area`) on one whole
    level: move area between parts (the low frequencies the local moves cannot) while the level
    is small. Returns (P, steps)."""
    idx, Tl = np.unique(Tk, return_inverse=True)
    Tl = Tl.reshape(-1, 3)
    opts = membrane.RelaxOptions(max_steps=max_steps, tol=tol, time_budget=time_budget, area=area)
    Q, info, _ = membrane.newton_sphere(P[idx], Tl, B, Ar, material, opts)
    if (_det(Q, Tl) > 0).all():
        P[idx] = Q
    return P, info["steps"]


@dataclass(frozen=True)
class EmbedOptions:
    """The tuning of `embed` (docs/tuning.md gives the measurements behind each value)."""
    sweeps: int = 5               # Gauss-Seidel sweeps per level below 30% of the input's triangles
    fine_sweeps: int = 3          # ... and above it, where a sweep costs the most
    smooth_tol: float = 1e-2      # after the first sweep, move only vertices whose star gained more
    min_sweep: int = 64           # no sweeps on levels with fewer triangles
    relax_share: float = 0.1      # the largest level with whole-level steps: this share of the input,
    relax_floor: int = 400        # ... or at least this many triangles,
    relax_max: int = 10000        # ... and at most this many
    grow: float = 4.0             # each further relaxed level at most 1/grow of the last
    min_relax: int = 64           # no whole-level steps below this many triangles
    relax_steps: int = 40         # membrane steps per relaxed level at most
    relax_tol: tuple = (1e-3, 5e-3)   # their stop (relative decrease), below / above relax_big
    relax_big: int = 4000         # triangles
    area_cap: float = 1.5         # simplify's area cap
    seed: int = 0                 # simplify's tie-breaking jitter


def embed(T, n, V=None, material=(1.0, 0.1), kappa=0.0, options=EmbedOptions(), time_budget=None,
          progress=None):
    """Fold-free embedding of a closed genus-0 triangulation on the unit sphere.

    Every level of `simplify` is undone with its own membrane energy (_level_rest): insertion,
    Gauss-Seidel sweeps of local energy minima, and on a few levels (the largest allowed, then
    each at most 1/grow of the last) membrane steps on the whole level (newton_sphere), which move
    area between parts.

    Parameters
    ----------
    T : (m, 3) int array
        Triangles of a closed genus-0 triangulation.
    n : int
        Number of vertices.
    V : (n, 3) array, optional
        Vertex positions (rest shapes and collapse costs); None: topology only.
    material : (C10, C01)
        The membrane's Mooney-Rivlin constants.
    kappa : float
        Weight of the area term in the whole-level steps (newton_sphere's `area`) and in the
        local moves; 0: the membrane alone.
    options : EmbedOptions
        The tuning.
    time_budget : float, optional
        Seconds for the whole-level steps (None: no limit).
    progress : callable, optional
        progress(fraction).

    Returns
    -------
    P : (n, 3) array
        Unit vectors with det[p0, p1, p2] > 0 for every triangle.
    info : dict
        levels, min_det, folded, relaxed_levels, relax_steps.
    """
    t0 = time.perf_counter()
    o = options
    T = np.asarray(T, dtype=np.int64)
    adjacency = []          # each level's, for its sweeps (built once, by the simplification)
    levels, T4 = simplify(T, n, o.seed, V, adjacency=adjacency, area_cap=o.area_cap)
    if progress:
        progress(0.1)    # simplification costs about a tenth of the whole
    if V is None:
        area = np.ones(len(T))
    else:
        area = triangle_areas(V, T)
        area = np.maximum(area, 1e-3 * area.mean() if area.any() else 1.0)  # zero-area ones get a share
    masses = _level_masses(T, levels, area)
    P = _tetrahedron(n, T4)
    alive = np.zeros(n, dtype=bool); alive[np.unique(T4)] = True
    colour = np.full(n, -1, dtype=np.int64); colour[np.unique(T4)] = np.arange(4)
    sizes = [len(Tk) for _, _, Tk in reversed(levels)]
    work = np.cumsum(sizes, dtype=np.float64)
    chosen = _relaxed_levels(sizes, len(T), o)
    relaxed, steps = [], 0
    for i, (v, u, Tk) in enumerate(reversed(levels)):
        B, Ar = _level_rest(V, Tk, masses[-1 - i])
        alive[v] = True      # Tk's vertices: all of them from here on
        colour = _colour_inserted(adjacency[-1 - i], colour, v, 64 + i)
        sw = o.sweeps if len(Tk) < 0.3 * len(T) else o.fine_sweeps
        smooth = sw and len(Tk) >= o.min_sweep
        # one set of corner rows per level for the insertion and the sweeps
        rows = _corner_rows(Tk, B, Ar, alive, colour) if smooth else None
        P = _insert(P, Tk, B, Ar, v, u, material, rows=rows, kappa=kappa)
        if smooth:
            P = _smooth(P, Tk, B, Ar, adjacency[-1 - i], np.flatnonzero(alive), material, sw,
                        tol=o.smooth_tol, rows=rows, colour=colour, kappa=kappa)
        left = None if time_budget is None else time_budget - (time.perf_counter() - t0)
        if i in chosen and (left is None or left > 0):
            P, k = _relax_level(P, Tk, B, Ar, material, o.relax_steps, left, kappa,
                                o.relax_tol[len(Tk) > o.relax_big])
            relaxed.append(len(Tk)); steps += k
        if progress:
            progress(min(1.0, 0.1 + 0.9 * work[i] / work[-1]))
    d = _det(P, T)
    info = {"levels": len(levels), "min_det": float(d.min()) if d.size else 0.0,
            "folded": int((d <= 0).sum()), "relaxed_levels": relaxed, "relax_steps": steps}
    return P, info


def _tetrahedron(n, T4):
    """(n, 3) positions with the tetrahedron T4's vertices on the unit sphere, positively
    oriented (the others zero)."""
    P = np.zeros((n, 3))
    vs = np.unique(T4)
    P[vs] = _TET
    if (_det(P, T4) <= 0).any():      # mirror: swap two corners
        P[vs[[0, 1]]] = P[vs[[1, 0]]]
    if (_det(P, T4) <= 0).any():
        raise EmbeddingError("the coarsest mesh is not a tetrahedron")
    return P


def _relaxed_levels(sizes, m, o):
    """The levels (indices into `sizes`, coarse to fine) that get whole-level membrane steps:
    from the finest allowed one down (at most max(relax_share m, relax_floor) and relax_max
    triangles), each at most 1/grow of the one above, down to min_relax triangles."""
    chosen, cap = set(), min(max(o.relax_share * m, o.relax_floor), o.relax_max)
    for j in range(len(sizes) - 1, -1, -1):
        if o.min_relax <= sizes[j] <= cap:
            chosen.add(j)
            cap = sizes[j] / o.grow
    return chosen
