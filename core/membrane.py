"""Mooney-Rivlin membrane FE (paper Sec. 2.2) in the plane of stretch and on the sphere.

Each triangle is an incompressible hyperelastic membrane. With F the 2x2 deformation gradient from
the rest triangle (in its own plane) to the plane of stretch, C = F^T F, and lambda_3 = 1/(l1 l2):
    I1 = tr C + 1/det C,   I2 = det C + tr C / det C,
    W  = C10 (I1 - 3) + C01 (I2 - 3),   E = sum_t area_t W_t.
With s = |F|^2 = tr C and J = det F this is W = C10 (s + J^-2 - 3) + C01 (J^2 + s J^-2 - 3): J -> 0
drives W -> inf, a barrier against collapse and folding.

`solve_plane` minimises E from a Tutte (Floater) embedding, which is bijective for the convex
rectangle boundary, by projected Newton (per-element Hessians projected to PSD, one sparse solve,
a flip-free line search capped at the first det F = 0, then Armijo backtracking).

`newton_sphere` minimises the same energy between every input triangle and its chord triangle on
the unit sphere (a relaxation past the paper); J is the signed chord area ratio (via
det[p0,p1,p2], so J > 0 exactly when the chord triangle faces outward). Vertices stay on the sphere
(tangent steps + normalisation). A folded start is never repaired here: map_surface starts from
a fold-free embedding instead (core.embedding).
"""
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import scipy.sparse as sp

from .linalg import CHUNK, ElementAssembly, corners as _corners, cross as _cross, dot, pcg, row_norm, spd_solver, \
    triangle_areas, unique_edges


# a triangle whose |e1 x e2| is at most this times its mean edge length squared (a needle's height
# below ~4e-7 of its long edges) is a sliver, given an equilateral rest shape: near-singular rest
# shapes stall the relaxation
REST_SLIVER = 1e-6


def rest_shapes(V, T, scale=1.0):
    """Inverse rest matrices B = Dm^-1 (m,2,2) and rest areas (m,). Zero-area input triangles and
    slivers (REST_SLIVER) get an equilateral rest shape of the local mean edge length, so they are
    handled, not divided by 0."""
    p0, p1, p2 = _corners(V, T) * scale
    e1, e2 = p1 - p0, p2 - p0
    l1 = row_norm(e1)
    cr = row_norm(_cross(e1, e2))
    mean_e = (l1 + row_norm(e2) + row_norm(p2 - p1)) / 3
    h = np.median(mean_e) if mean_e.size else 1.0
    bad = (cr <= REST_SLIVER * np.maximum(mean_e, 1e-300) ** 2) | (l1 <= 1e-12 * h)
    safe = np.where(l1 > 0, l1, 1.0)
    Dm = np.empty((len(T), 2, 2))
    Dm[:, 0, 0] = l1
    Dm[:, 1, 0] = 0.0
    Dm[:, 0, 1] = np.einsum("ij,ij->i", e1, e2) / safe
    Dm[:, 1, 1] = cr / safe
    if bad.any():
        L = np.where(mean_e[bad] > 0, mean_e[bad], h)
        Dm[bad] = np.array([[1.0, 0.5], [0.0, np.sqrt(3) / 2]]) * L[:, None, None]
    area = 0.5 * (Dm[:, 0, 0] * Dm[:, 1, 1])
    # Dm is upper triangular: invert in closed form (far cheaper than a batched LAPACK inv)
    Bm = np.zeros_like(Dm)
    Bm[:, 0, 0] = 1 / Dm[:, 0, 0]
    Bm[:, 1, 1] = 1 / Dm[:, 1, 1]
    Bm[:, 0, 1] = -Dm[:, 0, 1] / (Dm[:, 0, 0] * Dm[:, 1, 1])
    return Bm, area, int(bad.sum())


def _dW(s, J, C10, C01):
    Jm2 = J ** -2
    Jm3 = Jm2 / J
    W = C10 * (s + Jm2 - 3) + C01 * (J * J + s * Jm2 - 3)
    Ws = C10 + C01 * Jm2
    WJ = -2 * C10 * Jm3 + C01 * (2 * J - 2 * s * Jm3)
    WsJ = -2 * C01 * Jm3
    WJJ = 6 * C10 * Jm2 * Jm2 + C01 * (2 + 6 * s * Jm2 * Jm2)
    return W, Ws, WJ, WsJ, WJJ


# -------------------------------------------------------------------- plane (projected Newton)

def _grad_op(B):
    """G (m,4,6): d vec(F) / d (x0,y0,x1,y1,x2,y2), for F = [x1-x0, x2-x0] B, vec row-major."""
    m = B.shape[0]
    G = np.zeros((m, 4, 6))
    for i in range(2):          # row of F = coordinate
        for j in range(2):      # column of F
            r = 2 * i + j
            G[:, r, 2 + i] = B[:, 0, j]
            G[:, r, 4 + i] = B[:, 1, j]
            G[:, r, i] = -(B[:, 0, j] + B[:, 1, j])
    return G


def _plane_F(X, T, B, Tt=None):
    """vec F row-major (m,4) of the plane map X on the triangles T (Tt: T's transpose, contiguous)."""
    Xc = X.take(np.ascontiguousarray(T.T) if Tt is None else Tt, axis=0)   # one take, not 3 gathers
    e1, e2 = Xc[1] - Xc[0], Xc[2] - Xc[0]
    # F = [e1 e2] B column by column (faster than a batched (m,2,2) matmul)
    f = np.empty((T.shape[0], 4))
    f[:, 0::2] = e1 * B[:, 0, 0, None] + e2 * B[:, 1, 0, None]
    f[:, 1::2] = e1 * B[:, 0, 1, None] + e2 * B[:, 1, 1, None]
    return f


def _plane_terms(X, T, B, A, C10, C01, want_hess, metric=None, f=None, Tt=None):
    """(energy, dW/dF (m,4), projected Hessian) of the plane energy at X; without `want_hess` the
    third item is a function that computes the Hessian later (the line search needs it only at
    the accepted point, and then without evaluating the energy again). metric (m,4): per triangle
    the factors (a, a, b, b) of F -> diag(a, b) F, the target's metric in plane coordinates.
    f: _plane_F(X, T, B) if known (solve_plane re-evaluates the accepted point in a new metric)."""
    if f is None:
        f = _plane_F(X, T, B, Tt)
    if metric is not None:
        f = f * metric
    J = f[:, 0] * f[:, 3] - f[:, 1] * f[:, 2]
    if (J <= 0).any():
        return np.inf, None, None
    s = (f * f).sum(axis=1)
    W, Ws, WJ, WsJ, WJJ = _dW(s, J, C10, C01)
    g = np.stack([f[:, 3], -f[:, 2], -f[:, 1], f[:, 0]], axis=1)
    gF = (2 * Ws)[:, None] * f + WJ[:, None] * g
    if metric is not None:      # chain rule through the diagonal scaling: dW/df = M dW/df'
        gF = gF * metric
    energy = float((A * W).sum())
    # as on the sphere (newton_sphere): with the barrier's exact curvature a Newton step grows a
    # crushed triangle's J by only 4/3; a third of it doubles J
    hess = lambda: _projected_hessian(f, s, J, Ws, WJ, WsJ, np.where(J < 1, WJJ / 3, WJJ), metric)
    return energy, gF, (hess() if want_hess else hess)


_S2 = 1 / np.sqrt(2)
_EP = np.array([[1, 0, 0, 1], [0, 1, -1, 0]]) * _S2   # conformal directions: H_J = +1 there
_EM = np.array([[1, 0, 0, -1], [0, 1, 1, 0]]) * _S2   # anti-conformal: H_J = -1


def plane_energy(X, T, B, A, material):
    """The membrane energy of the plane map X (inf if a triangle is folded or flat)."""
    return _plane_terms(X, T, B, A, *material, False)[0]


def _projected_hessian(f, s, J, Ws, WJ, WsJ, WJJ, metric=None):
    """_projected_hessian_rows chunk by chunk (linalg.CHUNK triangles): its dozen (m, 4)
    temporaries then stay in cache. Returns (vecs (m,4,4), vals (m,4))."""
    m = f.shape[0]
    vecs, vals = np.empty((m, 4, 4)), np.empty((m, 4))
    for a in range(0, m, CHUNK):
        r = slice(a, a + CHUNK)
        vecs[r], vals[r] = _projected_hessian_rows(f[r], s[r], J[r], Ws[r], WJ[r], WsJ[r], WJJ[r],
                                                   None if metric is None else metric[r])
    return vecs, vals


def _projected_hessian_rows(f, s, J, Ws, WJ, WsJ, WJJ, metric=None):
    """Eigen-vectors and PSD-clamped eigen-values of d2W/dF2, in closed form (cf. Smith et al.
    2019): H = 2 Ws I + 2 WsJ (f g' + g f') + WJJ g g' + WJ H_J with g = cof F = f+ - f-, so it acts
    on span{f+, f-} as a 2x2 block and as a scalar on the rest. Returns (vecs (m,4,4), vals (m,4));
    with `metric` the vectors are pulled back through the scaling (H = M V' diag(vals) V M)."""
    cp, cm = f @ _EP.T, f @ _EM.T                      # coordinates of f in E+ and E-
    a = np.sqrt(cp[:, 0] * cp[:, 0] + cp[:, 1] * cp[:, 1])   # = norm(axis=1), in 1/3 of its time
    b = np.sqrt(cm[:, 0] * cm[:, 0] + cm[:, 1] * cm[:, 1])
    up = (cp / a[:, None]) @ _EP
    small = b < 1e-12 * np.maximum(a, 1e-300)
    cm_n = np.where(small[:, None], np.array([1.0, 0.0]), cm / np.where(small, 1, b)[:, None])
    um = cm_n @ _EM
    cpn = cp / a[:, None]
    vp = np.stack([-cpn[:, 1], cpn[:, 0]], axis=1) @ _EP   # E+ direction orthogonal to f+
    vm = np.stack([-cm_n[:, 1], cm_n[:, 0]], axis=1) @ _EM
    h11 = 2 * Ws + WJ + (4 * WsJ + WJJ) * a * a
    h22 = 2 * Ws - WJ + (WJJ - 4 * WsJ) * b * b
    h12 = -WJJ * a * b
    tr, dif = 0.5 * (h11 + h22), 0.5 * (h11 - h22)
    rad = np.sqrt(dif * dif + h12 * h12)
    l1, l2 = tr + rad, tr - rad
    ang = 0.5 * np.arctan2(2 * h12, h11 - h22)
    c, sn = np.cos(ang), np.sin(ang)
    vecs = np.empty((f.shape[0], 4, 4))                # (m, 4 modes, 4)
    np.add(c[:, None] * up, sn[:, None] * um, out=vecs[:, 0])
    np.add(-sn[:, None] * up, c[:, None] * um, out=vecs[:, 1])
    vecs[:, 2], vecs[:, 3] = vp, vm
    if metric is not None:
        vecs *= metric[:, None, :]
    v3, v4 = 2 * Ws + WJ, 2 * Ws - WJ
    vals = np.stack([l1, l2, v3, v4], axis=1)
    # the largest |eigen-value| per triangle by pairwise maxima (cheaper than a row-wise
    # reduction); the maximum is exact, so the clamp is the same
    big = np.maximum(np.maximum(np.abs(l1), np.abs(l2)), np.maximum(np.abs(v3), np.abs(v4)))
    return vecs, np.maximum(vals, (1e-8 * big)[:, None])


def _max_step_2d(X, D, T):
    """Largest t in (0, inf) before any triangle's signed area reaches zero along X + t D."""
    Tt = np.ascontiguousarray(T.T)
    a0, a1, a2 = X.take(Tt, axis=0)
    d0, d1, d2 = D.take(Tt, axis=0)
    e1, e2, f1, f2 = a1 - a0, a2 - a0, d1 - d0, d2 - d0
    cr = lambda u, v: u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    c0, c1, c2 = cr(e1, e2), cr(e1, f2) + cr(f1, e2), cr(f1, f2)
    t = np.full(len(T), np.inf)
    lin = np.abs(c2) < 1e-14 * (np.abs(c1) + np.abs(c0))
    with np.errstate(divide="ignore", invalid="ignore"):
        tl = -c0 / c1
        t[lin & (tl > 0)] = tl[lin & (tl > 0)]
        disc = c1 * c1 - 4 * c2 * c0
        q = ~lin & (disc >= 0)
        sq = np.sqrt(np.where(q, disc, 0))
        r1 = (-c1 - sq) / (2 * c2)
        r2 = (-c1 + sq) / (2 * c2)
    for r in (r1, r2):
        ok = q & (r > 0)
        t[ok] = np.minimum(t[ok], r[ok])
    return float(t.min()) if t.size else np.inf


def _plane_system(assemble, B, A, gF, H, out=None):
    """(element gradients (m, 6), assembled projected Hessian) of the plane energy from dW/dF
    and the projected Hessian's modes H = (vecs, vals), built chunk by chunk (linalg.CHUNK) so
    no (m, 6, 6) array lives at once. `out`: the matrix of the last step, refilled."""
    m = B.shape[0]
    gx = np.empty((m, 6))
    acc = np.zeros((assemble.nblocks, 4))
    vecs, vals = H
    for a in range(0, m, CHUNK):
        s = slice(a, a + CHUNK)
        G = _grad_op(B[s])
        # matmul, not einsum: the 3-operand einsum is far slower
        gx[s] = (gF[s, None, :] @ G)[:, 0, :] * A[s, None]
        q = vecs[s] @ G                                 # (c, modes, 6): G^T w per mode
        Hx = (q * (vals[s] * A[s, None])[:, :, None]).transpose(0, 2, 1) @ q
        assemble.add_blocks(acc, Hx.reshape(-1, 3, 2, 3, 2).transpose(0, 1, 3, 2, 4).reshape(-1, 4), 9 * a)
    return gx, assemble.matrix(acc, out=out)


def solve_plane(X, T, free, B, A, material=(1.0, 0.1), iters=15, tol=2e-2, precond=None,
                progress=None, metric=None, done=0.0, table=None):
    """Projected Newton for the membrane in the plane. X (k,2) must be a valid (all J > 0) start,
    e.g. a Tutte embedding; `free` marks unknown vertices. Each Newton system is solved by CG,
    preconditioned with `precond` (a factorised scalar Laplacian of the free vertices, applied to
    x and y alike), which is far cheaper than a direct solve of the 2k x 2k Hessian.
    Stops when a step lowers the energy by less than `tol` (relative) or after `iters` steps (a
    loose 2%: newton_sphere then minimises the same energy on the sphere, so a tighter chart
    only moves work from one solver to the other). Also stops once the energy is below `done` (near an isometry: what is left is the
    relaxation's, which also moves the caps and the path).

    `metric(X)` (m,4) measures the strain in the metric the chart is drawn for (map_surface: the
    sphere's, pulled back through eq. (1)) instead of the plane's: F -> diag(a, b) F per triangle.
    It is evaluated at the current point and held during a step (lagged), so each line search
    compares energies of one function. `table`: (edges, tri_edge) of T (mesh.edge_table's), if
    known (the Hessian's pattern then needs no sort of the 9 m corner pairs). Returns (X,
    iterations, energies)."""
    C10, C01 = material
    k = X.shape[0]
    fdof = np.flatnonzero(np.repeat(free, 2))
    if fdof.size == 0:
        return X, 0, []
    dof = np.stack([2 * T, 2 * T + 1], axis=2).reshape(-1, 6)   # (x0,y0,x1,y1,x2,y2)
    Tt = np.ascontiguousarray(T.T)
    assemble = ElementAssembly(T, k, 2, keep=free, table=table)
    M = (lambda v: precond(v.reshape(-1, 2)).ravel()) if precond is not None else (lambda v: v)
    energies = []
    Mt = metric(X) if metric is not None else None
    e, gF, H = _plane_terms(X, T, B, A, C10, C01, True, Mt, Tt=Tt)
    it = 0
    K = None
    for it in range(1, iters + 1):
        gx, K = _plane_system(assemble, B, A, gF, H, out=K)
        grad = np.bincount(dof.ravel(), gx.ravel(), minlength=2 * k)[fdof]
        step = pcg(K, -grad, M, rtol=5e-2, maxiter=30)
        D = np.zeros(2 * k); D[fdof] = step; D = D.reshape(k, 2)
        dec = dot(grad, step)
        if dec >= 0:  # CG stopped early on a poor direction: fall back to preconditioned gradient
            step = -M(grad)
            D = np.zeros(2 * k); D[fdof] = step; D = D.reshape(k, 2)
            dec = dot(grad, step)
        t = min(1.0, 0.9 * _max_step_2d(X, D, T))
        while True:   # the projected Hessian only at the accepted point
            Xn = X + t * D
            fn = _plane_F(Xn, T, B, Tt)
            en, gFn, hess = _plane_terms(Xn, T, B, A, C10, C01, False, Mt, f=fn)
            if en <= e + 1e-4 * t * dec or t < 1e-12:
                break
            t *= 0.5
        if not np.isfinite(en) or en > e:
            break
        rel = (e - en) / max(abs(e), 1e-30)
        if metric is not None:   # the metric at the new point, held during the next step
            Mt = metric(Xn)
            en, gFn, Hn = _plane_terms(Xn, T, B, A, C10, C01, True, Mt, f=fn)
        else:
            Hn = hess()
        X, e, gF, H = Xn, en, gFn, Hn
        energies.append(e)
        if progress:
            progress(it / iters)
        if rel < tol or e < done:
            break
    return X, it, energies


EDGE_FLOOR = 1e-6   # Tutte weights: edge lengths below this share of the median count as this


def edge_weights(T, X3, edges=None):
    """(unique edges of T, their Tutte weights: 1/length in X3, mean 1; all 1 without X3).
    `edges`: unique_edges(T), if known."""
    e = unique_edges(T) if edges is None else edges
    if X3 is None:
        return e, np.ones(len(e))
    length = row_norm(X3[e[:, 0]] - X3[e[:, 1]])
    # a zero-length edge (coincident vertices joined by an edge, e.g. a tube's bend collapsed to
    # a point) would get weight 1e300 and leave the Laplacian numerically singular (cholespy:
    # "Matrix is not positive definite"); any positive weights keep Tutte's map bijective
    w = 1.0 / np.maximum(length, EDGE_FLOOR * max(float(np.median(length)), 1e-300))
    return e, w / w.mean()


def _embed(k, e, w, fixed, X):
    """(X with its free vertices solved from the weighted Laplacian, the factorised free-vertex
    solve or None when no vertex is free); X's fixed rows are kept."""
    X = X.copy()
    W = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(k, k)).tocsr()
    deg = np.asarray(W.sum(axis=1)).ravel()
    isfix = np.zeros(k, dtype=bool); isfix[fixed] = True
    fr = np.flatnonzero(~isfix)
    if fr.size == 0:
        return X, None
    # the free rows of L = diag(deg) - W straight from W's entries (scipy's difference and two
    # fancy slicings cost a third of the factorisation on meshes of a few thousand vertices)
    pos = np.cumsum(~isfix) - 1                       # free index of each free vertex
    rows = np.repeat(np.arange(k), np.diff(W.indptr))
    cols, vals = W.indices, -W.data
    ff = ~isfix[rows] & ~isfix[cols]
    Lff = sp.csr_matrix((np.r_[deg[fr], vals[ff]], (np.r_[np.arange(fr.size), pos[rows[ff]]],
                                                      np.r_[np.arange(fr.size), pos[cols[ff]]])),
                        shape=(fr.size, fr.size))
    Lff.sort_indices()      # the entry order of scipy's slice: cholespy's factor depends on it
    solve = spd_solver(Lff)
    # free rows x fixed columns in W's (row, column) order: the products sum as scipy's slice did
    fx = ~isfix[rows] & isfix[cols]
    fpos = np.cumsum(isfix) - 1
    Lfx = sp.csr_matrix((vals[fx], (pos[rows[fx]], fpos[cols[fx]])), shape=(fr.size, int(isfix.sum())))
    rhs = -(Lfx @ X[isfix])
    X[fr] = solve(np.ascontiguousarray(rhs)).reshape(fr.size, -1)
    return X, solve


def tutte(k, T, fixed, fixed_pos, X3=None, weights=None):
    """Floater/Tutte embedding: every free vertex is a positive combination of its neighbours
    (weights 1/edge length in the rest mesh), boundary prescribed. Bijective for a convex boundary
    (Floater 2003), for any positive weights. Returns (X, solve) where solve applies the
    factorised free-vertex Laplacian inverse (reused as the Newton preconditioner). `weights`:
    edge_weights(T, X3), if known (map_surface's chart computes them once for both Tutte maps)."""
    e, w = edge_weights(T, X3) if weights is None else weights
    X = np.zeros((k, fixed_pos.shape[1])); X[fixed] = fixed_pos
    return _embed(k, e, w, fixed, X)


def tutte_reweighted(X, T, fixed, X3, rounds=None, weights=None):
    """The Tutte embedding X (of `tutte`) after stretch-minimising reweighting (Yoshizawa,
    Belyaev & Seidel 2004), or X itself when it is not crowded (no vertex's area stretch above
    REWEIGHT_ABOVE). Each vertex's area stretch sigma (sqrt of rest area share / embedded area
    share, rest-area-weighted over its triangles) divides the weights, w_ij / (sigma_i sigma_j):
    that is their w_ij / sigma_j with a symmetric (Cholesky-able) matrix, still positive, so the
    embedding stays bijective. A crowded protrusion pulls less on its neighbours and opens up.
    The first factorisation stays the Newton preconditioner (it does better than the reweighted
    one). Up to `rounds` (REWEIGHT_ROUNDS) rounds, each on the weights of the last, while the
    embedding is still crowded; each costs one more factorisation. `weights`: as in `tutte`."""
    k = X.shape[0]
    e, w = edge_weights(T, X3) if weights is None else weights
    for _ in range(REWEIGHT_ROUNDS if rounds is None else rounds):
        sig = _area_stretch(X, T, X3, k)
        if sig.max() <= REWEIGHT_ABOVE:
            break
        w = w / (sig[e[:, 0]] * sig[e[:, 1]])
        X, _ = _embed(k, e, w, fixed, X)
    return X


STRETCH_CLIP = 1e3   # sigma in [1/clip, clip]: weights change by at most 1e6, the matrix stays usable
# reweight only a crowded start (some vertex with an area stretch above 16): round meshes stay
# below, where the second factorisation would be pure cost
REWEIGHT_ABOVE = 4.0
REWEIGHT_ROUNDS = 2


def _area_stretch(X, T, X3, k):
    """Per vertex sqrt(rest area share / embedded area share), rest-area-weighted over its triangles."""
    e1, e2 = X[T[:, 1]] - X[T[:, 0]], X[T[:, 2]] - X[T[:, 0]]
    a2 = np.abs(0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]))
    a3 = triangle_areas(X3, T)
    r = (a3 / max(a3.sum(), 1e-300)) / np.maximum(a2 / max(a2.sum(), 1e-300), 1e-300)
    num = np.bincount(T.ravel(), np.repeat(a3 * np.minimum(r, STRETCH_CLIP ** 2), 3), minlength=k)
    den = np.bincount(T.ravel(), np.repeat(a3, 3), minlength=k)
    sig = np.sqrt(num / np.maximum(den, 1e-300))
    return np.clip(np.where(den > 0, sig, 1.0), 1 / STRETCH_CLIP, STRETCH_CLIP)


# -------------------------------------------------------------------- sphere (relaxation)

def _area_dW(Jc, kappa):
    """The relaxation's area term kappa (log Jc)^2 per unit rest area, Jc = chord area ratio:
    (W, dW/dJc, a positive curvature in Jc for the rank-1 Hessian part). Its exact curvature
    2 kappa (1 - log Jc) / Jc^2 is negative past Jc = e; there its Gauss-Newton part 2 kappa / Jc^2
    is kept."""
    L = np.log(Jc)
    return kappa * L * L, 2 * kappa * L / Jc, 2 * kappa * np.maximum(1 - L, 1) / (Jc * Jc)


@dataclass(frozen=True)
class _Derivs:
    """The derivatives at a point of the sphere energy that newton_sphere's Hessian needs."""
    s: np.ndarray             # |F|^2 per triangle
    c: tuple                  # the corners' cross products (p1 x p2, p2 x p0, p0 x p1)
    Ws: np.ndarray            # dW/ds
    WJJ: np.ndarray           # d2W/dJ2
    gc: tuple = None          # the area term's d|e1 x e2| / d p per corner (kappa > 0)
    WaJJ: np.ndarray = None   # ... and its curvature in the chord area ratio


def _sphere_terms(P, T, B, A, C10, C01, scatter=None, grad=True, kappa=0.0):
    """(energy, gradient (n,3) or None without `grad`, J) of the sphere energy at P (with
    kappa > 0 plus the area term, _area_dW)."""
    return _sphere_eval(P, T, B, A, C10, C01, scatter, grad, kappa)[:3]


def _sphere_eval(P, T, B, A, C10, C01, scatter=None, grad=True, kappa=0.0):
    """_sphere_terms and, with `grad`, the _Derivs at P (else None), so newton_sphere does not
    evaluate them again."""
    p0, p1, p2 = _corners(P, T)
    e1, e2 = p1 - p0, p2 - p0
    # F = [e1 e2] B column by column (faster than a batched (m,3,2)@(m,2,2) matmul)
    f0 = e1 * B[:, 0, 0, None] + e2 * B[:, 1, 0, None]
    f1 = e1 * B[:, 0, 1, None] + e2 * B[:, 1, 1, None]
    s = (f0 * f0).sum(axis=1) + (f1 * f1).sum(axis=1)
    c12 = _cross(p1, p2)
    det = np.einsum("ij,ij->i", p0, c12)
    J = det / (2 * A)
    if (J <= 0).any():
        return np.inf, None, J, None
    W, Ws, WJ, _, WJJ = _dW(s, J, C10, C01)
    if kappa:
        # the area term on the chord area |e1 x e2|, not on J: det[p0,p1,p2] is the chord area
        # times the chord plane's distance from the centre, so a sliver along a great circle
        # has J ~ 0 (the barrier pushes it to grow) while its chord triangle stands wide
        cn = _cross(e1, e2)
        ca = np.sqrt((cn * cn).sum(axis=1))
        Jc = ca / (2 * A)
        Wa, WaJ, WaJJ = _area_dW(Jc, kappa)
        W = W + Wa
    energy = float((A * W).sum())
    if not grad:
        return energy, None, J, None
    c20, c01 = _cross(p2, p0), _cross(p0, p1)
    # ds/d[e1 e2] = 2 F B^T
    d1 = 2 * (f0 * B[:, 0, 0, None] + f1 * B[:, 0, 1, None])
    d2 = 2 * (f0 * B[:, 1, 0, None] + f1 * B[:, 1, 1, None])
    gs = (A * Ws)[:, None]
    gj = (WJ / 2)[:, None]
    g1 = gs * d1 + gj * c20
    g2 = gs * d2 + gj * c01
    g0 = -gs * (d1 + d2) + gj * c12
    derivs = _Derivs(s=s, c=(c12, c20, c01), Ws=Ws, WJJ=WJJ)
    if kappa:
        nrm = cn / ca[:, None]
        h1, h2 = _cross(e2, nrm), _cross(nrm, e1)      # d|e1 x e2| / d p1, d p2
        gc = (-(h1 + h2), h1, h2)
        ga = (0.5 * WaJ)[:, None]
        g0, g1, g2 = g0 + ga * gc[0], g1 + ga * gc[1], g2 + ga * gc[2]
        derivs = replace(derivs, gc=gc, WaJJ=WaJJ)
    n = P.shape[0]
    if scatter is None:
        scatter = _scatter(n, T)
    return energy, scatter @ np.concatenate([g0, g1, g2]), J, derivs


def sphere_stretch(P, T, B, A, material):
    """(m,) s = |F|^2 of every triangle of the fold-free sphere map P against its rest shape."""
    return _sphere_eval(P, T, B, A, material[0], material[1])[3].s


def _scatter(n, T):
    """Sparse (n, 3m) sum of per-corner vectors onto vertices."""
    m = T.shape[0]
    return sp.csr_matrix((np.ones(3 * m), (T.T.ravel(), np.arange(3 * m))), shape=(n, 3 * m))


def _det_along(P, D, T, c):
    """Coefficients (4, m) of the cubic det[p0 + t d0, p1 + t d1, p2 + t d2] in t (the normalising
    retraction does not change its sign); c = the corners' cross products at P (p1xp2, p2xp0, p0xp1)."""
    p0, p1, p2 = _corners(P, T)
    d0, d1, d2 = _corners(D, T)
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)
    x12 = _cross(d1, d2)
    return np.stack([dot(p0, c[0]), dot(d0, c[0]) + dot(d1, c[1]) + dot(d2, c[2]),
                     dot(p0, x12) + dot(p1, _cross(d2, d0)) + dot(p2, _cross(d0, d1)), dot(d0, x12)])


def _first_fold(P, D, T, c, samples=64):
    """Smallest t in (0, 1] at which a triangle's det along P + t D reaches 0 (to 1e-3 of t), or
    None: the flip-free cut of a step D (newton_sphere's `trace`; a diagnostic, not on the hot path)."""
    k = _det_along(P, D, T, c)
    det = lambda t: k[0] + t * (k[1] + t * (k[2] + t * k[3]))
    grid = np.linspace(0.0, 1.0, samples + 1)[1:]
    bad = [i for i, t in enumerate(grid) if (det(t) <= 0).any()]
    if not bad:
        return None
    lo, hi = (grid[bad[0] - 1] if bad[0] else 0.0), grid[bad[0]]
    while hi - lo > 1e-3 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if (det(mid) <= 0).any() else (mid, hi)
    return float(hi)


def _sphere_line_search(P, D, max_move, e, dec, terms, T=None, cross=None, out=None):
    """Backtracking (Armijo) along the tangent step D with the normalising retraction. The first
    trial moves no vertex more than max_move; any trial with a folded triangle has infinite
    energy, so accepted points are fold-free. With T and the cross products at P, trials that the
    cubic det along the step shows folded are skipped without an energy evaluation (most rejected
    trials are). Returns (P, energy, grad, J, _Derivs) or None; `out` (a dict) receives
    the first trial's t and the accepted one."""
    t = min(1.0, max_move / max(np.linalg.norm(D, axis=1).max(), 1e-300))
    if out is not None:
        out["first_trial"] = t
    cubic = None
    if T is not None:
        c = _det_along(P, D, T, cross)
        risky = np.abs(c[1]) * t + np.abs(c[2]) * t * t + np.abs(c[3]) * t ** 3 >= c[0]
        cubic = c[:, risky]
    first = True
    while t >= 1e-14:
        if cubic is not None and cubic.shape[1] and \
                (cubic[0] + t * (cubic[1] + t * (cubic[2] + t * cubic[3])) <= 0).any():
            t *= 0.5
            continue
        Pn = P + t * D
        Pn /= np.linalg.norm(Pn, axis=1, keepdims=True)
        # the first trial that passes the fold check is nearly always accepted, so it gets the
        # gradient at once; later trials get it only once accepted
        en, gn, Jn, dn = terms(Pn, first)
        if np.isfinite(en) and en <= e + 1e-4 * t * dec:
            if gn is None:
                en, gn, Jn, dn = terms(Pn)
            if out is not None:
                out["step"] = t
            return Pn, en, gn, Jn, dn
        first = False
        t *= 0.5
    return None


def sphere_preconditioner(n, T, P, edges=None):
    """Factorised graph Laplacian (1/edge-length weights, small shift), the relaxation's CG
    preconditioner: the membrane's stiffness is Laplacian-like, so this removes most of the
    mesh-size dependence of the iteration count. `edges`: unique_edges(T), if known."""
    e = unique_edges(T) if edges is None else edges
    w = 1.0 / np.maximum(np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1), 1e-12)
    W = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsc()
    d = np.asarray(W.sum(axis=1)).ravel()
    L = sp.diags(d * (1 + 1e-3)) - W
    return spd_solver(L)


# candidate axes for _smooth_frames: 7 points of a Fibonacci spiral on the upper half sphere,
# generic on purpose (a symmetric mesh, e.g. a cube's corners, can put vertices on every axis and
# diagonal of the coordinate frame)
_FRAME_AXES = np.array([[0.2839, 0.2391, 0.9286], [-0.6181, 0.0257, 0.7857], [0.5428, -0.5405, 0.6429],
                        [-0.0397, 0.8651, 0.5], [-0.5987, -0.717, 0.3571], [0.9681, 0.13, 0.2143],
                        [-0.8186, 0.5699, 0.0714]])
_FRAME_AXES /= np.linalg.norm(_FRAME_AXES, axis=1, keepdims=True)


def _smooth_frames(P):
    """Orthonormal tangent frames (n,3,2) that turn smoothly from point to point: u along a x p,
    v = p x u. They wind once around +-a, so a is the one of _FRAME_AXES farthest from every
    point; None when each passes within 1e-3 of a point (then _tangent_basis)."""
    near = np.abs(P @ _FRAME_AXES.T).max(axis=0)         # per axis: |cos| of the nearest point
    k = int(np.argmin(near))
    if near[k] > 1 - 5e-7:
        return None
    u = _cross(np.broadcast_to(_FRAME_AXES[k], P.shape), P)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = _cross(P, u)
    return np.stack([u, v], axis=2)


def _tangent_basis(P):
    """Two orthonormal tangent vectors per point of the unit sphere (n,3,2); the reference axis
    switches where |x| = 0.9, so neighbouring frames can differ by a quarter turn."""
    a = np.where(np.abs(P[:, [0]]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    u = _cross(P, a); u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = _cross(P, u)
    return np.stack([u, v], axis=2)


def _in_frames(Qt, corner_vecs, scale):
    """(m, 3, 2): each triangle corner's 3-vector (corner_vecs[a] (m,3)) in its vertex's tangent
    frame (Qt = the frame vectors at the corners, (_corners(Q0, T), _corners(Q1, T))), times
    scale (m,): the factor q of a rank-1 Hessian part q q'."""
    q = np.empty((scale.shape[0], 3, 2))
    for a, c in enumerate(corner_vecs):
        q[:, a, 0] = np.einsum("ij,ij->i", Qt[0][a], c)
        q[:, a, 1] = np.einsum("ij,ij->i", Qt[1][a], c)
    q *= scale[:, None, None]
    return q


def _gram(q):
    """(m, 3, 3): sum over the frame component i of q[:, a, i] q[:, b, i] (the same numbers as
    einsum("mai,mbi->mab"), in half its time)."""
    return q[:, :, None, 0] * q[:, None, :, 0] + q[:, :, None, 1] * q[:, None, :, 1]


# `reweight` starts once three steps in a row lower the energy by less than this share each: while
# it falls faster (a crushed start decompressing) the stiffness changes by orders of magnitude
# per step and a stiffness-weighted preconditioner is stale at once
REWEIGHT_PHASE = 0.05

# mean energy density below which the sphere map is within ~1% strain of an isometry (a round
# input): nothing is left to relax
ISOMETRIC = 1e-3

# `reweight` starts only if the last step lowered the energy by at least this many times tol:
# closer to the stop, the one to two steps' cost of a factorisation cannot pay back
REWEIGHT_WORTH = 3.0


@dataclass(frozen=True)
class RelaxOptions:
    """How newton_sphere relaxes and when it stops. Every default stop counts work (steps) or
    measures convergence; `time_budget` is the only clock, and only when the caller sets it."""
    tol: float = 3e-3               # converged: relative energy decrease (actual and predicted) below this
    window: int = 3                 # ... averaged over this many steps
    max_steps: int = 500            # hard budget in steps ('step limit')
    soft_steps: float = np.inf      # once the next step would pass this many, stop at a good_enough map
    good_enough: Callable = None    # gate of the soft budget, good_enough(P) -> bool
    hand_back: bool = False         # at the soft budget return a map that is not good enough
    converged_if: Callable = None   # a convergence stop also needs converged_if(P)
    time_budget: float = None       # the caller's wall-clock cap in seconds ('time budget')
    area: float = 0.0               # weight of the area term kappa (log chord area ratio)^2
    reweight: int = 0               # refresh the preconditioner with the stiffness every k steps
    cg_steps: int = 30              # CG iterations per step at most
    cg_min: int = 5                 # CG iterations per step at least
    trace: bool = False             # record per-step diagnostics in info['trace']


class _SphereHessian:
    """The relaxation's Gauss-Newton matrix in tangent coordinates, assembled into a fixed CSR
    pattern (linalg.ElementAssembly) every step: the barrier's (and the area term's) rank-1 parts
    per triangle plus the Dirichlet part 2 A Ws K3 (x) Q_a' Q_b summed per vertex pair."""

    def __init__(self, n, T, B, table=None):
        m = T.shape[0]
        self.n, self.T = n, T
        Dm = np.array([[-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]])
        self.K3 = Dm.T @ (B @ B.transpose(0, 2, 1)) @ Dm                 # (m,3,3)
        self.assemble = ElementAssembly(T, n, 2, table=None if table is None else table[:2])
        br, bc = self.assemble.block_rows, self.assemble.block_cols
        # the frame products Q_i' Q_j only for i <= j: block (j, i) is the transpose
        up = np.flatnonzero(br <= bc)
        up_t = np.searchsorted(br.astype(np.int64) * n + bc, bc[up].astype(np.int64) * n + br[up])
        self.nu = up.size
        self.UU = np.empty((2 * self.nu, 4))
        self.src = np.empty(br.size, dtype=np.int64)
        self.src[up] = np.arange(self.nu)
        self.src[up_t] = self.nu + np.arange(self.nu)
        self.up_r, self.up_c = br[up], bc[up]
        c = min(m, CHUNK)
        self.Hb = np.empty((c, 3, 3, 2, 2))
        self.tmp = np.empty((c, 3, 3))
        self.K = None
        # the scalar stiffness matrix for `reweight`: one entry per vertex pair
        self.ls_ptr = np.searchsorted(br, np.arange(n + 1)).astype(np.int32)
        self.ls_ind = bc.astype(np.int32)
        cols2 = (2 * np.arange(n)[:, None, None] + np.arange(2)[None, None, :]).repeat(3, axis=1).ravel()
        cols3 = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, None, :]).repeat(2, axis=1).ravel()
        # the lift v (tangent, 2n) -> Q v (3-D, 3n) and back, refilled with the frames per step
        self.lift = sp.csr_matrix((np.zeros(6 * n), cols2, np.arange(0, 6 * n + 1, 2)), shape=(3 * n, 2 * n))
        self.drop = sp.csr_matrix((np.zeros(6 * n), cols3, np.arange(0, 6 * n + 1, 3)), shape=(2 * n, 3 * n))

    def matrix(self, Q0, Q1, qJ, qC, Ws, A):
        """Refill and return the matrix for the frames (Q0, Q1) and the rank-1 factors qJ, qC."""
        summed = np.zeros((self.assemble.nblocks, 4))
        for a in range(0, qJ.shape[0], CHUNK):
            s = slice(a, a + CHUNK)
            self.assemble.add_blocks(summed, self._rank_one(qJ[s], None if qC is None else qC[s]), 9 * a)
        # the Dirichlet weights summed per vertex pair first, then one 2x2 frame product per pair
        kd = self.assemble.sum_blocks(((2 * A * Ws)[:, None, None] * self.K3).ravel())
        Qr = (Q0.take(self.up_r, axis=0), Q1.take(self.up_r, axis=0))
        Qc = (Q0.take(self.up_c, axis=0), Q1.take(self.up_c, axis=0))
        UU, nu = self.UU, self.nu
        for i in range(2):
            for j in range(2):
                qq = np.einsum("ka,ka->k", Qr[i], Qc[j])
                UU[:nu, 2 * i + j] = qq
                UU[nu:, 2 * j + i] = qq
        QQ = UU.take(self.src, axis=0)
        QQ *= kd[:, None]
        summed += QQ
        self.K = self.assemble.matrix(summed, out=self.K)
        return self.K

    def _rank_one(self, qJ, qC):
        """(9c, 4) the rank-1 parts' blocks Hb[t, a, b, i, j] = qJ[t, a, i] qJ[t, b, j] (+ the
        same of qC) of a chunk of c triangles, in one buffer."""
        c = qJ.shape[0]
        Hb, tmp = self.Hb[:c], self.tmp[:c]
        for i in range(2):
            for j in range(2):
                np.multiply(qJ[:, :, None, i], qJ[:, None, :, j], out=Hb[:, :, :, i, j])
                if qC is not None:
                    np.multiply(qC[:, :, None, i], qC[:, None, :, j], out=tmp)
                    Hb[:, :, :, i, j] += tmp
        return Hb.reshape(-1, 4)

    def stiffness_preconditioner(self, qJ, qC, Ws, A):
        """Factorised scalar stiffness: the Dirichlet part exactly, the rank-1 parts averaged
        over the two tangent directions."""
        sc = (2 * A * Ws)[:, None, None] * self.K3 + 0.5 * _gram(qJ)
        if qC is not None:
            sc += 0.5 * _gram(qC)
        n = self.n
        Ls = sp.csr_matrix((self.assemble.sum_blocks(sc.ravel()), self.ls_ind, self.ls_ptr), shape=(n, n))
        dl = Ls.diagonal()
        return spd_solver(Ls + sp.diags(1e-3 * dl + 1e-9 * dl.mean()))

    def lifted(self, precond, Q, smooth):
        """v -> L^-1 per frame coordinate (smooth frames), or Q' L^-1 Q v for frames that jump."""
        n = self.n
        if smooth:
            return lambda v: precond(v.reshape(n, 2)).ravel()
        self.lift.data[:] = Q.ravel()
        self.drop.data[:] = Q.transpose(0, 2, 1).ravel()
        return lambda v: self.drop @ precond((self.lift @ v).reshape(n, 3)).ravel()


def _frames_and_factors(P, T, A, J, d, area):
    """(Q, smooth, Q0, Q1, qJ, qC) at P: the tangent frames and the rank-1 Hessian factors of the
    barrier (and of the area term, else None) in them."""
    # the barrier's exact curvature lets a Newton step grow a crushed triangle's J by only 4/3;
    # a third of it doubles J, and the line search guards the step
    WJJ = np.where(J < 1, d.WJJ / 3, d.WJJ)
    Q = _smooth_frames(P)
    smooth = Q is not None
    if not smooth:
        Q = _tangent_basis(P)
    Q0, Q1 = np.ascontiguousarray(Q[:, :, 0]), np.ascontiguousarray(Q[:, :, 1])
    Qt = (_corners(Q0, T), _corners(Q1, T))
    qJ = _in_frames(Qt, d.c, np.sqrt(A * WJJ) / (2 * A))
    qC = _in_frames(Qt, d.gc, np.sqrt(A * d.WaJJ) / (2 * A)) if area else None
    return Q, smooth, Q0, Q1, qJ, qC


def _newton_direction(K, g, Q0, Q1, lifted, opts, row):
    """(tangent step D (n,3), directional derivative, curvature d'Kd or None) by truncated CG
    from the tangent gradient; a poor CG direction falls back to the preconditioned gradient."""
    n = Q0.shape[0]
    gt = np.stack([np.einsum("ij,ij->i", Q0, g), np.einsum("ij,ij->i", Q1, g)], axis=1).ravel()
    d = pcg(K, -gt, lifted, rtol=5e-2, maxiter=opts.cg_steps, miniter=opts.cg_min, info=row)
    dec = dot(gt, d)
    if dec >= 0:
        d = -lifted(gt); dec = dot(gt, d)
    curv = dot(d, K @ d) if row is not None else None
    d = d.reshape(n, 2)
    return Q0 * d[:, :1] + Q1 * d[:, 1:], dec, curv


def _stop_reason(it, recent, P, e, A, opts, used):
    """Why the relaxation stops after step `it`, or None to go on."""
    window = max(opts.window, 1)
    if (len(recent) == window and sum(recent) / len(recent) < opts.tol
            and (opts.converged_if is None or opts.converged_if(P))):
        return "converged"
    if e < ISOMETRIC * A.sum():
        return "isometric"
    if opts.time_budget is not None and used > opts.time_budget:
        return "time budget"
    if it + 1 > opts.soft_steps and opts.good_enough is not None:
        if opts.good_enough(P):
            return "soft budget"
        if opts.hand_back:
            return "not good enough"
    return None


@dataclass
class RelaxSetup:
    """What newton_sphere builds before its first step (a factorisation of the whole mesh and
    the Hessian's pattern), to share between relaxations of one mesh. newton_sphere drops
    `precond` (None) when it moves to the stiffness preconditioner, so that only one
    factorisation of the whole mesh is held at a time; the next relaxation then builds it."""
    precond: Callable         # sphere_preconditioner of the start, or None
    hessian: _SphereHessian


def relax_setup(P, T, B, table=None):
    """newton_sphere's RelaxSetup at the fold-free map P (n, 3) of T on the unit sphere (as
    newton_sphere normalises it) with rest shapes B; `table` as in newton_sphere."""
    n = P.shape[0]
    return RelaxSetup(sphere_preconditioner(n, T, P, None if table is None else table[0]),
                      _SphereHessian(n, T, B, table))


def newton_sphere(P, T, B, A, material=(1.0, 0.1), options=None, progress=None, table=None, setup=None):
    """Flip-free Newton-type relaxation on the unit sphere in tangent coordinates.

    The per-triangle Hessian keeps its two positive parts, the Dirichlet stiffness 2 Ws (K (x) I3)
    and the barrier's curvature WJJ dJ dJ', so it is PSD without an eigen-decomposition (a
    Gauss-Newton-like model). Each system is solved by truncated CG, preconditioned by the
    factorised graph Laplacian of the start applied per frame coordinate (the frames turn
    smoothly, _smooth_frames; where they cannot, the step is lifted to 3-D). With
    `options.reweight` = k the preconditioner becomes the factorised scalar stiffness once the
    energy falls slowly (REWEIGHT_PHASE) and is refreshed every k steps. A trial point with any
    J <= 0 has infinite energy, so every accepted step is fold-free.

    Parameters
    ----------
    P : (n, 3) start on the sphere (fold-free); T : (m, 3) triangles;
    B, A : rest shapes and areas (rest_shapes); material : (C10, C01).
    options : RelaxOptions, its stops: converged, isometric (ISOMETRIC), soft budget / not good
        enough, time budget (only the caller's), step limit, no descent.
    progress : callable(fraction) or None.
    table : (edges, tri_edge, ...) of T (mesh.edge_triangles), if known.
    setup : relax_setup(P', T, B, table) of an earlier map P' of the same mesh (a relaxation that
        goes on from where another stopped), or None to build it at P.

    Returns
    -------
    P : (n, 3) relaxed map; info : dict(steps, stopped, energy_start, energy, seconds,
    time_limited, reweighted_from, energies, trace); J : (m,) signed chord area ratios.
    """
    opts = RelaxOptions() if options is None else options
    C10, C01 = material
    t0 = time.perf_counter()
    n = P.shape[0]
    P = P / np.linalg.norm(P, axis=1, keepdims=True)
    S_ = _scatter(n, T)
    terms = lambda X, grad=True: _sphere_eval(X, T, B, A, C10, C01, S_, grad, opts.area)
    e, g, J, d = terms(P)
    info = dict(steps=0, stopped="invalid start", energy_start=e, energy=e, seconds=0.0,
                time_limited=False, reweighted_from=None, energies=[], trace=[] if opts.trace else None)
    if not np.isfinite(e):
        return P, info, J
    setup = relax_setup(P, T, B, table) if setup is None else setup
    if setup.precond is None:
        setup.precond = sphere_preconditioner(n, T, P, None if table is None else table[0])
    precond, hess = setup.precond, setup.hessian
    h = np.sqrt(A.mean())
    reweight_at, e_prev, slow, recent = None, np.inf, 0, []
    it, stopped = 0, "step limit"
    for it in range(1, opts.max_steps + 1):
        Q, smooth, Q0, Q1, qJ, qC = _frames_and_factors(P, T, A, J, d, opts.area)
        K = hess.matrix(Q0, Q1, qJ, qC, d.Ws, A)
        slow = slow + 1 if e_prev - e < REWEIGHT_PHASE * e_prev else 0
        # a factorisation costs one to two steps: not worth it when the last step came close to the stop
        worth = bool(recent) and recent[-1] >= REWEIGHT_WORTH * opts.tol
        if opts.reweight and reweight_at is None and slow >= 3 and worth:
            reweight_at = it
        e_prev = e
        if reweight_at is not None and (it - reweight_at) % opts.reweight == 0:
            precond = setup.precond = None      # the old factorisation goes before the new one
            precond = hess.stiffness_preconditioner(qJ, qC, d.Ws, A)
        row = {} if opts.trace else None
        D, dec, curv = _newton_direction(K, g, Q0, Q1, hess.lifted(precond, Q, smooth), opts, row)
        if row is not None:
            row.update(cg=row.pop("iterations"), cg_residual=row.pop("residual"),
                       fold=_first_fold(P, D, T, d.c))
        # the first trial moves no vertex more than 8 rest edges
        found = _sphere_line_search(P, D, 8.0 * h, e, dec, terms, T, d.c, out=row)
        if found is None:
            stopped = "no descent"
            break
        Pn, en, gn, Jn, dn = found
        if row is not None:
            t = row["step"]
            row.update(actual=e - en, predicted=-(t * dec + 0.5 * t * t * curv))
            info["trace"].append(row)
        # converged = small actual and small predicted decrease (half the Newton decrement): a line
        # search that cuts a big predicted step short is a stall, not convergence
        recent = (recent + [max(e - en, -0.5 * dec) / max(abs(e), 1e-30)])[-max(opts.window, 1):]
        P, e, g, J, d = Pn, en, gn, Jn, dn
        info["energies"].append(e)
        used = time.perf_counter() - t0
        if progress:
            f = it / min(opts.max_steps, max(opts.soft_steps + 1, 1))
            progress(min(1.0, f if opts.time_budget is None else max(f, used / opts.time_budget)))
        stopped = _stop_reason(it, recent, P, e, A, opts, used)
        if stopped is not None:
            break
    else:
        stopped = "step limit"
    info.update(steps=it, stopped=stopped, energy=e, seconds=time.perf_counter() - t0,
                time_limited=stopped == "time budget", reweighted_from=reweight_at)
    return P, info, J
