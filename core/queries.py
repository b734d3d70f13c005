"""Geometric queries for the inside mapping (paper, Sec. 3 and its path-planning application).

- closest point on a triangle mesh (with barycentric coordinates), used to transfer the surface
  map onto fTetWild's remeshed boundary and to measure path clearance;
- triangle pairs of a surface that cross each other (why a surface has no conforming tets);
- generalized winding number, to tell inside from outside w.r.t. the user's surface;
- point location in a tet mesh (KD-tree over centroids + barycentric test), used by
  DomainMap.to_ball / from_ball.
All vectorized over query points.
"""
import itertools

import numpy as np
from scipy.spatial import cKDTree


def closest_point_triangles(P, A, B, C):
    """Closest point on triangles (A[i],B[i],C[i]) to P[i] (Ericson, RTCD 5.1.5), vectorized.
    Returns (Q, bary) with bary (p,3) weights of A, B, C."""
    ab, ac, ap = B - A, C - A, P - A
    d1 = np.einsum("ij,ij->i", ab, ap); d2 = np.einsum("ij,ij->i", ac, ap)
    bp = P - B
    d3 = np.einsum("ij,ij->i", ab, bp); d4 = np.einsum("ij,ij->i", ac, bp)
    cp = P - C
    d5 = np.einsum("ij,ij->i", ab, cp); d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = P.shape[0]
    v = np.zeros(n); w = np.zeros(n)
    done = np.zeros(n, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = (d1 <= 0) & (d2 <= 0); done |= m                          # vertex A
        m = ~done & (d3 >= 0) & (d4 <= d3); v[m] = 1; done |= m          # vertex B
        m = ~done & (d6 >= 0) & (d5 <= d6); w[m] = 1; done |= m          # vertex C
        m = ~done & (vc <= 0) & (d1 >= 0) & (d3 <= 0)                    # edge AB
        v[m] = (d1 / (d1 - d3))[m]; done |= m
        m = ~done & (vb <= 0) & (d2 >= 0) & (d6 <= 0)                    # edge AC
        w[m] = (d2 / (d2 - d6))[m]; done |= m
        m = ~done & (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)      # edge BC
        w[m] = ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[m]; v[m] = 1 - w[m]; done |= m
        m = ~done                                                        # face
        den = va + vb + vc
        v[m] = (vb / den)[m]; w[m] = (vc / den)[m]
    bad = ~np.isfinite(v) | ~np.isfinite(w)   # degenerate triangle: fall back to vertex A
    v[bad] = 0; w[bad] = 0
    Q = A + v[:, None] * ab + w[:, None] * ac
    return Q, np.stack([1 - v - w, v, w], axis=1)


class SurfaceLocator:
    """Nearest point on a triangle mesh. KD-tree over triangle centroids gives candidates; the
    exact point-triangle distance picks the best. A candidate set is certified when the best
    distance is below (distance to the k-th centroid - largest triangle circumradius); otherwise
    k grows, so the answer is exact, not a heuristic."""

    def __init__(self, V, T):
        self.V = np.asarray(V, np.float64); self.T = np.asarray(T, np.int64)
        A, B, C = self.V[self.T[:, 0]], self.V[self.T[:, 1]], self.V[self.T[:, 2]]
        self.cent = (A + B + C) / 3.0
        self.rad = float(np.max(np.linalg.norm(np.stack([A, B, C]) - self.cent, axis=2)))
        self.tree = cKDTree(self.cent)

    def query(self, P, k=8):
        P = np.asarray(P, np.float64).reshape(-1, 3)
        m = self.T.shape[0]
        best_d = np.full(P.shape[0], np.inf); best_t = np.zeros(P.shape[0], np.int64)
        best_q = np.zeros_like(P); best_b = np.zeros_like(P)
        todo = np.arange(P.shape[0])
        while todo.size:
            kk = min(k, m)
            dc, ic = self.tree.query(P[todo], k=kk)
            dc = dc.reshape(todo.size, kk); ic = ic.reshape(todo.size, kk)
            pp = np.repeat(P[todo], kk, axis=0)
            tri = self.T[ic.ravel()]
            Q, bary = closest_point_triangles(pp, self.V[tri[:, 0]], self.V[tri[:, 1]], self.V[tri[:, 2]])
            d = np.linalg.norm(Q - pp, axis=1).reshape(todo.size, kk)
            j = np.argmin(d, axis=1)
            r = np.arange(todo.size)
            sel = r * kk + j
            best_d[todo] = d[r, j]; best_t[todo] = ic[r, j]
            best_q[todo] = Q[sel]; best_b[todo] = bary[sel]
            certified = (kk == m) | (d[r, j] <= dc[:, -1] - self.rad)
            todo = todo[~certified]
            k *= 4
        return best_d, best_t, best_q, best_b

    def distance(self, P):
        return self.query(P)[0]


def winding_number(P, V, T, chunk=2_000_000):
    """Generalized winding number (Jacobson et al. 2013) of closed outward mesh (V,T) at P:
    ~1 inside, ~0 outside. Van Oosterom-Strackee solid angles, chunked to bound memory."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    out = np.zeros(P.shape[0])
    A, B, C = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    step = max(1, chunk // max(1, T.shape[0]))
    for s in range(0, P.shape[0], step):  # loop over point chunks, not points
        p = P[s:s + step, None, :]
        a, b, c = A[None] - p, B[None] - p, C[None] - p
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc
               + np.einsum("ijk,ijk->ij", b, c) * la + np.einsum("ijk,ijk->ij", c, a) * lb)
        out[s:s + step] = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
    return out


class TetLocator:
    """Point location in a tet mesh: KD-tree over centroids -> k candidates -> barycentric
    test; misses are retried with a wider k (a point can sit in a big tet whose centroid is not
    among the nearest few), then reported as outside (-1)."""

    def __init__(self, X, tets):
        self.X = np.asarray(X, np.float64); self.tets = np.asarray(tets, np.int64)
        x0 = self.X[self.tets[:, 0]]
        D = np.stack([self.X[self.tets[:, i]] - x0 for i in (1, 2, 3)], axis=2)  # columns
        self.x0 = x0
        from .volume import inv3
        self.Dinv = inv3(D)
        cent = self.X[self.tets].mean(axis=1)
        self.tree = cKDTree(cent)
        self.rad = float(np.max(np.linalg.norm(self.X[self.tets] - cent[:, None], axis=2)))
        self.scale = float(np.ptp(self.X, axis=0).max())

    def locate(self, P, tol=1e-10, loose_tol=1e-7, k=8, kmax=32):
        """(tet index or -1, barycentrics). A point on a face shared by very skinny tets can
        miss every tet by rounding at `tol`; such points take their best candidate if it is
        within `loose_tol` (true outside points miss by far more)."""
        P = np.asarray(P, np.float64).reshape(-1, 3)
        n = P.shape[0]
        t_out = np.full(n, -1, np.int64); b_out = np.full((n, 4), np.nan)
        best_s = np.full(n, -np.inf); best_t = np.full(n, -1, np.int64); best_b = np.full((n, 4), np.nan)
        finite = np.all(np.isfinite(P), axis=1)
        todo = np.flatnonzero(finite)
        nt = self.tets.shape[0]
        while todo.size:
            kk = min(k, nt)
            dc, ic = self.tree.query(P[todo], k=kk, distance_upper_bound=self.rad * 1.0001 + 1e-300)
            dc = dc.reshape(todo.size, kk); ic = ic.reshape(todo.size, kk)
            valid = ic < nt
            icc = np.where(valid, ic, 0)
            rel = P[todo][:, None, :] - self.x0[icc]
            lam = np.einsum("ijab,ijb->ija", self.Dinv[icc], rel)
            bary = np.concatenate([1 - lam.sum(axis=2, keepdims=True), lam], axis=2)
            score = np.where(valid, bary.min(axis=2), -np.inf)
            j = np.argmax(score, axis=1)
            r = np.arange(todo.size)
            sc = score[r, j]
            better = sc > best_s[todo]
            bt = todo[better]
            best_s[bt] = sc[better]; best_t[bt] = icc[r, j][better]; best_b[bt] = bary[r, j][better]
            hit = sc >= -tol
            # no candidate within the circumradius bound -> certainly outside
            exhausted = (~valid).any(axis=1) | (kk >= nt) | (kk >= kmax)
            todo = todo[~hit & ~exhausted]
            k *= 4
        # stragglers (a point in a long skinny tet whose centroid is beyond the kmax nearest, as
        # in strongly distorted ball meshes, or a point just outside the mesh): every tet that
        # holds a point has its centroid within `rad` of it, so test all of those at once
        # (vectorized: there can be thousands of them)
        miss = np.flatnonzero(finite & (best_s < -tol))
        if miss.size:
            lists = self.tree.query_ball_point(P[miss], r=self.rad * 1.0001 + 1e-300)
            cnt = np.fromiter((len(x) for x in lists), np.int64, miss.size)
            if cnt.sum():
                cand = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(cnt.sum()))
                own = np.repeat(np.arange(miss.size), cnt)
                sc = np.empty(cand.size); bb = np.empty((cand.size, 4))
                for s0 in range(0, cand.size, 1 << 20):      # chunks bound the memory
                    cs, os_ = cand[s0:s0 + (1 << 20)], own[s0:s0 + (1 << 20)]
                    lam = np.einsum("jab,jb->ja", self.Dinv[cs], P[miss[os_]] - self.x0[cs])
                    bb[s0:s0 + cs.size] = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
                    sc[s0:s0 + cs.size] = bb[s0:s0 + cs.size].min(axis=1)
                order = np.lexsort((-sc, own))                # per point, best candidate first
                first = order[np.concatenate([[0], np.cumsum(cnt[cnt > 0])[:-1]])]
                pts = miss[own[first]]
                better = sc[first] > best_s[pts]
                pts, first = pts[better], first[better]
                best_s[pts], best_t[pts], best_b[pts] = sc[first], cand[first], bb[first]
        ok = best_s >= -loose_tol
        t_out[ok] = best_t[ok]; b_out[ok] = best_b[ok]
        return t_out, b_out

    def barycentric_map(self, P, values):
        t, b = self.locate(P)
        out = np.full((P.shape[0] if np.ndim(P) == 2 else 1, values.shape[1]), np.nan)
        ok = t >= 0
        out[ok] = np.einsum("ij,ijk->ik", b[ok], values[self.tets[t[ok]]])
        return out, t


def _orient(a, b, c, d):
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))


def _edges_cross(P, Q, A, B, C):
    """Does segment P[i]Q[i] cross triangle A[i]B[i]C[i] (proper crossings; touching and
    coplanar cases count as no crossing)?"""
    s1, s2 = _orient(A, B, C, P), _orient(A, B, C, Q)
    u, v, w = _orient(P, Q, A, B), _orient(P, Q, B, C), _orient(P, Q, C, A)
    return (s1 * s2 < 0) & (((u > 0) & (v > 0) & (w > 0)) | ((u < 0) & (v < 0) & (w < 0)))


def _near_pairs(cent, rad):
    """Index pairs i < j of balls (cent, rad) that may overlap: the usual triangles against each
    other at twice their largest radius, the 1% biggest each at its own radius plus the
    largest."""
    tree = cKDTree(cent)
    q = float(np.percentile(rad, 99))
    big = np.flatnonzero(rad > q)
    small = np.flatnonzero(rad <= q)
    pairs = cKDTree(cent[small]).query_pairs(2.0 * q, output_type="ndarray")
    i, j = [small[pairs[:, 0]]], [small[pairs[:, 1]]]
    if big.size:
        lists = tree.query_ball_point(cent[big], rad[big] + float(rad.max()))
        cnt = np.fromiter((len(x) for x in lists), np.int64, big.size)
        i.append(np.repeat(big, cnt))
        j.append(np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(cnt.sum())))
    i, j = np.concatenate(i), np.concatenate(j)
    keep = (i != j) & ~(np.isin(i, big) & np.isin(j, big) & (i > j))     # big pairs once
    return i[keep], j[keep]


def self_intersections(V, T, chunk=200_000):
    """Pairs of triangles of (V, T) that share no vertex and cross each other (an edge of one
    passes through the other). Candidates: triangles whose centroids are within the sum of
    their radii (KD-tree), then bounding boxes, then exact orientation signs. Returns (k,2)."""
    V = np.asarray(V, np.float64); T = np.asarray(T, np.int64)
    P = V[T]                                                   # (m,3,3)
    cent = P.mean(axis=1)
    rad = np.linalg.norm(P - cent[:, None], axis=2).max(axis=1)
    i, j = _near_pairs(cent, rad)
    near = np.linalg.norm(cent[i] - cent[j], axis=1) <= rad[i] + rad[j]
    lo, hi = P.min(axis=1), P.max(axis=1)
    near &= np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    shared = (T[i][:, :, None] == T[j][:, None, :]).any(axis=(1, 2))
    i, j = i[near & ~shared], j[near & ~shared]
    hit = np.zeros(i.size, bool)
    for s in range(0, i.size, chunk):
        a, b = P[i[s:s + chunk]], P[j[s:s + chunk]]
        h = np.zeros(a.shape[0], bool)
        for x, y in ((a, b), (b, a)):
            for k in range(3):
                h |= _edges_cross(x[:, k], x[:, (k + 1) % 3], y[:, 0], y[:, 1], y[:, 2])
        hit[s:s + chunk] = h
    return np.stack([i[hit], j[hit]], axis=1)
