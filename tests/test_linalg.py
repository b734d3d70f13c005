"""core.linalg: the cholespy and SuperLU back ends agree, and the surface map works on either."""
import numpy as np
import scipy.sparse as sp
import pytest

import core
from core import linalg
from core.io import read_mesh
from core.linalg import unique_edges
from demo_scenes.domains import icosphere_with_faces


def _laplacian(n, T):
    e = unique_edges(T)
    W = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return sp.diags(np.asarray(W.sum(axis=1)).ravel() * 1.001) - W


@pytest.mark.parametrize("backend", ["superlu", "cholespy"])
def test_spd_solver_solves(backend):
    if backend == "cholespy" and linalg.CholeskySolverD is None:
        pytest.fail("cholespy is in requirements.txt but not installed")
    V, T = icosphere_with_faces(2000)
    L = _laplacian(len(V), T).tocsr()
    b = np.random.default_rng(0).normal(size=(len(V), 3))
    x = linalg.spd_solver(L, backend)(b)
    assert np.abs(L @ x - b).max() < 1e-9 * np.abs(b).max()
    x1 = linalg.spd_solver(L, backend)(b[:, 0])
    assert x1.shape == (len(V),) and np.allclose(x1, x[:, 0])


def test_element_assembly_matches_coo():
    V, T = icosphere_with_faces(500)
    n, m = len(V), len(T)
    H = np.random.default_rng(1).normal(size=(m, 6, 6))
    keep = np.ones(n, dtype=bool); keep[::7] = False
    dof = np.stack([2 * T, 2 * T + 1], axis=2).reshape(m, 6)
    ref = sp.coo_matrix((H.ravel(), (np.repeat(dof, 6, axis=1).ravel(), np.tile(dof, (1, 6)).ravel())),
                        shape=(2 * n, 2 * n)).tocsr()
    kd = np.flatnonzero(np.repeat(keep, 2))
    got = linalg.ElementAssembly(T, n, 2, keep=keep)(H)
    assert abs(got - ref[kd][:, kd]).max() < 1e-12


def test_element_assembly_from_the_edge_table_is_the_same_pattern():
    # newton_sphere's pattern from map_surface's edge table (mesh.edge_triangles) must be the one
    # the corner-pair sort gives, block for block, on a mesh with shuffled vertex numbers
    V, T = icosphere_with_faces(500)
    n = len(V)
    perm = np.random.default_rng(3).permutation(n)
    T = perm[T]
    edges, tri_edge, _ = core.mesh.edge_triangles(T)
    a, b = linalg.ElementAssembly(T, n, 2), linalg.ElementAssembly(T, n, 2, table=(edges, tri_edge))
    for k in ("perm", "indices", "indptr", "block_rows", "block_cols"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert np.array_equal(a.inv, b.inv)
    H = np.random.default_rng(4).normal(size=(len(T), 6, 6))
    assert abs(a(H) - b(H)).max() == 0
    # with eliminated vertices (solve_plane's fixed rectangle sides) as well
    keep = np.ones(n, dtype=bool); keep[::5] = False
    a = linalg.ElementAssembly(T, n, 2, keep=keep)
    b = linalg.ElementAssembly(T, n, 2, keep=keep, table=(edges, tri_edge))
    for k in ("perm", "indices", "indptr", "block_rows", "block_cols", "inv"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert abs(a(H) - b(H)).max() == 0 and a(H).shape == (2 * keep.sum(), 2 * keep.sum())


def test_element_assembly_chunks_sum_in_order():
    # summed chunk by chunk (more triangles than linalg.CHUNK), the blocks give the numbers of
    # one sequential sum per vertex pair: the maps do not depend on the chunk size
    V, T = icosphere_with_faces(500)
    n, m = len(V), len(T)
    asm = linalg.ElementAssembly(T, n, 2)
    blocks = np.random.default_rng(5).normal(size=(9 * m, 4))
    ref = np.zeros((asm.nblocks, 4))
    for i, k in enumerate(asm.inv):
        ref[k] += blocks[i]
    old = linalg.CHUNK
    try:
        linalg.CHUNK = 7
        assert np.array_equal(asm.sum_blocks(blocks), ref)
    finally:
        linalg.CHUNK = old


def test_element_assembly_refills_in_place():
    # newton_sphere refills one matrix per step (from_blocks(out=...)): the refilled matrix must
    # equal a freshly assembled one, with nothing left over from the previous values
    V, T = icosphere_with_faces(500)
    n, m = len(V), len(T)
    rng = np.random.default_rng(2)
    asm = linalg.ElementAssembly(T, n, 2)
    first = asm.from_blocks(rng.normal(size=(9 * m, 4)))
    blocks, extra = rng.normal(size=(9 * m, 4)), rng.normal(size=(asm.nblocks, 4))
    fresh = asm.from_blocks(blocks, extra)
    again = asm.from_blocks(blocks, extra, out=first)
    assert again is first and abs(again - fresh).max() == 0


def test_surface_map_without_cholespy(monkeypatch):
    # the extension bundles cholespy, but the core must work on scipy alone
    monkeypatch.setattr(linalg, "BACKEND", "superlu")
    V, T = read_mesh("tests/data/meshes/good/hand.off")
    m = core.map_surface(V, T)
    r = m.report
    assert r["flipped"] == 0 and r["degenerate"] == 0 and abs(r["coverage"] - 1) < 1e-9
    assert r["area_distortion_p95"] <= r["paper_map"]["area_distortion_p95"]


def test_pcg_matches_a_direct_solve():
    # a mesh-Laplacian-like SPD system, preconditioned by its diagonal: pcg reaches the tolerance
    n = 200
    A = sp.diags([-np.ones(n - 1), 2.05 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tocsr()
    b = np.random.default_rng(1).normal(size=n)
    x = linalg.pcg(A, b, lambda r: r / 2.05, rtol=1e-10, maxiter=1000)
    assert np.linalg.norm(A @ x - b) <= 1e-9 * np.linalg.norm(b)
    # and a truncated run is still a descent direction for 0.5 x'Ax - b'x
    x5 = linalg.pcg(A, b, lambda r: r / 2.05, rtol=1e-10, maxiter=5)
    assert 0.5 * x5 @ (A @ x5) - b @ x5 < 0


def test_row_norm_and_cross_match_numpy_bit_for_bit():
    # the fast row norms and cross products replace numpy's in the mesh checks, rest shapes and
    # areas on the claim that the maps stay bit-identical: the numbers must be numpy's exactly
    rng = np.random.default_rng(3)
    for scale in (1e-150, 1e-6, 1.0, 1e6, 1e150):
        for d in (2, 3):
            u = rng.normal(size=(2000, d)) * scale
            assert np.array_equal(linalg.row_norm(u), np.linalg.norm(u, axis=1))
        a, b = rng.normal(size=(2, 2000, 3)) * scale
        assert np.array_equal(linalg.cross(a, b), np.cross(a, b))
