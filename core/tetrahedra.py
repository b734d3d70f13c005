"""Tetrahedral mesh of the solid (paper, Sec. 3 "inside mapping", first step).

Wraps fTetWild (pytetwild) and provides the tet-mesh topology the inside mapping needs:
positive orientation, boundary faces (the "sharing test": a face in exactly one tet), the edge
list, signed volumes, and a clean-up that splits interior edges joining two boundary vertices so
that every tet keeps at least one free vertex (a tet whose four corners all lie on the boundary
is fixed by the boundary condition and could be inverted with nothing left to repair it).
"""
import numpy as np

_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for positive tets


class TetrahedralizationUnavailable(ImportError):
    """pytetwild (fTetWild) is not installed: interior features need it."""


def have_pytetwild():
    try:
        import pytetwild  # noqa: F401
        return True
    except ImportError:
        return False


def signed_volumes(X, tets):
    a = X[tets[:, 0]]
    return np.einsum("ij,ij->i", X[tets[:, 1]] - a,
                     np.cross(X[tets[:, 2]] - a, X[tets[:, 3]] - a)) / 6.0


def orient_positive(X, tets):
    """fTetWild emits negatively oriented tets; fix per tet (not by assumption) by swapping 2,3."""
    tets = np.ascontiguousarray(tets, dtype=np.int64).copy()
    neg = signed_volumes(X, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def tetrahedralize(V, T, *, edge_length=0.05, stop_energy=10.0, num_threads=0, epsilon=1e-3,
                   optimize=True):
    try:
        import pytetwild
    except ImportError as e:  # pragma: no cover - depends on the platform
        raise TetrahedralizationUnavailable(
            "interior features (map_domain, paths) need pytetwild (fTetWild), which is not "
            "installed on this platform; the surface map still works") from e
    X, tets = pytetwild.tetrahedralize(np.asarray(V, np.float64), np.asarray(T, np.int32),
                                       edge_length_fac=float(edge_length),
                                       stop_energy=float(stop_energy),
                                       num_threads=int(num_threads), epsilon=float(epsilon),
                                       optimize=bool(optimize), quiet=True)
    X = np.asarray(X, np.float64)
    tets = np.asarray(tets, np.int64)
    if tets.size == 0:
        raise RuntimeError("fTetWild produced no tetrahedra for this surface")
    return clean(X, tets)


def clean(X, tets):
    """Positive orientation, drop degenerate tets and unused vertices, keep the largest
    face-connected component (filtering can leave specks that the boundary map cannot place)."""
    tets = orient_positive(X, tets)
    scale = float(np.ptp(X, axis=0).max())
    vol = signed_volumes(X, tets)
    tets = tets[vol > 1e-15 * scale ** 3]
    tets = largest_component(tets)
    used = np.unique(tets)
    remap = np.full(X.shape[0], -1, np.int64)
    remap[used] = np.arange(used.size)
    return X[used], remap[tets]


def face_table(tets):
    """All 4t faces (outward order), unique id per face, and how many tets share it."""
    F = tets[:, _FACES].reshape(-1, 3)
    key = np.sort(F, axis=1)
    _, fid, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    fid = fid.ravel()
    return F, fid, cnt


def boundary_faces(tets):
    """Faces in exactly one tet, oriented outward."""
    F, fid, cnt = face_table(tets)
    return F[cnt[fid] == 1]


def largest_component(tets):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    t = tets.shape[0]
    F, fid, cnt = face_table(tets)
    owner = np.repeat(np.arange(t), 4)
    o = np.argsort(fid, kind="stable")
    fs, ts = fid[o], owner[o]
    same = fs[1:] == fs[:-1]
    A = sp.coo_matrix((np.ones(int(same.sum())), (ts[:-1][same], ts[1:][same])), shape=(t, t))
    n, lab = connected_components(A, directed=False)
    if n == 1:
        return tets
    keep = lab == np.argmax(np.bincount(lab))
    return tets[keep]


def edges_of(tets):
    E = np.concatenate([tets[:, [0, 1]], tets[:, [0, 2]], tets[:, [0, 3]],
                        tets[:, [1, 2]], tets[:, [1, 3]], tets[:, [2, 3]]])
    E = np.sort(E, axis=1)
    return np.unique(E, axis=0)


def split_boundary_spanning_edges(X, tets, is_boundary_vertex, boundary_edges, max_rounds=12):
    """Split interior edges whose two ends are boundary vertices at their midpoints.

    Why: such an edge's length on the ball is fixed by the boundary condition; a tet whose
    corners are all boundary vertices cannot be repaired by any interior solve. After the split
    every tet (except isolated boundary-only tets) has a free vertex. Rounds split an
    independent set (at most one split edge per tet), so each round is a vectorized 1->2 split.
    Returns X, tets, is_boundary_vertex (new vertices are interior), number of splits.
    """
    rng = np.random.default_rng(0)
    nsplit = 0
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    for _ in range(max_rounds):
        n = X.shape[0]
        a = tets[:, pairs[:, 0]]
        b = tets[:, pairs[:, 1]]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * n + hi                                  # (t, 6)
        bnd_key = boundary_edges[:, 0] * n + boundary_edges[:, 1]
        marked = is_boundary_vertex[lo] & is_boundary_vertex[hi] & ~np.isin(key, bnd_key)
        if not marked.any():
            break
        ukeys = np.unique(key[marked])
        prio = rng.permutation(ukeys.size).astype(np.float64)
        kp = np.where(marked, prio[np.searchsorted(ukeys, np.where(marked, key, ukeys[0]))], -1.0)
        choice = np.argmax(kp, axis=1)                      # each tet's top-priority marked edge
        has = marked.any(axis=1)
        chosen_key = key[np.arange(len(tets)), choice]
        # an edge is split only if every tet around it chose it (independent set)
        tk = key[marked]
        ok_edge = np.ones(ukeys.size, bool)
        rows, cols = np.nonzero(marked)
        chose_it = choice[rows] == cols
        np.logical_and.at(ok_edge, np.searchsorted(ukeys, tk), chose_it)
        split_keys = ukeys[ok_edge]
        if split_keys.size == 0:
            break
        new_index = n + np.arange(split_keys.size)
        e_lo, e_hi = split_keys // n, split_keys % n
        X = np.vstack([X, 0.5 * (X[e_lo] + X[e_hi])])
        is_boundary_vertex = np.concatenate([is_boundary_vertex, np.zeros(split_keys.size, bool)])
        sel = has & np.isin(chosen_key, split_keys)
        tsel = tets[sel]
        c = choice[sel]
        m = new_index[np.searchsorted(split_keys, chosen_key[sel])]
        i0, i1 = pairs[c, 0], pairs[c, 1]
        r = np.arange(tsel.shape[0])
        t1 = tsel.copy(); t1[r, i1] = m    # replacing one corner by the midpoint keeps orientation
        t2 = tsel.copy(); t2[r, i0] = m
        tets = np.vstack([tets[~sel], t1, t2])
        nsplit += split_keys.size
    return X, tets, is_boundary_vertex, nsplit


def grid_tets(nx, ny, nz, lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0)):
    """Tet mesh of a box: each grid cell split into 6 tets around its main diagonal (Kuhn), all
    positively oriented. For tests and the 1M-tet memory benchmark (no fTetWild needed)."""
    xs = [np.linspace(lo[i], hi[i], m + 1) for i, m in enumerate((nx, ny, nz))]
    X = np.stack(np.meshgrid(*xs, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.arange(X.shape[0]).reshape(nx + 1, ny + 1, nz + 1)
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    def v(dx, dy, dz):
        return idx[c[:, 0] + dx, c[:, 1] + dy, c[:, 2] + dz]
    corners = {b: v(*b) for b in np.ndindex(2, 2, 2)}
    tets = []
    import itertools
    for perm in itertools.permutations(range(3)):
        p = [0, 0, 0]
        path = [tuple(p)]
        for ax in perm:
            p[ax] = 1
            path.append(tuple(p))
        tets.append(np.stack([corners[q] for q in path], axis=1))
    tets = np.concatenate(tets)
    return X, orient_positive(X, tets)
