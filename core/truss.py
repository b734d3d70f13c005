"""Truss finite-element model of the interior (paper, Sec. 3 "inside mapping", truss FE).

Every tet edge is a bar with stiffness K_e = (AE/l) [[C, -C], [-C, C]], C = c c^T, c the unit
edge direction in the rest (input) configuration. The boundary displacements u_b (sphere minus
original position) are prescribed and there are no loads, so after eliminating the boundary
DOFs the interior solves K_ii u_i = -K_ib u_b.

A pure truss is only rank-deficient-safe if every interior node has bars spanning 3-D; a node
whose bars are (nearly) coplanar gives a (nearly) singular K_ii. We add eps * (AE/l) * I_3 per
bar end (an isotropic spring, i.e. eps times the graph Laplacian), eps = 1e-6 relative: it
makes K_ii positive definite whenever the interior connects to the boundary, and changes the
solution by O(eps) where the truss is well posed.
"""
import numpy as np
import scipy.sparse as sp

REGULARIZATION = 1e-6


def truss_stiffness(X, edges, AE=1.0, eps=REGULARIZATION):
    n = X.shape[0]
    d = X[edges[:, 1]] - X[edges[:, 0]]
    l = np.linalg.norm(d, axis=1)
    c = d / l[:, None]
    k = AE / l
    Ce = k[:, None, None] * (c[:, :, None] * c[:, None, :] + eps * np.eye(3))  # (e,3,3)
    # 2x2 block pattern [[C,-C],[-C,C]] over DOFs 3*i+a
    i, j = edges[:, 0], edges[:, 1]
    a = np.arange(3)
    def blk(r, s):
        R = (3 * r[:, None, None] + a[None, :, None]).repeat(3, axis=2)
        S = (3 * s[:, None, None] + a[None, None, :]).repeat(3, axis=1)
        return R.ravel(), S.ravel()
    rows, cols, vals = [], [], []
    for (r, s, sign) in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
        R, S = blk(r, s)
        rows.append(R); cols.append(S); vals.append((sign * Ce).ravel())
    K = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * n, 3 * n)).tocsr()
    return K


def solve_interior(K, x_b_disp, boundary, n, method="cg"):
    """Solve K_ii u_i = -K_ib u_b. `boundary` is a bool mask over vertices. Returns u (n,3)."""
    bd = np.repeat(boundary, 3)
    fi = np.flatnonzero(~bd); fb = np.flatnonzero(bd)
    u = np.zeros(3 * n)
    u[fb] = x_b_disp.ravel()
    if fi.size:
        Kii = K[fi][:, fi]
        rhs = -(K[fi][:, fb] @ u[fb])
        from .volume import solve_spd
        u[fi] = solve_spd(Kii.tocsr(), rhs, method=method, rtol=1e-10)
    return u.reshape(n, 3)


def truss_map(X, tets, boundary, targets, edges=None):
    """Interior positions from the truss model. `targets` (n_b,3) are the boundary positions in
    vertex order of np.flatnonzero(boundary)."""
    from .tetrahedra import edges_of
    if edges is None:
        edges = edges_of(tets)
    K = truss_stiffness(X, edges)
    ub = targets - X[boundary]
    u = solve_interior(K, ub, boundary, X.shape[0])
    Y = X + u
    Y[boundary] = targets  # exact, not X + (targets - X) rounded
    return Y
