"""Flip-free nonlinear interior map (goes past the paper's Sec. 3 truss FE).

The linear truss embedding of the paper is not guaranteed bijective in 3-D (Tutte's theorem does
not carry over; Alexa 2023), so when a tet inverts we compute the interior with a hyperelastic
barrier energy instead:

    psi(F) = |F|^2 J^(-2/3) + kappa (J + 1/J),      F = D_s D_m^-1,  J = det F,

(the 3-D conformal AMIPS term plus a volume barrier; both are minimal at rotations and psi -> inf
as J -> 0+, so a descent method that never crosses J = 0 can never invert a tet). The rest shape
is the input tet mesh scaled to the ball's volume, so J ~ 1 is reachable.

Minimization: projected Newton (per-tet Hessians, PSD-projected in closed form from the analytic
eigensystem of the isotropic energy, BarrierEnergy._hessian, with a closed-form 3x3 eigensolver,
eigh3), sparse solve on the free DOFs, flip-free backtracking line search (halve until every det
> 0) plus Armijo when the boundary is fixed. The boundary is loaded incrementally: each Newton
step also moves the boundary towards its sphere position; the line search step is the increment,
so an increment that would invert something is halved, and every accepted configuration has
every tet positive. Starting point is the identity (valid), optionally stepping first along the
truss solution as far as it stays valid ('auto').
"""
import time
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .linalg import dot, one_blas_thread     # dot: one summation order, whatever BLAS does
from .mesh import TimeBudgetExceeded
from .quality import chord_orientation
from .tetrahedra import signed_volumes

KAPPA = 1.0
HESSIAN_BLOCK = 4096


def _ds(Y, tets):
    y0 = Y[tets[:, 0]]
    return np.stack([Y[tets[:, i]] - y0 for i in (1, 2, 3)], axis=2)  # (t,3,3) columns


class BarrierEnergy:
    def __init__(self, X_rest, tets, free, kappa=KAPPA, Dm=None, weight=None):
        """Dm: per-tet rest edge matrices (t,3,3), instead of the edges of X_rest's tets;
        weight: per-tet factors on the rest volumes."""
        self.eps = None   # None: pure barrier; > 0: Garanzha et al. regularized J (untangling)
        self.tets = tets
        Dm = _ds(X_rest, tets) if Dm is None else Dm
        self.vol = det3(Dm) / 6.0
        if weight is not None:
            self.vol = self.vol * weight
        Bm = inv3(Dm)
        # F's parts as rows of (t,) arrays: F = sum_w (x_w - x_0) Bm[w - 1] (w = 1..3)
        self._Bs = np.ascontiguousarray(Bm.reshape(-1, 9).T)
        self._tc = np.ascontiguousarray(tets.T)
        self.kappa = kappa
        n = free.shape[0]
        self.n = n
        # int32 index arrays: the 144-per-tet pattern arrays dominate memory at 1M tets
        dof = (3 * tets[:, :, None] + np.arange(3)).reshape(-1, 12).astype(np.int32)  # (t,12)
        self.dof = dof
        self._dofT = np.ascontiguousarray(dof.T).ravel()
        fmask = np.repeat(free, 3)
        self.fmask = fmask
        fidx = np.full(3 * n, -1, np.int32)
        fidx[fmask] = np.arange(int(fmask.sum()))
        self.fidx = fidx
        self.nf = int(fmask.sum())
        # fixed CSR pattern of the free-free block: assembling is one sparse product per step
        self.gather, self.indptr, self.indices = _free_block(tets, free)
        self.nnz = self.indices.size

    def F_parts(self, Y):
        """The deformation gradients' entries f[3 a + j] = F[:, a, j], nine (t,) arrays
        (numpy's loops run over the tets: several times faster than (t,3,3) products)."""
        Yc = [np.ascontiguousarray(Y[:, a]) for a in range(3)]
        p0 = [np.take(y, self._tc[0]) for y in Yc]
        d = [[np.take(Yc[a], self._tc[w]) - p0[a] for a in range(3)] for w in (1, 2, 3)]
        B = self._Bs
        return [d[0][a] * B[j] + d[1][a] * B[3 + j] + d[2][a] * B[6 + j]
                for a in range(3) for j in range(3)]

    def F(self, Y):
        """Deformation gradients (t,3,3) of the tets at positions Y."""
        return np.stack(self.F_parts(Y), axis=1).reshape(-1, 3, 3)

    def dets(self, Y):
        """det F per tet at positions Y (the tets' volume ratios to rest)."""
        return _det_parts(self.F_parts(Y))

    def energy(self, Y):
        f = self.F_parts(Y)
        J = _det_parts(f)
        if self.eps is not None:
            J = chi(J, self.eps)
        if not np.all(J > 0):
            return np.inf
        I2 = sum(x * x for x in f)
        psi = I2 * J ** (-2.0 / 3.0) + self.kappa * (J + 1.0 / J)
        return dot(self.vol, psi)

    def grad_hess(self, Y, hessian=True, project=True):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return self._grad_hess(Y, hessian, project)

    def _grad_hess(self, Y, hessian, project):
        f = self.F_parts(Y)
        J = Jraw = _det_parts(f)
        if self.eps is not None:
            J = chi(J, self.eps)
        I2 = sum(x * x for x in f)
        k = self.kappa
        iJ = 1.0 / J
        fI = np.cbrt(iJ) ** 2                                              # J^(-2/3)
        fJ = -2.0 / 3.0 * I2 * fI * iJ + k * (1.0 - iJ * iJ)
        fIJ = -2.0 / 3.0 * fI * iJ
        fJJ = 10.0 / 9.0 * I2 * fI * iJ * iJ + 2.0 * k * iJ * iJ * iJ
        if self.eps is not None:
            # f(I2, chi(J)), chi = (J + sqrt(eps^2 + J^2)) / 2 > 0 even for inverted tets
            sq = np.sqrt(self.eps ** 2 + Jraw ** 2)
            c1 = J / sq; c2 = 0.5 * self.eps ** 2 / sq ** 3           # chi', chi''
            fJJ = fJJ * c1 * c1 + fJ * c2
            fJ = fJ * c1
            fIJ = fIJ * c1
        col = [(f[j], f[3 + j], f[6 + j]) for j in range(3)]
        G = [_cross3(col[1], col[2]), _cross3(col[2], col[0]), _cross3(col[0], col[1])]
        P = [2.0 * fI * f[3 * a + j] + fJ * G[j][a] for a in range(3) for j in range(3)]
        B, vol = self._Bs, self.vol
        gw = [[vol * (B[3 * w] * P[3 * a] + B[3 * w + 1] * P[3 * a + 1]
                      + B[3 * w + 2] * P[3 * a + 2]) for a in range(3)] for w in range(3)]
        g12 = np.stack([-(gw[0][a] + gw[1][a] + gw[2][a]) for a in range(3)]
                       + [x for r in gw for x in r])                          # (12,t)
        g12[~np.isfinite(g12)] = 0.0
        g = np.bincount(self._dofT, weights=g12.ravel(), minlength=3 * self.n)
        if not hessian:
            return g, None
        # in blocks: the modes and the (b,) temporaries stay in cache (in one piece they do
        # not, and a call costs more per tet)
        t = J.shape[0]
        H12 = np.empty((t, 12, 12))
        for i in range(0, t, HESSIAN_BLOCK):
            b = slice(i, i + HESSIAN_BLOCK)
            H12[b] = self._hessian([x[b] for x in f], fI[b], fJ[b], fIJ[b], fJJ[b],
                                   [x[b] for x in B], vol[b], project)
        return g, H12

    @staticmethod
    def _hessian(f, fI, fJ, fIJ, fJJ, B, vol, project):
        """Per-tet 12x12 Hessians (t,12,12) of vol psi(F), psi = f(|F|^2, J) (f linear in
        |F|^2), PSD-projected in closed form: with the rotation-variant SVD F = U diag(s) V^T
        (svd_parts) the 9x9 Hessian in F is block diagonal in the basis u_i v_j^T (Smith,
        Goes, Kim, "Analytic eigensystems for isotropic distortion energies", 2019): for i != j
        the twist and flip modes (u_i v_j^T -+ u_j v_i^T)/sqrt2 have eigenvalues 2 f_I +- f_J s_k
        (k the third index); the scaling modes u_i v_i^T span a 3x3 block (eigh3_parts). f: F's
        nine entries, B: the rest inverse Bm's, as (t,) arrays (_F_parts)."""
        t = fI.shape[0]
        u, s, v = svd_parts(f)
        K = _scaling_block(s, fI, fJ, fIJ, fJJ)
        # an element at the edge of floating range (untangling with tiny eps) must not poison
        # the whole system: drop its Hessian, the line search still sees its energy
        bad = ~(np.isfinite(fI) & np.isfinite(fJ))
        for x in K:
            bad |= ~np.isfinite(x)
        if bad.any():
            K = [np.where(bad, 0.0, x) for x in K]
        wk, qk, unsure = eigh3_parts(*K)
        if unsure.any():
            Km = np.stack([K[i] for i in (0, 3, 4, 3, 1, 5, 4, 5, 2)], axis=1).reshape(t, 3, 3)
            wk, qk = _lapack_where(wk, qk, unsure, Km)
        ts = [fJ * s[k] for k in range(3)]
        lam = list(wk) + [2.0 * fI + x for x in ts] + [2.0 * fI - x for x in ts]
        if bad.any():
            lam = [np.where(bad, 0.0, x) for x in lam]
        # projected Newton: drop negative curvature per element; the twists' and flips'
        # 1/sqrt2, squared
        lam = [(np.maximum(x, 0.0) if project else x) * (vol if k < 3 else 0.5 * vol)
               for k, x in enumerate(lam)]
        root = project and all(bool(np.all(x >= 0)) for x in lam)
        modes = _modes(u, v, qk, B, [np.sqrt(x) for x in lam] if root else None)   # (t,12,9)
        if root:         # H = (sqrt(lam) modes)^T (sqrt(lam) modes): one product, faster
            return modes @ modes.transpose(0, 2, 1)
        modes_l = modes * np.stack(lam, axis=1)[:, None, :]
        return modes_l @ modes.transpose(0, 2, 1)

    def assemble_free(self, H12):
        """The free-free block of the sum of the per-tet Hessians H12 (t,12,12), CSR."""
        data = self.gather @ H12.reshape(-1)
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.nf, self.nf))

    def hess_vec(self, H12, d):
        dl = d[self.dof]                                             # (t,12)
        y = np.einsum("tij,tj->ti", H12, dl)
        return np.bincount(self.dof.ravel(), weights=y.ravel(), minlength=3 * self.n)


def _free_block(tets, free):
    """CSR structure (indptr, indices) of the free-free block of a tet mesh's Hessian over the
    DOFs 3 v + a (column indices sorted), and `gather`, a 0/1 sparse matrix (nnz, 144 t) that
    sums the per-tet entries (tet, 3 w + a, 3 w' + b) into it. Built from the vertex pairs of
    the tets (16 per tet, not the 144 entries): each pair is a 3x3 block of the CSR."""
    t = tets.shape[0]
    nfv = int(free.sum())
    fvi = np.full(free.shape[0], -1, np.int64)
    fvi[free] = np.arange(nfv)
    ft = fvi[tets]                                                          # (t,4)
    r, c = np.repeat(ft, 4, axis=1).ravel(), np.tile(ft, (1, 4)).ravel()    # pair 4 w + w'
    q = np.flatnonzero((r >= 0) & (c >= 0))
    ukey, pinv = np.unique(r[q] * nfv + c[q], return_inverse=True)         # rows, then cols
    pr, pc = ukey // max(nfv, 1), ukey % max(nfv, 1)
    deg = np.bincount(pr, minlength=nfv)
    start = np.concatenate([[0], np.cumsum(deg)])
    # DOF row 3 r + a holds r's pairs in order, 3 columns each: slot of (a, b, pair); the
    # arrays are (9, pairs), so numpy's loops run over the long axis
    ai, bi = np.divmod(np.arange(9), 3)
    slot = (9 * start[pr] + 3 * (np.arange(ukey.size) - start[pr])
            + ai[:, None] * (3 * deg[pr]) + bi[:, None])
    idx = np.int32 if 9 * ukey.size < 2 ** 31 else np.int64
    slot = slot.astype(idx)
    indices = np.empty(9 * ukey.size, idx)
    indices[slot] = 3 * pc.astype(idx) + bi[:, None].astype(idx)
    indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * deg, 3))]).astype(idx)
    # the flat index of entry (a, b) of pair q = 16 tet + 4 w + w' in the (t,12,12) Hessians
    ent = np.int32 if 144 * t < 2 ** 31 else np.int64
    flat = (144 * (q // 16) + 36 * ((q // 4) % 4) + 3 * (q % 4)).astype(ent)
    cols = (flat + (12 * ai + bi).astype(ent)[:, None]).ravel()
    rows = np.take(slot, pinv.ravel(), axis=1).ravel()
    gather = sp.csr_matrix((np.ones(cols.size, np.int8), (rows, cols)),
                           shape=(indices.size, 144 * t))
    return gather, indptr, indices


_PI, _PJ, _PK = np.array([1, 0, 0]), np.array([2, 2, 1]), np.array([0, 1, 2])   # (i, j), k


def _dot3(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _cross3(x, y):
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


def _scaling_block(s, fI, fJ, fIJ, fJJ):
    """The 3x3 Hessian block of f(|F|^2, J) on the scaling modes u_i v_i^T, at F = diag(s):
    fJJ g g^T + 2 fIJ (s g^T + g s^T) + fJ (d^2 J / ds ds) + 2 fI I, g = cof(diag s). Its
    entries (00, 11, 22, 01, 02, 12) as (t,) arrays."""
    g = (s[1] * s[2], s[0] * s[2], s[0] * s[1])
    K = []
    for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)):
        x = fJJ * g[i] * g[j] + 2.0 * fIJ * (s[i] * g[j] + g[i] * s[j])
        K.append(x + (2.0 * fI if i == j else fJ * s[3 - i - j]))
    return K


def _modes(u, v, q, B, c):
    """The nine modes' 12-vectors, scaled by c (nine (t,) arrays; None: 1), as (t,12,9) (entry 3 w + a of vertex w's
    coordinate a): dF = u v^T moves vertex w by u (M v)[w], M = dF/dx (rows -sum(Bm), Bm).
    Scaling modes sum_i q_ik u_i v_i^T, then twists, flips u_i v_j^T -+ u_j v_i^T."""
    Mv = [[B[3 * w] * v[j][0] + B[3 * w + 1] * v[j][1] + B[3 * w + 2] * v[j][2]
           for w in range(3)] for j in range(3)]                     # (M v_j)[w + 1]
    Mv = [[-(m[0] + m[1] + m[2])] + m for m in Mv]
    cols = []
    for k in range(3):
        qc = [q[k][i] if c is None else c[k] * q[k][i] for i in range(3)]
        z = [[qc[i] * u[i][a] for a in range(3)] for i in range(3)]
        cols.append([z[0][a] * Mv[0][w] + z[1][a] * Mv[1][w] + z[2][a] * Mv[2][w]
                     for w in range(4) for a in range(3)])
    tw, fl = [], []
    for p, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
        A = [u[i][a] * Mv[j][w] for w in range(4) for a in range(3)]
        Bv = [u[j][a] * Mv[i][w] for w in range(4) for a in range(3)]
        if c is None:
            tw.append([x - y for x, y in zip(A, Bv)])
            fl.append([x + y for x, y in zip(A, Bv)])
        else:
            tw.append([c[3 + p] * (x - y) for x, y in zip(A, Bv)])
            fl.append([c[6 + p] * (x + y) for x, y in zip(A, Bv)])
    cols += tw + fl
    return np.stack([m[e] for e in range(12) for m in cols], axis=1).reshape(-1, 12, 9)


def rotation_svd(F):
    """Batched F = U diag(s) V^T with U, V rotations (a reflection goes into s[:, 2], which may
    be negative): svd_parts on F's entries."""
    t = F.shape[0]
    u, s, v = svd_parts(list(np.ascontiguousarray(F.reshape(t, 9).T)))
    U = np.stack([u[i][a] for a in range(3) for i in range(3)], axis=1).reshape(t, 3, 3)
    Vt = np.stack([v[i][a] for i in range(3) for a in range(3)], axis=1).reshape(t, 3, 3)
    return U, np.stack(s, axis=1), Vt


def svd_parts(f):
    """rotation_svd on F's nine entries f[3 a + j] = F[:, a, j], (t,) arrays. V from the
    eigenvectors of F^T F (eigh3_parts; v_3 = v_1 x v_2), u_i = F v_i / s_i for the two
    largest, u_3 = u_1 x u_2: several times faster than LAPACK's batched SVD; tets with s_2 <
    1e-6 s_1 (two directions crushed, where F v_2 is rounding noise) or an unreliable
    eigensystem go to LAPACK. Returns u, s, v: u[i][a] the a-th entry of u_i, s[i], v[i][a]."""
    col = [(f[j], f[3 + j], f[6 + j]) for j in range(3)]
    d = _dot3
    _, (_, v2, v1), bad = eigh3_parts(d(col[0], col[0]), d(col[1], col[1]), d(col[2], col[2]),
                                      d(col[0], col[1]), d(col[0], col[2]), d(col[1], col[2]))
    v3 = _cross3(v1, v2)
    Fv = lambda v: tuple(f[3 * a] * v[0] + f[3 * a + 1] * v[1] + f[3 * a + 2] * v[2]
                         for a in range(3))
    a, b = Fv(v1), Fv(v2)
    with np.errstate(invalid="ignore", divide="ignore"):     # F = 0: LAPACK below
        s1 = np.sqrt(d(a, a))
        u1 = tuple(x / s1 for x in a)
        ub = d(u1, b)
        b = tuple(x - ub * y for x, y in zip(b, u1))
        s2 = np.sqrt(d(b, b))
        u2 = tuple(x / s2 for x in b)
        u3 = _cross3(u1, u2)
        s3 = d(u3, Fv(v3))
    u, s, v = [list(u1), list(u2), list(u3)], [s1, s2, s3], [list(v1), list(v2), list(v3)]
    weak = ~(s2 > 1e-6 * s1) | bad
    if weak.any():
        Uw, sw, Vtw = np.linalg.svd(np.stack([x[weak] for x in f], axis=1).reshape(-1, 3, 3))
        fu, fv = det3(Uw) < 0, det3(Vtw) < 0
        Uw[fu, :, 2] *= -1.0; sw[fu, 2] *= -1.0
        Vtw[fv, 2, :] *= -1.0; sw[fv, 2] *= -1.0
        for i in range(3):
            s[i] = _put(s[i], weak, sw[:, i])
            for c in range(3):
                u[i][c] = _put(u[i][c], weak, Uw[:, c, i])
                v[i][c] = _put(v[i][c], weak, Vtw[:, i, c])
    return u, s, v


EIGH3_RESIDUAL = 1e-12


def eigh3(A):
    """Batched eigensystem of symmetric 3x3 matrices in closed form (eigh3_parts), as
    np.linalg.eigh but several times faster on many small matrices.

    Parameters
    ----------
    A : (t,3,3) symmetric (the mean of A and A^T is used).

    Returns
    -------
    w : (t,3) eigenvalues, ascending.
    Q : (t,3,3) orthonormal eigenvectors in its columns. Matrices whose eigenvector residual
        exceeds EIGH3_RESIDUAL |A| go to LAPACK.
    """
    A = np.asarray(A, np.float64)
    t = A.shape[0]
    a = A.reshape(t, 9)
    w, q, bad = eigh3_parts(a[:, 0], a[:, 4], a[:, 8], 0.5 * (a[:, 1] + a[:, 3]),
                            0.5 * (a[:, 2] + a[:, 6]), 0.5 * (a[:, 5] + a[:, 7]))
    w, q = _lapack_where(w, q, bad, A)
    w = np.stack(w, axis=1)
    Q = np.stack([np.stack([c[i] for c in q], axis=1) for i in range(3)], axis=1)
    return w, Q


def _lapack_where(w, q, bad, A):
    """eigh3_parts' (w, q) with LAPACK's eigensystem of A (t,3,3) where `bad` (and A is
    finite: a non-finite input gives NaN, as LAPACK cannot)."""
    redo = bad & np.isfinite(A).all(axis=(1, 2))
    if not redo.any():
        return w, q
    wl, Ql = np.linalg.eigh(A[redo])
    w = tuple(_put(w[k], redo, wl[:, k]) for k in range(3))
    q = tuple(tuple(_put(q[k][c], redo, Ql[:, c, k]) for c in range(3)) for k in range(3))
    return w, q


def _put(x, mask, y):
    x = x.copy()
    x[mask] = y
    return x


def eigh3_parts(a00, a11, a22, a01, a02, a12):
    """eigh3 on the six entries of symmetric 3x3 matrices, each a (t,) array. Scaled and
    shifted, C = (A - q I) / s: the eigenvalue set apart from the other two (the largest when
    det C >= 0, else the smallest; Eberly, "A robust eigensolver for 3x3 symmetric matrices",
    2014) by the trigonometric formula, its eigenvector the longest cross product of two rows
    of C - lambda I; the other two by one Jacobi rotation of C on the orthogonal complement,
    exact for repeated eigenvalues. Returns the eigenvalues (ascending) and eigenvectors, each
    a 3-tuple of (t,) arrays, and where the residual of the first eigenvector exceeds
    EIGH3_RESIDUAL (those results are not to be used)."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        sc = np.abs(a00)
        for x in (a11, a22, a01, a02, a12):
            sc = np.maximum(sc, np.abs(x))
        sc = np.where(sc > 0, sc, 1.0)
        inv = 1.0 / sc
        c00, c11, c22 = a00 * inv, a11 * inv, a22 * inv
        c01, c02, c12 = a01 * inv, a02 * inv, a12 * inv
        q = (c00 + c11 + c22) / 3.0
        c00 = c00 - q; c11 = c11 - q; c22 = c22 - q
        p = np.sqrt((c00 * c00 + c11 * c11 + c22 * c22
                     + 2.0 * (c01 * c01 + c02 * c02 + c12 * c12)) / 6.0)
        ip = 1.0 / np.where(p > 0, p, 1.0)
        d00, d11, d22, d01, d02, d12 = c00 * ip, c11 * ip, c22 * ip, c01 * ip, c02 * ip, c12 * ip
        r = 0.5 * (d00 * (d11 * d22 - d12 * d12) - d01 * (d01 * d22 - d12 * d02)
                   + d02 * (d01 * d12 - d11 * d02))                         # cos(3 phi)
        phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
        top = r >= 0
        lam = 2.0 * p * np.cos(np.where(top, phi, phi + 2.0 * np.pi / 3.0))
        v = _null_vector(c00 - lam, c11 - lam, c22 - lam, c01, c02, c12)
        # the other two follow v to rounding, so its residual says whether the result holds
        Cv = _sym_times(c00, c11, c22, c01, c02, c12, v)
        res = np.maximum(np.maximum(np.abs(Cv[0] - lam * v[0]), np.abs(Cv[1] - lam * v[1])),
                         np.abs(Cv[2] - lam * v[2]))
        u, w = _complement(v)
        la, lb, qa, qb = _jacobi2(c00, c11, c22, c01, c02, c12, u, w)
        swap = la > lb
        lo, hi = np.where(swap, lb, la), np.where(swap, la, lb)
        qlo = tuple(np.where(swap, qb[i], qa[i]) for i in range(3))
        qhi = tuple(np.where(swap, qa[i], qb[i]) for i in range(3))
        pick = lambda x, y: tuple(np.where(top, x[i], y[i]) for i in range(3))
        wl = (np.where(top, lo, lam), np.where(top, hi, lo), np.where(top, lam, hi))
        return (tuple((x + q) * sc for x in wl), (pick(qlo, v), pick(qhi, qlo), pick(v, qhi)),
                ~(res <= EIGH3_RESIDUAL))


def _null_vector(e00, e11, e22, e01, e02, e12):
    """Unit null vector of a rank-2 symmetric 3x3 (the longest cross product of two rows);
    (1, 0, 0) for the zero matrix."""
    x = [(e01 * e12 - e02 * e11, e02 * e01 - e00 * e12, e00 * e11 - e01 * e01),
         (e01 * e22 - e02 * e12, e02 * e02 - e00 * e22, e00 * e12 - e01 * e02),
         (e11 * e22 - e12 * e12, e12 * e02 - e01 * e22, e01 * e12 - e11 * e02)]
    n = [c[0] * c[0] + c[1] * c[1] + c[2] * c[2] for c in x]
    v, nv = list(x[0]), n[0]
    for c, nc in zip(x[1:], n[1:]):
        more = nc > nv
        v = [np.where(more, c[i], v[i]) for i in range(3)]
        nv = np.where(more, nc, nv)
    ok = nv > 0
    iv = 1.0 / np.sqrt(np.where(ok, nv, 1.0))
    return tuple(np.where(ok, v[i] * iv, float(i == 0)) for i in range(3))


def _sym_times(c00, c11, c22, c01, c02, c12, x):
    return (c00 * x[0] + c01 * x[1] + c02 * x[2], c01 * x[0] + c11 * x[1] + c12 * x[2],
            c02 * x[0] + c12 * x[1] + c22 * x[2])


def _complement(v):
    """An orthonormal pair (u, w) with (v, u, w) orthonormal, for unit v."""
    v0, v1, v2 = v
    bx = np.abs(v0) > np.abs(v1)
    un = 1.0 / np.sqrt(np.where(bx, v0 * v0 + v2 * v2, v1 * v1 + v2 * v2))
    u = (np.where(bx, -v2, 0.0) * un, np.where(bx, 0.0, v2) * un, np.where(bx, v0, -v1) * un)
    return u, _cross3(v, u)


def _jacobi2(c00, c11, c22, c01, c02, c12, u, w):
    """Eigenpairs of C restricted to span(u, w): one Jacobi rotation of the 2x2."""
    Cu = _sym_times(c00, c11, c22, c01, c02, c12, u)
    Cw = _sym_times(c00, c11, c22, c01, c02, c12, w)
    m00, m11, m01 = _dot3(u, Cu), _dot3(w, Cw), 0.5 * (_dot3(u, Cw) + _dot3(w, Cu))
    rot = m01 != 0
    tau = (m11 - m00) / (2.0 * np.where(rot, m01, 1.0))
    tn = np.where(tau >= 0, 1.0, -1.0) / (np.abs(tau) + np.sqrt(1.0 + tau * tau))
    tn = np.where(rot, tn, 0.0)
    cs = 1.0 / np.sqrt(1.0 + tn * tn)
    sn = tn * cs
    qa = tuple(cs * u[i] - sn * w[i] for i in range(3))
    qb = tuple(sn * u[i] + cs * w[i] for i in range(3))
    return m00 - tn * m01, m11 + tn * m01, qa, qb


def chi(J, eps):
    """Garanzha's regularized J, (J + sqrt(eps^2 + J^2)) / 2, written eps^2 / (2 (sqrt - J)) for
    J < 0: the sum cancels there (J = -10, eps = 1e-4: a relative error of 1e-5 in chi, 1e-4 in
    the Hessian)."""
    sq = np.sqrt(eps * eps + J * J)
    return np.where(J >= 0, 0.5 * (J + sq), 0.5 * eps * eps / (sq - np.minimum(J, 0.0)))


def inv3(M):
    """Batched 3x3 inverse in closed form: rows of M^-1 are (c1 x c2, c2 x c0, c0 x c1) / det.
    Much faster than LAPACK's batched inv for many tiny matrices."""
    c0, c1, c2 = M[:, :, 0], M[:, :, 1], M[:, :, 2]
    r = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=1)
    det = np.einsum("ij,ij->i", c0, r[:, 0])
    return r / det[:, None, None]


def _det_parts(f):
    return (f[0] * (f[4] * f[8] - f[5] * f[7]) - f[1] * (f[3] * f[8] - f[5] * f[6])
            + f[2] * (f[3] * f[7] - f[4] * f[6]))


def det3(M):
    return np.einsum("ij,ij->i", M[:, :, 0], np.cross(M[:, :, 1], M[:, :, 2]))


def block_jacobi(A):
    """Inverse of the 3x3 diagonal blocks (one per free vertex) as a sparse preconditioner."""
    n = A.shape[0]
    nb = n // 3
    B = np.zeros((nb, 3, 3))
    for k in (-2, -1, 0, 1, 2):
        d = A.diagonal(k)
        i = np.arange(d.size) + max(0, -k)      # row index
        j = i + k
        same = (i // 3) == (j // 3)
        B[i[same] // 3, i[same] % 3, j[same] % 3] = d[same]
    Binv = inv3(B)
    r = (3 * np.arange(nb)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, 2)
    c = (3 * np.arange(nb)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, 1)
    return sp.csr_matrix((Binv.ravel(), (r.ravel(), c.ravel())), shape=(n, n))


PIN_BLAS_ABOVE = 4096


def solve_spd(A, b, method="cg", rtol=1e-8, x0=None, maxiter=5000):
    """SPD solve. CG with a 3x3 block-Jacobi preconditioner: far faster than SuperLU
    on 3-D tet meshes (SuperLU's fill-in) and needs no extra memory. Above PIN_BLAS_ABOVE
    unknowns BLAS runs on one thread: its dot products (OpenBLAS threads them from ~10k
    entries) would sum in an order that depends on the thread count (pinning costs ~1 ms)."""
    run = _solve_spd_pinned if A.shape[0] > PIN_BLAS_ABOVE else _solve_spd
    return run(A, b, method, rtol, x0, maxiter)


def _solve_spd(A, b, method, rtol, x0, maxiter):
    if method == "cg":
        M = block_jacobi(A)
        x, info = spla.cg(A, b, x0=x0, rtol=rtol, maxiter=maxiter, M=M)
        if info == 0:
            return x
    return spla.spsolve(A.tocsc(), b, permc_spec="MMD_AT_PLUS_A")


_solve_spd_pinned = one_blas_thread(_solve_spd)


def _solve(A, b, method="cg"):
    # A is PSD-projected; a tiny diagonal shift makes it SPD where an element has zero modes.
    d = A.diagonal()
    A = A + sp.diags(np.full(A.shape[0], 1e-9 * (d.mean() if d.size else 1.0)))
    return solve_spd(A, b, method=method, rtol=1e-6)


def _max_valid_step(E, Y, D, alpha=1.0, min_alpha=1e-12, margin=0.0):
    """Largest alpha = 2^-k <= 1 with every det(Y + alpha D) > margin*rest (vectorized check)."""
    while alpha >= min_alpha:
        J = E.dets(Y + alpha * D)
        if np.all(J > margin):
            return alpha
        alpha *= 0.5
    return 0.0


EPS_FLOOR = 0.1
# eps never below this (J is relative to the rest shape): at 1e-10 the untangling stalled with
# tets at J ~ -1e-11 (a Hessian spanning ~30 orders of magnitude); 1e-5..1e-3 untangle
EPS_MIN = 1e-4


IDLE_ROUNDS = 3     # untangle stops after this many idle rounds at an eps it cannot lower
IDLE_GAIN = 0.1     # a round at such an eps is idle unless J_min rises by this share of itself


def untangle(E, Y, *, eps=None, deadline=None, progress=None, max_rounds=40, stall=5,
             inner=3, shrink=0.3, sphere=None, n_tets=None):
    """Garanzha, Kaporin, Kudryavtseva, Protais, Ray, Sokolov, "Foldover-free maps in 50 lines
    of code" (2021): minimize the energy with J replaced by chi(J, eps) = (J + sqrt(eps^2+J^2))/2
    (finite for inverted tets), boundary fixed, shrinking eps until every tet is positive.

    Their rule shrinks eps by sigma = relative energy decrease, floored at 0.1, i.e. eps *= ~0.95
    per round when, as on big meshes, the energy of the many good tets hides the decrease
    (on a maze: many rounds, and still a tet inverted). Here eps shrinks
    by `shrink` per round (0.3: 4-6 rounds; 0.1 stalled the line search at steps ~1e-3), never
    below EPS_FLOOR |J_min| nor EPS_MIN. A round is a few projected Newton steps at fixed eps.
    Where eps is held by those floors, a round that neither lowers the inverted count nor
    raises J_min by IDLE_GAIN of itself is idle; IDLE_ROUNDS of them end the untangling as
    stalled (the regularized minimum sits there: a tet with too little room converges to
    J ~ -0.7 eps and more steps only creep).

    sphere (a Sphere): its vertices slide on the sphere instead of staying fixed (E must treat
    them as free), and no boundary triangle positive on the sphere may turn. n_tets: the mesh's
    tet count for messages when E holds only part of it.

    Returns (Y, info) with info["untangled"], info["stalled"] (the inverted count did not fall
    below its best for `stall` rounds at a held eps, or idle rounds), info["eps"] to resume
    with.
    Raises TimeBudgetExceeded past `deadline` (time.perf_counter() value)."""
    J = det3(E.F(Y))
    inv0 = int((J <= 0).sum())
    if eps is None:
        eps = float(np.sqrt(1e-12 + 0.04 * min(J.min(), 0.0) ** 2)) or 1e-10
    E.eps = eps
    best, since_best, idle, newton, held = inv0, 0, 0, 0, False
    j_last = float(J.min())
    info = {"untangled": False, "stalled": False, "rounds": 0}
    for rnd in range(max_rounds):
        Y, newton = _untangle_round(E, Y, inner, sphere, deadline, newton, rnd, n_tets)
        J = det3(E.F(Y))
        ninv, j_min = int((J <= 0).sum()), float(J.min())
        info["rounds"] = rnd + 1
        if progress is not None:
            progress("repair", min(0.9, max((rnd + 1) / max_rounds,
                                            1.0 - np.log1p(ninv) / np.log1p(max(inv0, 1)))))
        if ninv == 0:
            info["untangled"] = True
            break
        # J_min < 0 here: rising by IDLE_GAIN of itself is j_min >= (1 - IDLE_GAIN) j_last
        idle = idle + 1 if held and ninv >= best and j_min < (1.0 - IDLE_GAIN) * j_last else 0
        # while eps still falls the untangling is on its way (the count may first rise)
        if ninv < best:
            best, since_best = ninv, 0
        elif held:
            since_best += 1
        if since_best >= stall or idle >= IDLE_ROUNDS:
            info["stalled"] = True
            break
        # never far below the worst inversion: with eps << |J_min| the regularized energy of
        # the still-inverted tets explodes and Newton stalls with many tets stuck inverted
        new = max(eps * shrink, EPS_FLOOR * max(-j_min, 0.0), EPS_MIN)
        held, eps, j_last = new > 0.99 * eps, new, j_min
        E.eps = eps
    E.eps = None
    info.update(newton_steps=newton, eps=float(eps), inverted=int((det3(E.F(Y)) <= 0).sum()))
    return Y, info


def _untangle_round(E, Y, inner, sphere, deadline, newton, rnd, n_tets):
    """A round of untangle: up to `inner` Newton steps at E's eps, leaving once nothing is
    inverted or a step gains less than 1e-3 of the energy. Returns Y and the steps so far."""
    e0 = E.energy(Y)            # eps changed: once per round, then the accepted step's
    for _ in range(inner):
        if deadline is not None and time.perf_counter() > deadline:
            E.eps = None
            raise TimeBudgetExceeded(
                f"{int((det3(E.F(Y)) <= 0).sum())} of {n_tets or len(E.tets)} tets still inverted "
                f"after {rnd} untangling rounds ({newton} Newton steps)")
        newton += 1
        step = _newton_step(E, Y, e0, sphere, 1e-10)
        if step is None:
            break
        Y, en = step
        done = det3(E.F(Y)).min() > 0 or e0 - en < 1e-3 * abs(e0)
        e0 = en
        if done:
            break
    return Y, newton


class Sphere:
    """Boundary vertices that slide on the sphere |y - c| = R while the interior is solved (the
    remedy for crushed surface maps on the fTetWild route: a thin limb mapped to a patch of 1e-9 of its area
    share leaves its tets no room with the boundary fixed). Newton works in each sliding
    vertex's tangent plane (2 DOFs, orthonormal basis); a step is renormalised onto the sphere
    (a retraction), so the vertices stay on it to rounding. `faces` (the boundary triangles)
    that are positively oriented seen from c must stay so: the ball's boundary keeps being a
    fold-free sphere map (faces=None: no such check, e.g. when E's cones already hold it)."""

    def __init__(self, slide, c, R, faces=None):
        self.slide = np.asarray(slide, bool)
        self.idx = np.flatnonzero(self.slide)
        self.c = np.asarray(c, np.float64)
        self.R = float(R)
        self.faces = None if faces is None else np.asarray(faces)

    def orientation(self, Y):
        return chord_orientation(Y, self.faces, self.c)

    def keeps_orientation(self, Y0, Y1):
        if self.faces is None:
            return True
        return not np.any((self.orientation(Y1) <= 0) & (self.orientation(Y0) > 0))

    def basis(self, Y):
        """Unit normals (s,3) and orthonormal tangent bases (s,3,2) at the sliding vertices."""
        nrm = Y[self.idx] - self.c
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        e = np.zeros_like(nrm)
        e[np.arange(len(nrm)), np.argmin(np.abs(nrm), axis=1)] = 1.0
        t1 = e - np.einsum("ij,ij->i", e, nrm)[:, None] * nrm
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        return nrm, np.stack([t1, np.cross(nrm, t1)], axis=2)

    def max_step(self, D, cap=0.15):
        """Largest step <= 1 along D that moves no sliding vertex by more than cap * R in its
        tangent plane: a trust region, since a long tangent step could carry a vertex across
        the sphere (cones untangling far past J = 0 turned the triangulation over). 0.15:
        small enough for that, large enough not to double the rounds."""
        m = float(np.linalg.norm(D[self.idx], axis=1).max()) if self.idx.size else 0.0
        return min(1.0, cap * self.R / m) if m > 0 else 1.0

    def move(self, Y, D, a):
        Z = Y + a * D
        p = Z[self.idx] - self.c
        Z[self.idx] = self.c + self.R * p / np.linalg.norm(p, axis=1, keepdims=True)
        return Z


def newton_direction(E, Y, sphere=None):
    """Projected Newton direction (n,3) on E's free DOFs and its slope g.d. With a Sphere, the
    sliding vertices (free in E) are reduced to their tangent planes, y = x + T u: the reduced
    Hessian is P^T H P plus the retraction's curvature term max(0, -g.n/R) I_2 (the second-order
    part of the renormalisation), solved by sparse Cholesky (linalg.spd_solver)."""
    n = Y.shape[0]
    g, H12 = E.grad_hess(Y)
    A = E.assemble_free(H12)
    gf = g[E.fmask]
    if sphere is None:
        di = _solve(A, -gf)
        d = np.zeros(3 * n); d[E.fmask] = di
        return d.reshape(n, 3), dot(gf, di)
    from .linalg import spd_solver
    mov = E.fmask.reshape(n, 3)[:, 0]
    sl = sphere.slide & mov
    width = np.where(sl, 2, 3) * mov
    col0 = np.concatenate([[0], np.cumsum(width)])[:-1]
    m = int(width.sum())
    fv = np.flatnonzero(mov & ~sl)
    rows = [E.fidx[3 * fv[:, None] + np.arange(3)].ravel()]
    cols = [(col0[fv][:, None] + np.arange(3)).ravel()]
    vals = [np.ones(3 * fv.size)]
    nrm, Tb = sphere.basis(Y)
    pos = np.full(n, -1); pos[sphere.idx] = np.arange(sphere.idx.size)
    sv = np.flatnonzero(sl)
    Ts = Tb[pos[sv]]                                               # (s,3,2)
    rows.append(np.repeat(E.fidx[3 * sv[:, None] + np.arange(3)], 2, axis=1).ravel())
    cols.append(np.tile(col0[sv][:, None] + np.arange(2), (1, 3)).ravel())
    vals.append(Ts.reshape(-1))
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(E.nf, m))
    gr = P.T @ gf
    Ar = (P.T @ A @ P).tocsr()
    gv = g.reshape(n, 3)[sv]
    curv = np.maximum(0.0, -np.einsum("ij,ij->i", gv, nrm[pos[sv]]) / sphere.R)
    dg = np.zeros(m)
    dg[(col0[sv][:, None] + np.arange(2)).ravel()] = np.repeat(curv, 2)
    diag = Ar.diagonal()
    scale = diag.mean() if diag.size else 1.0
    for shift in (1e-9, 1e-6, 1e-3):
        try:       # a projected Hessian is PSD; rounding on a huge range of scales may not be
            dr = spd_solver(Ar + sp.diags(dg + shift * scale))(-gr)
            break
        except ValueError:
            continue
    else:
        dr = solve_spd(Ar + sp.diags(dg + 1e-3 * scale), -gr, rtol=1e-6)
    if not np.all(np.isfinite(dr)):
        dr = -gr / np.maximum(diag + dg, 1e-300)      # a diagonally scaled gradient step
    d = np.zeros(3 * n); d[E.fmask] = P @ dr
    return d.reshape(n, 3), dot(gr, dr)


def _newton_step(E, Y, e0, sphere, min_step):
    """One flip-free Newton step from Y (energy e0): the direction of newton_direction, Armijo
    backtracking from the largest step the sphere allows; a trial that inverts a tet has infinite
    energy, one that flips a boundary triangle on the sphere is skipped. (Y, energy) or None."""
    D, gd = newton_direction(E, Y, sphere)
    a = 1.0 if sphere is None else sphere.max_step(D)
    while a > min_step:
        Yn = Y + a * D if sphere is None else sphere.move(Y, D, a)
        if sphere is None or sphere.keeps_orientation(Y, Yn):
            en = E.energy(Yn)
            if en <= e0 + 1e-4 * a * gd:
                return Yn, en
        a *= 0.5
    return None


def polish(E, Y, sphere=None, *, iters=20, tol=1e-6, deadline=None, until=None):
    """Flip-free barrier Newton from a valid Y (every tet positive), boundary fixed or sliding:
    the step is cut to keep every tet positive (and, sliding, every boundary triangle's
    orientation on the sphere), then Armijo backtracking. Stops after `iters` steps, when the
    energy falls by less than `tol` of itself, or when until(Y) (optional) is true. Returns
    (Y, steps)."""
    E.eps = None
    e0 = E.energy(Y)
    steps = 0
    for _ in range(iters):
        if deadline is not None and time.perf_counter() > deadline:
            break
        step = _newton_step(E, Y, e0, sphere, 1e-12)
        if step is None:
            break
        Y, en = step
        steps += 1
        dec = (e0 - en) / max(abs(e0), 1e-300)
        e0 = en
        if dec < tol or (until is not None and until(Y)):
            break
    return Y, steps


def _predict(E, Y, predictor, bidx, targets):
    """A first step along predictor - Y as far as every tet stays positive (half of it short of
    the wall, so the barrier is not huge at the start). Returns Y and the valid step."""
    D = predictor - Y
    a = _max_valid_step(E, Y, D)
    if a > 0:
        a2 = a if a == 1.0 else 0.5 * a
        Y = Y + a2 * D
        if a2 == 1.0:
            Y[bidx] = targets
    return Y, float(a)


def _loaded_direction(E, Y, boundary, db, solver):
    """Newton direction on the free DOFs, with the boundary moved by db (None: fixed) and the
    free DOFs answering it. Returns D (n,3) and the slope g.d on the free DOFs."""
    n = Y.shape[0]
    g, H12 = E.grad_hess(Y)
    dfull = np.zeros(3 * n)
    rhs = -g
    if db is not None:
        dfull[np.repeat(boundary, 3)] = db.ravel()
        rhs = rhs - E.hess_vec(H12, dfull)
    di = _solve(E.assemble_free(H12), rhs[E.fmask], solver)
    dfull[E.fmask] = di
    return dfull.reshape(n, 3), dot(g[E.fmask], di)


def _armijo(E, Y, D, a, e0, gd):
    """Backtracking from step a until the energy falls enough: (Y, energy) or None."""
    while a > 1e-12:
        Yn = Y + a * D
        en = E.energy(Yn)
        if en <= e0 + 1e-4 * a * gd:
            return Yn, en
        a *= 0.5
    return None


def hyperelastic_map(X, tets, boundary, targets, *, Y0=None, predictor=None, max_iter=200,
                     relax_iter=30, tol=1e-6, solver="cg", progress=None, time_limit=None):
    """Flip-free interior map. X rest positions, boundary bool mask, targets (n_b,3) positions of
    np.flatnonzero(boundary). Y0 must be valid (all tets positive); defaults to X. `predictor`
    (n,3) e.g. the truss result: the first step goes along (predictor - Y0) as far as valid.
    Returns (Y, info)."""
    t0 = time.perf_counter()
    bidx = np.flatnonzero(boundary)
    Yt = X.copy(); Yt[bidx] = targets
    E = rest_energy(X, tets, boundary, Yt)
    Y = (X if Y0 is None else Y0).astype(np.float64).copy()
    if not np.all(signed_volumes(Y, tets) > 0):
        raise ValueError("hyperelastic_map needs a valid (all positive) starting configuration")
    info = {"iterations": 0, "predictor_step": None, "boundary_reached": False,
            "halvings": 0, "final_energy": None}
    if predictor is not None:
        Y, info["predictor_step"] = _predict(E, Y, predictor, bidx, targets)
    e_prev = E.energy(Y)
    relax_count = 0
    relax_next = False
    for it in range(max_iter):
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            break
        db = targets - Y[bidx]
        moving = bool(np.any(db != 0.0)) and not relax_next
        D, gd = _loaded_direction(E, Y, boundary, db if moving else None, solver)
        a = _max_valid_step(E, Y, D)
        if a == 0.0:
            break
        if moving:
            # the increment: as much boundary motion as keeps every tet positive (halving)
            if a < 1.0:
                info["halvings"] += 1
                a *= 0.5   # back off from the barrier wall, then relax before the next increment
                relax_next = True
            Ynew = Y + a * D
            if a == 1.0:
                Ynew[bidx] = targets
                info["boundary_reached"] = True
            Y = Ynew
            e_prev = E.energy(Y)
        else:
            step = _armijo(E, Y, D, a, e_prev, gd)
            if step is None:
                break
            Y, en = step
            dec = (e_prev - en) / max(abs(e_prev), 1e-300)
            e_prev = en
            if relax_next:
                relax_next = False
                continue
            relax_count += 1
            if dec < tol or relax_count >= relax_iter:
                info["iterations"] = it + 1
                break
        info["iterations"] = it + 1
        if progress is not None:
            progress("hyperelastic", min(0.99, (it + 1) / max_iter))
    info["boundary_reached"] = bool(np.all(Y[bidx] == targets))
    info["final_energy"] = float(e_prev)
    info["seconds"] = time.perf_counter() - t0
    return Y, info


def _rest_scale(X, tets, Y):
    vol_rest = signed_volumes(X, tets).sum()
    vol_target = signed_volumes(Y, tets).sum()     # = volume enclosed by the boundary of Y
    return (vol_target / vol_rest) ** (1.0 / 3.0) if vol_target > 0 else 1.0


def rest_energy(X, tets, boundary, Y, free=None):
    """Barrier energy with the rest shape scaled to the volume the boundary of Y encloses
    (so J ~ 1 is attainable), boundary vertices fixed. free (vertex mask, within ~boundary):
    only those move, and only the tets touching them are in the energy (a local solve)."""
    s = _rest_scale(X, tets, Y)
    if free is None:
        return BarrierEnergy(X * s, tets, ~boundary)
    sub = tets[free[tets].any(axis=1)]
    return BarrierEnergy(X * s, sub, free & ~boundary)


def _cone_rest(X, faces, R):
    """Rest edge matrices of the cones (centre, triangle) over boundary triangles: the
    triangle's shape in X, scaled so that all the triangles' area is the sphere's, at height R
    above the apex. (Scaling each to its current local area on the sphere instead conditions
    the crushed patches better but lets the unfolding run away elsewhere.)"""
    p = X[faces]
    nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    s = np.sqrt(4.0 * np.pi * R * R / (0.5 * np.linalg.norm(nrm, axis=1).sum()))
    apex = s * p.mean(axis=1) - R * nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.stack([s * p[:, i] - apex for i in range(3)], axis=2)


def _cones(faces, centre):
    return np.concatenate([np.full((len(faces), 1), centre), faces], axis=1)


def cone_energy(X, faces, n_vertices, R, movable):
    """Barrier energy of the cones (centre, triangle) over boundary triangles on the sphere of
    radius R (rest: _cone_rest): a cone is positive iff its triangle is positively oriented on
    the sphere, so untangling them unfolds a sphere map. The centre is vertex n_vertices
    (fixed)."""
    return BarrierEnergy(None, _cones(faces, n_vertices), np.concatenate([movable, [False]]),
                         Dm=_cone_rest(X, faces, R))


CONE_WEIGHT = 0.1


def sliding_energy(X, tets, boundary, Y, slide, R, faces, free=None, cone_weight=CONE_WEIGHT):
    """rest_energy's barrier with the boundary vertices `slide` free (a Sphere keeps them on
    it), plus the cones over the boundary triangles around them (weight cone_weight): their
    barrier keeps those triangles positively oriented on the sphere, so the ball's boundary
    stays a fold-free sphere map. Vertex n = len(X) is the centre: Y must be (n+1, 3). free as
    in rest_energy (None: every interior vertex)."""
    n = X.shape[0]
    s = _rest_scale(X, tets, Y[:n])
    mov = (~boundary if free is None else free & ~boundary) | slide
    sub = tets[mov[tets].any(axis=1)]
    f = faces[slide[faces].any(axis=1)]
    allt = np.concatenate([sub, _cones(f, n)])
    Dm = np.concatenate([_ds(X * s, sub), _cone_rest(X, f, R)])
    w = np.concatenate([np.ones(len(sub)), np.full(len(f), cone_weight)])
    return BarrierEnergy(None, allt, np.concatenate([mov, [False]]), Dm=Dm, weight=w)
