"""The barrier energy's linear algebra (core/volume.py): the closed-form 3x3 eigensolver on hard
cases, the rotation SVD built on it, and the per-tet Hessian's PSD projection."""
import numpy as np
import pytest

from core import volume
from core.volume import eigh3, rotation_svd, det3


def _rotations(rng, n):
    Q, R = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    return Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]


def _with_eigenvalues(rng, lam):
    lam = np.asarray(lam, np.float64)
    Q = _rotations(rng, len(lam))
    A = Q @ (lam[:, :, None] * Q.transpose(0, 2, 1))
    return 0.5 * (A + A.transpose(0, 2, 1))


def _hard_matrices():
    """Random symmetric and Gram matrices, exactly and nearly repeated eigenvalues, rank 1 and
    2, zero, identity multiples, and scales from 1e-30 to 1e300."""
    rng = np.random.default_rng(7)
    S = rng.standard_normal((2000, 3, 3))
    spectra = [[1, 1, 2], [1, 2, 2], [1, 1 + 1e-9, 2], [1, 1 + 1e-12, 1 + 2e-12], [0, 0, 1],
               [0, 1, 1], [-1, 1, 1], [1, 1 + 1e-15, 1 + 1e-15], [1e-8, 1, 1e8], [-3, 0, 3],
               [1e-30, 2e-30, 3e-30], [1e300, 1, -1e300], [5, 5, 5], [0, 0, 0]]
    mats = [S + S.transpose(0, 2, 1), S.transpose(0, 2, 1) @ S]
    mats += [_with_eigenvalues(rng, np.tile(lam, (200, 1))) for lam in spectra]
    mats.append(np.diag([3.0, 1.0, 2.0])[None].repeat(4, 0))        # already diagonal
    mats.append(np.broadcast_to(np.eye(3), (4, 3, 3)).copy())
    flat = rng.standard_normal((500, 3, 3))
    flat[:, :, 2] = flat[:, :, 0] + 1e-9 * flat[:, :, 2]            # a near-flat tet's F
    mats.append(flat.transpose(0, 2, 1) @ flat)
    return np.concatenate(mats)


def test_eigh3_matches_lapack_on_hard_cases():
    """Orthonormal eigenvectors, residual |A Q - Q diag w| and eigenvalue error at rounding
    level relative to |A|, ascending order, on every hard case."""
    A = _hard_matrices()
    w, Q = eigh3(A)
    scale = np.maximum(np.abs(A).max(axis=(1, 2)), 1e-300)
    assert np.abs(Q.transpose(0, 2, 1) @ Q - np.eye(3)).max() < 1e-13
    res = np.abs(A @ Q - Q * w[:, None, :]).max(axis=(1, 2)) / scale
    assert res.max() < 1e-13
    ref = np.linalg.eigvalsh(A)
    assert (np.abs(w - ref).max(axis=1) / scale).max() < 1e-13
    assert np.all(np.diff(w, axis=1) >= -1e-14 * scale[:, None])


def test_eigh3_hands_unreliable_matrices_to_lapack(monkeypatch):
    """A matrix the closed form cannot resolve (entries near the bottom of floating range)
    goes to LAPACK and comes back right; the well-resolved ones never do."""
    calls = []
    lapack = np.linalg.eigh
    monkeypatch.setattr(np.linalg, "eigh", lambda M: calls.append(len(M)) or lapack(M))
    eigh3(_hard_matrices())
    assert calls == []
    A = np.array([[[2e-310, 1e-310, 0.0], [1e-310, 3e-310, 0.0], [0.0, 0.0, 1e-310]],
                  [[2.0, 1.0, 0.0], [1.0, 3.0, 0.0], [0.0, 0.0, 1.0]]])
    w, Q = eigh3(A)
    assert calls == [1]
    assert np.allclose(w[0] / 1e-310, np.linalg.eigvalsh(A[1]), rtol=1e-6)
    assert np.abs(Q.transpose(0, 2, 1) @ Q - np.eye(3)).max() < 1e-13


def test_eigh3_non_finite_gives_nan_not_an_error():
    A = np.stack([np.full((3, 3), np.nan), np.eye(3)])
    w, Q = eigh3(A)
    assert np.isnan(w[0]).all() and np.array_equal(w[1], [1.0, 1.0, 1.0])


def test_rotation_svd_on_hard_deformations():
    """F = U diag(s) V^T with U, V rotations for identity, rotations, repeated singular values,
    near-flat (one or two directions crushed) and inverted F; |s| are the singular values."""
    rng = np.random.default_rng(11)
    R = _rotations(rng, 600)
    F = np.eye(3) + 0.5 * rng.standard_normal((600, 3, 3))
    F[:50] = np.eye(3)
    F[50:100] = R[50:100]
    F[100:150] = R[100:150] @ np.diag([2.0, 2.0, 0.5])
    F[150:200] = R[150:200] @ np.diag([1.0, 1.0 + 1e-10, 1.0 - 1e-10]) @ R[:50]
    F[200:250] = np.diag([1.0, 1.0, 1e-7]) @ F[200:250]
    F[250:300] = np.diag([1.0, 1e-8, 1e-9]) @ F[250:300]
    F[300:350] = np.diag([1.0, 1.0, -1.0]) @ F[300:350]
    F[350:400] = -R[350:400]                                    # inverted, det = -1
    U, s, Vt = rotation_svd(F)
    scale = np.abs(F).max(axis=(1, 2))
    assert (np.abs(U @ (s[:, :, None] * Vt) - F).max(axis=(1, 2)) / scale).max() < 1e-12
    assert np.abs(U.transpose(0, 2, 1) @ U - np.eye(3)).max() < 1e-12
    assert np.abs(Vt @ Vt.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12
    assert det3(U).min() > 0 and det3(Vt).min() > 0
    assert np.abs(np.abs(s) - np.linalg.svd(F, compute_uv=False)).max() < 1e-12
    assert np.all(s[:, 0] >= s[:, 1] - 1e-12) and np.all(s[:, 1] >= np.abs(s[:, 2]) - 1e-12)
    assert np.all(np.sign(s[:, 2]) == np.sign(det3(F)))


@pytest.mark.parametrize("eps", [None, 1e-2])
def test_projected_hessians_are_psd_and_exact_where_convex(eps):
    """Over many random, near-flat and (with eps) inverted tets: every projected 12x12 Hessian
    is PSD to rounding; where the unprojected one is already PSD, projection leaves it as is;
    and every unprojected Hessian has the per-tet energy's translation null space."""
    rng = np.random.default_rng(5)
    n = 400
    X = rng.standard_normal((4 * n, 3))
    tets = np.arange(4 * n).reshape(n, 4)
    vol = np.einsum("ij,ij->i", X[tets[:, 1]] - X[tets[:, 0]],
                    np.cross(X[tets[:, 2]] - X[tets[:, 0]], X[tets[:, 3]] - X[tets[:, 0]]))
    neg = vol < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    E = volume.BarrierEnergy(X, tets, np.ones(4 * n, bool))
    E.eps = eps
    Y = X + 0.4 * rng.standard_normal(X.shape)
    Y[: 4 * 50] = X[: 4 * 50]                                     # some at rest (F = I)
    Y[4 * 50: 4 * 100: 4] = Y[4 * 50 + 1: 4 * 100: 4] * (1 + 1e-9)   # near-flat
    if eps is None:
        keep = det3(E.F(Y)) > 0
        E = volume.BarrierEnergy(X, tets[keep], np.ones(4 * n, bool))
    _, Hp = E.grad_hess(Y, project=True)
    _, H = E.grad_hess(Y, project=False)
    scale = np.abs(H).max(axis=(1, 2))
    assert (np.linalg.eigvalsh(Hp).min(axis=1) / scale).min() > -1e-10
    convex = np.linalg.eigvalsh(H)[:, 3] > 1e-8 * scale          # past the 3 translations
    assert convex.sum() > 20
    assert (np.abs(Hp - H)[convex].max(axis=(1, 2)) / scale[convex]).max() < 1e-10
    shift = np.tile(np.eye(3), (4, 1))                              # (12,3) rigid translations
    assert (np.abs(H @ shift).max(axis=(1, 2)) / scale).max() < 1e-10


def test_assembly_sums_the_free_entries_of_every_tet():
    """assemble_free equals the dense sum of the per-tet 12x12 Hessians over the free DOFs
    (boundary vertices fixed, some tets with no free vertex), in canonical CSR form."""
    from core.tetrahedra import grid_tets
    X, tets = grid_tets(3, 3, 2)
    rng = np.random.default_rng(2)
    free = rng.random(len(X)) < 0.6
    free[tets[0]] = False                                       # a tet with nothing free
    E = volume.BarrierEnergy(X, tets, free)
    H12 = rng.standard_normal((len(tets), 12, 12))
    A = E.assemble_free(H12)
    dense = np.zeros((3 * len(X), 3 * len(X)))
    for t in range(len(tets)):
        d = E.dof[t]
        dense[np.ix_(d, d)] += H12[t]
    f = np.repeat(free, 3)
    assert A.has_canonical_format and A.shape == (3 * free.sum(),) * 2
    assert np.abs(A.toarray() - dense[np.ix_(f, f)]).max() < 1e-12
    hv = E.hess_vec(H12, np.arange(3.0 * len(X)))
    assert np.abs(hv - dense @ np.arange(3.0 * len(X))).max() < 1e-9


def test_hessians_are_the_same_through_lapack(monkeypatch):
    """With every closed-form eigensystem sent to LAPACK (residual bound below zero), in the
    SVD and in the scaling block, the gradients and projected Hessians agree to rounding: the
    fallback paths give the same numbers as the closed form."""
    rng = np.random.default_rng(9)
    X = rng.standard_normal((40, 3))
    tets = rng.permutation(40)[:36].reshape(9, 4)
    neg = np.einsum("ij,ij->i", X[tets[:, 1]] - X[tets[:, 0]],
                    np.cross(X[tets[:, 2]] - X[tets[:, 0]], X[tets[:, 3]] - X[tets[:, 0]])) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    E = volume.BarrierEnergy(X, tets, np.ones(40, bool))
    E.eps = 1e-2
    Y = X + 0.5 * rng.standard_normal(X.shape)
    g, H = E.grad_hess(Y)
    calls = []
    eigh, svd = np.linalg.eigh, np.linalg.svd
    monkeypatch.setattr(np.linalg, "eigh", lambda A: calls.append("eigh") or eigh(A))
    monkeypatch.setattr(np.linalg, "svd", lambda A: calls.append("svd") or svd(A))
    monkeypatch.setattr(volume, "EIGH3_RESIDUAL", -1.0)
    g2, H2 = E.grad_hess(Y)
    assert "eigh" in calls and "svd" in calls
    assert np.abs(g2 - g).max() <= 1e-12 * np.abs(g).max()
    assert np.abs(H2 - H).max() < 1e-10 * np.abs(H).max()


def test_newton_solve_does_not_depend_on_blas_threads():
    """The CG solve of a Newton system with ~15k unknowns gives the same bits with BLAS on one
    thread and on two (OpenBLAS threads its dot products above ~10k entries)."""
    from threadpoolctl import threadpool_limits
    from core.tetrahedra import grid_tets
    X, tets = grid_tets(16, 16, 16)
    rng = np.random.default_rng(4)
    free = np.ones(len(X), bool)
    free[[0, len(X) - 1]] = False
    E = volume.BarrierEnergy(X, tets, free)
    g, H = E.grad_hess(X + 0.01 * rng.standard_normal(X.shape))
    A = E.assemble_free(H)
    assert A.shape[0] > 10_000
    out = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            out.append(volume._solve(A, -g[E.fmask]))
    assert np.array_equal(out[0], out[1])
