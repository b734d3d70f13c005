"""Sparse linear algebra shared by the membrane solvers (paper Sec. 2.2: the FE systems).

`spd_solver` factorises a symmetric positive definite matrix once and returns a solve function.
It uses cholespy (sparse Cholesky, several times faster per solve than SuperLU on mesh
Laplacians) when it is installed and falls back to scipy's SuperLU otherwise.
`pcg` is plain preconditioned CG; `cross` a row-wise cross product; `unique_edges` the edges
of a triangle array. `ElementAssembly` sums per-element matrices into a CSR matrix whose pattern
is computed once, so each Newton step costs one sparse product instead of a COO -> CSR
conversion and index sort.
"""
import functools

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # optional: bundled with the extension, but the core must run on plain scipy
    from cholespy import CholeskySolverD, MatrixType
except ImportError:  # pragma: no cover - exercised where cholespy is missing
    CholeskySolverD = None

BACKEND = "cholespy" if CholeskySolverD is not None else "superlu"

# triangles per chunk where per-triangle matrices are built and summed chunk by chunk: a few MB
# of temporaries instead of whole-mesh (m, 6, 6) arrays
CHUNK = 1 << 15

try:  # optional: without it BLAS runs on its own threads (dot below still sums in one order)
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - exercised where threadpoolctl is missing
    threadpool_limits = None


def one_blas_thread(fn):
    """Decorator: run fn with BLAS on one thread. Its kernels split sums and products between
    threads in an order that depends on their count, and a map must not depend on it."""
    @functools.wraps(fn)
    def pinned(*args, **kwargs):
        if threadpool_limits is None:
            return fn(*args, **kwargs)
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return pinned


def spd_solver(A, backend=None):
    """Factorise the SPD sparse matrix A; return solve(b) for b of shape (k,) or (k, r)."""
    backend = backend or BACKEND
    A = sp.coo_matrix(A)
    if backend == "cholespy":
        f = CholeskySolverD(A.shape[0], A.row.astype(np.int32), A.col.astype(np.int32),
                            A.data.astype(np.float64), MatrixType.COO)

        def solve(b):
            b = np.ascontiguousarray(b, dtype=np.float64)
            x = np.empty_like(b)
            f.solve(b, x)
            return x
        return solve
    # COLAMD: MMD_AT_PLUS_A orders mesh Laplacians far worse
    return spla.splu(A.tocsc(), permc_spec="COLAMD").solve


def unique_rows(a, **kw):
    """np.unique(a, axis=0) for small non-negative int rows, via one int64 key (much faster)."""
    a = np.asarray(a, dtype=np.int64)
    base = int(a.max()) + 1 if a.size else 1
    key = np.zeros(len(a), dtype=np.int64)
    for j in range(a.shape[1]):
        key = key * base + a[:, j]
    out = np.unique(key, return_index=True, **kw)
    rows = a[out[1]]
    return (rows,) + tuple(out[2:]) if len(out) > 2 else rows


def unique_edges(T):
    """Sorted undirected edges (e, 2) of a triangle array."""
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    return unique_rows(np.sort(e, axis=1))


def cross(a, b):
    """Cross product over the last axis of (..., 3) arrays: six products, without np.cross's axis
    handling (which costs more than the products). Fixed summation order, so the same inputs
    give bit-identical results everywhere (core.overlay's predicates rely on that)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a[..., 1] * b[..., 2], a[..., 2] * b[..., 1], out=out[..., 0])
    np.subtract(a[..., 2] * b[..., 0], a[..., 0] * b[..., 2], out=out[..., 1])
    np.subtract(a[..., 0] * b[..., 1], a[..., 1] * b[..., 0], out=out[..., 2])
    return out


def corners(X, T):
    """X at the corners of the triangles T as one (3, m, ...) array: one take on T's transpose
    (far cheaper than three fancy indexings X[T[:, i]])."""
    return X.take(np.ascontiguousarray(T.T), axis=0)


def triangle_areas(V, T):
    """Areas (m,) of the triangles T of the 3-D points V: |e1 x e2| / 2, the same numbers as
    np.linalg.norm(np.cross(e1, e2), axis=1) / 2 (cross and row_norm sum in numpy's order), in
    about a third of the time."""
    p0, p1, p2 = corners(V, T)
    return 0.5 * row_norm(cross(p1 - p0, p2 - p0))


def row_norm(u):
    """Euclidean norm of each row of an (m, 2) or (m, 3) array: the same numbers as
    np.linalg.norm(u, axis=1) (the squares summed left to right), in a third of its time."""
    s = u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1]
    if u.shape[1] == 3:
        s += u[:, 2] * u[:, 2]
    return np.sqrt(s)


def dot(a, b):
    """Inner product of two 1-D arrays in one fixed summation order: BLAS's ddot sums in an order
    that depends on its kernel and its thread count, and the maps must not."""
    return float(np.einsum("i,i->", a, b))


def norm(a):
    """Euclidean norm of a 1-D array, summed in dot's fixed order."""
    return float(np.sqrt(dot(a, a)))


def pcg(A, b, M, rtol, maxiter, miniter=0, info=None):
    """Preconditioned conjugate gradients from x = 0 (scipy's cg, without its LinearOperator
    dispatch, a large share of an iteration on small meshes). Stops when |r| < rtol |b| (but not before miniter iterations) or after
    maxiter iterations; returns x. `info` (a dict) receives the iterations and |r| / |b|."""
    x = np.zeros_like(b)
    nb = np.sqrt(dot(b, b))
    tol = rtol * nb
    r = b.copy()
    p = rho_prev = None
    for it in range(maxiter):
        nr = np.sqrt(dot(r, r))
        if (it >= miniter and nr < tol) or nr <= 1e-14 * nb:   # the latter: solved exactly (tiny systems)
            break
        z = M(r)
        rho = dot(r, z)
        p = z if p is None else z + (rho / rho_prev) * p
        q = A @ p
        alpha = rho / dot(p, q)
        x += alpha * p
        r -= alpha * q
        rho_prev = rho
    else:
        it = maxiter
    if info is not None:
        info.update(iterations=it, residual=float(np.sqrt(dot(r, r)) / max(nb, 1e-300)))
    return x


def _pattern_from_edges(T, n, edges, tri_edge):
    """(sorted keys row * n + col of the vertex pairs, the pair of each triangle corner pair
    9 t + 3 a + c) of a mesh whose every vertex is in T: np.unique of the 9 m corner pair keys
    from the n + 2 e keys of the diagonal and the edges (edges sorted, tri_edge[t, a] the edge
    T[t, a] -> T[t, a + 1])."""
    e = len(edges)
    keys = np.r_[np.arange(n, dtype=np.int64) * (n + 1), edges[:, 0] * n + edges[:, 1],
                 edges[:, 1] * n + edges[:, 0]]
    o = np.argsort(keys)
    rank = np.empty(keys.size, dtype=np.int64); rank[o] = np.arange(keys.size)
    inv = np.empty((len(T), 3, 3), dtype=np.int64)
    for a in range(3):
        b = (a + 1) % 3
        inv[:, a, a] = rank[T[:, a]]
        fwd = T[:, a] < T[:, b]          # the edge's sorted direction is a -> b
        eid = tri_edge[:, a]
        inv[:, a, b] = rank[np.where(fwd, n + eid, n + e + eid)]
        inv[:, b, a] = rank[np.where(fwd, n + e + eid, n + eid)]
    return keys[o], inv.ravel()


class ElementAssembly:
    """Sum of per-triangle (m, 3b, 3b) matrices, rows/columns ordered (corner, component), into a
    CSR matrix of (b, b) vertex blocks; vertices with keep False are eliminated. The pattern
    is built once at the vertex level (9 blocks per triangle, not 9 b^2 entries). Triangle
    blocks are summed in their own order (9 t + 3 a + c) in chunks, so callers can assemble
    chunk by chunk without whole-mesh temporaries, to the same numbers."""

    def __init__(self, T, n, b, keep=None, table=None):
        """`table`: (edges, tri_edge) of T (mesh.edge_table's), if known: the vertex pairs are
        then the diagonal and the edges both ways (less those of eliminated vertices), and each
        triangle's nine blocks are found from its edge ids, without sorting its 9 m corner pairs
        (the same pattern)."""
        uk, inv, n = _pattern(T, n, keep, table)
        bcol = uk % n
        brow_ptr = np.searchsorted(uk // n, np.arange(n + 1))
        # scalar CSR (its matvec is faster than scipy's BSR): block k = (i, j) holds
        # entry (r, c) at row b i + r, column b j + c, stored at row_start + b (k - brow_ptr[i]) + c
        nb = np.diff(brow_ptr)
        brow = np.repeat(np.arange(n), nb)
        r_, c_ = np.meshgrid(np.arange(b), np.arange(b), indexing="ij")
        start = (b * b * brow_ptr[brow])[:, None] + (b * nb[brow])[:, None] * r_.ravel()[None, :]
        self.perm = (start + b * (np.arange(uk.size) - brow_ptr[brow])[:, None] + c_.ravel()[None, :]).ravel()
        self.perm = self.perm.astype(np.int32)   # int32 indices: half the memory of the pattern
        self.indices = np.empty(uk.size * b * b, dtype=np.int32)
        self.indices[self.perm] = (b * bcol[:, None] + c_.ravel()[None, :]).ravel()
        self.indptr = np.concatenate([[0], np.cumsum(np.repeat(b * nb, b))]).astype(np.int32)
        self.n, self.b, self.nblocks = n, b, uk.size
        # vertex pair of each block
        self.block_rows, self.block_cols = (uk // n).astype(np.int32), bcol.astype(np.int32)
        # the vertex pair of each triangle block (9 t + 3 a + c), -1 where eliminated
        self.inv = inv.astype(np.int32)
        self.dropped = bool((inv < 0).any())

    def __call__(self, H, out=None):
        b = self.b
        return self.from_blocks(H.reshape(-1, 3, b, 3, b).transpose(0, 1, 3, 2, 4).reshape(-1, b * b), out=out)

    def add_blocks(self, acc, blocks, first=0):
        """acc (nblocks, c) or (nblocks,) += the triangle blocks `first`, first + 1, ... given as
        rows of `blocks` (k, c) or (k,), added one after another in that order."""
        idx = self.inv[first:first + blocks.shape[0]]
        if self.dropped:
            keep = idx >= 0
            idx, blocks = idx[keep], blocks[keep]
        if acc.ndim == 1:
            np.add.at(acc, idx, blocks)
        else:
            c = acc.shape[1]
            np.add.at(acc.reshape(-1), (idx[:, None] * c + np.arange(c)).ravel(), blocks.ravel())
        return acc

    def sum_blocks(self, blocks):
        """(nblocks, ...) the sums of all triangle blocks (9m, c) or (9m,) per vertex pair."""
        acc = np.zeros((self.nblocks,) + blocks.shape[1:])
        for s in range(0, blocks.shape[0], 9 * CHUNK):
            self.add_blocks(acc, blocks[s:s + 9 * CHUNK], s)
        return acc

    def matrix(self, summed, out=None):
        """The CSR matrix of the per-pair sums `summed` (nblocks, b*b); `out`, a matrix this
        method returned before, is refilled in place (the CSR constructor's format checks cost
        a third of the assembly at 99k triangles)."""
        b = self.b
        if out is not None:
            out.data[self.perm] = summed.ravel()
            return out
        data = np.empty(self.nblocks * b * b)
        data[self.perm] = summed.ravel()
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n * b, self.n * b))

    def from_blocks(self, blocks, extra=None, out=None):
        """The same from per-triangle blocks laid out (triangle, row corner, column corner) x
        (r, c) as a (9m, b*b) array, plus `extra` (nblocks, b*b) added per vertex pair; `out`
        as in `matrix`."""
        summed = self.sum_blocks(blocks)
        if extra is not None:
            summed += extra
        return self.matrix(summed, out=out)


def _pattern(T, n, keep, table):
    """(sorted block keys row * n' + col, the block of each triangle corner pair 9 t + 3 a + c
    or -1 where a vertex is eliminated, n' the kept vertices) of ElementAssembly."""
    pos = np.arange(n)
    if keep is not None:
        pos = np.full(n, -1)
        pos[np.flatnonzero(keep)] = np.arange(int(np.count_nonzero(keep)))
    nk = n if keep is None else int(np.count_nonzero(keep))
    if table is not None:
        uk, inv = _pattern_from_edges(T, n, *table)
        if keep is None:
            return uk, inv, n
        r, c = pos[uk // n], pos[uk % n]
        kept = (r >= 0) & (c >= 0)
        # pos is increasing on the kept vertices, so the kept keys stay sorted
        rank = np.where(kept, np.cumsum(kept) - 1, -1)
        return r[kept].astype(np.int64) * nk + c[kept], rank[inv], nk
    r = np.repeat(pos[T], 3, axis=1).ravel()     # block (a, c) of triangle t at 9 t + 3 a + c
    c = np.tile(pos[T], (1, 3)).ravel()
    ok = (r >= 0) & (c >= 0)
    uk, inv_ok = np.unique(r[ok].astype(np.int64) * nk + c[ok], return_inverse=True)
    inv = np.full(r.size, -1, dtype=np.int64)
    inv[ok] = inv_ok
    return uk, inv, nk
