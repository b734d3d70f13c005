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
    """Global stiffness (3n,3n) CSR of the bars `edges` (e,2), each edge once: per vertex row
    the summed diagonal block and one -C_e block per incident bar, as a block-sparse matrix
    (no duplicates to sum: a per-vertex sum and one sort of 2e + n block keys)."""
    n = X.shape[0]
    edges = np.asarray(edges, np.int64)
    d = X[edges[:, 1]] - X[edges[:, 0]]
    l = np.linalg.norm(d, axis=1)
    c = d / l[:, None]
    k = AE / l
    Ce = k[:, None, None] * (c[:, :, None] * c[:, None, :] + eps * np.eye(3))  # (e,3,3)
    i, j = edges[:, 0], edges[:, 1]
    ends = np.concatenate([i, j])
    diag = np.stack([np.bincount(ends, weights=np.concatenate([Ce[:, a, b]] * 2), minlength=n)
                     for a in range(3) for b in range(3)], axis=1).reshape(n, 3, 3)
    rows = np.concatenate([np.arange(n), i, j])
    cols = np.concatenate([np.arange(n), j, i])
    order = np.argsort(rows * n + cols, kind="stable")
    blocks = np.concatenate([diag, -Ce, -Ce])[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])
    K = sp.bsr_matrix((blocks, cols[order], indptr), shape=(3 * n, 3 * n))
    return K.tocsr()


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
