"""Atlas values (paper Sec. 2.1-2.3): latitudes and longitudes, the sphere of eq. (1), the UV atlas.

phi is latitude (0 at S, pi at N), theta longitude (0 on the path). Cap ring k sits at constant
phi, its path vertex's (surface._cap_latitudes: the latitude whose spherical cap has the area share
of the cap's first k layers), with theta the arc-length fraction round the ring from its path
vertex; path vertices have theta = 0, and between the caps' outer rings phi by arc length. The
band between the caps, cut open along the path, fills the rectangle [0, 2 pi] x [phi_S, phi_N].
The sphere is r (sin phi cos theta, sin phi sin theta, -cos phi) in the pole frame, with
4 pi r^2 = lambda A (eq. 1). The UV atlas is u = theta / 2 pi, v = phi / pi per triangle corner.

A tube's chart that folds on the sphere because its rings twist along it gets its longitudes
untwisted for the sphere start (`untwist_theta`); the atlas stays the chart.

When the map comes from the fold-free start instead (core.embedding), `sphere_atlas` makes the same
kind of atlas from the sphere image itself: poles at the S and N vertices, seam on mesh edges, and
a Floater repair where lat-long would fold (README, method step 8).
"""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.ndimage import gaussian_filter1d
from scipy.sparse.csgraph import connected_components, dijkstra

from .linalg import row_norm, spd_solver
from .quality import chord_orientation, solid_angles, unit_solid_angles

TWO_PI = 2 * np.pi
SHEAR_SIGMA, SHEAR_GRID = 0.1, 4097     # rad of latitude; samples of the seam's longitude curve
COLUMN_TIE = 1e-2     # untwist_theta(columns=True): the harmonic energy's share that ties the rest


def ring_theta(V, loop, start, reverse):
    """theta by arc length round an ordered ring, 0 at `start`."""
    loop = loop[::-1] if reverse else loop
    i = int(np.flatnonzero(loop == start)[0])
    loop = np.roll(loop, -i)
    seg = np.linalg.norm(V[np.roll(loop, -1)] - V[loop], axis=1)
    cum = np.r_[0.0, np.cumsum(seg)[:-1]]
    return loop, TWO_PI * cum / seg.sum()


def to_sphere(phi, theta, frame, center, radius):
    local = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), -np.cos(phi)], axis=1)
    return center + radius * local @ frame


def corner_theta(T, theta, side, south, north):
    """theta per triangle corner, seam-correct: a path corner takes 2 pi on the triangle's left of
    the path (0 on its right); a pole corner takes the mean of the other two corners."""
    th = theta[T].copy()
    th[side > 0] = TWO_PI
    th[side < 0] = 0.0
    pole = (T == south) | (T == north)
    rows, cols = np.nonzero(pole)
    others = th[rows]
    mask = np.ones_like(others, dtype=bool); mask[np.arange(rows.size), cols] = False
    th[rows, cols] = others[mask].reshape(-1, 2).mean(axis=1)
    return th


def corner_uv(T, theta, phi, side, south, north):
    th = corner_theta(T, theta, side, south, north)
    # clip only float round-off (phi/pi = 1 + 2e-16); the layout itself is inside the rectangle
    return np.clip(np.stack([th / TWO_PI, phi[T] / np.pi], axis=2), 0.0, 1.0)


def chart_areas(uv):
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def untwist_theta(T, phi, theta, south, north, B, area, columns=False):
    """The chart's longitudes made free of twist along a tube (a thin coil's): theta + g,
    g a least-squares correction of the chart's longitude 1-form (per-triangle differences of
    theta, wrapped), with g = 0 on the south cap's vertices and one common shift on the north
    cap's (the caps turn rigidly, so stay as they were); phi is kept. B, area: membrane.rest_shapes
    of the mesh (sliver-safe rest gradients); south / north: the caps' vertex masks.
    - columns=False: the harmonic representative in the sphere's metric, minimising
      sum_t area_t sin^2(phi_t) |grad(theta + g)|^2 over the band: follows the tube's own geometry
      (a tube swept with parallel-transport frames comes back to its columns exactly);
    - columns=True: each triangle's edge from its apex (the corner opposite its widest edge in
      longitude, its ring edge) to the nearer end of that edge made a meridian, in least squares,
      the harmonic energy at a COLUMN_TIE share tying the rest: follows the mesh's columns (a
      coil swept with Frenet frames, whose columns turn against parallel transport).
    Why: the seam (theta = 0) is a shortest path, which on a coil winds round the tube (round its
    inner side) against the tube's columns, and the band's longitudes follow it: the chart's rings
    turn ~0.04 rad per ring against each other. On the sphere a triangle with two corners on one
    ring (a wide, thin chord triangle) and its third corner off their chord's end then folds, as the
    great circle between the two sags towards the pole by more than the ring spacing (whole rings
    of folds at phi ~ 0.74); an aligned triangle has its third corner at the chord's end, where
    there is no sag. The seam's own vertices move off theta = 0 too, so this is for the sphere
    start only: the atlas stays the paper's chart. One sparse SPD solve; returns theta + g in
    [0, 2 pi)."""
    n = len(theta)
    pos = np.full(n, -1)
    band = ~(south | north)
    nb = int(band.sum())
    if nb == 0:
        return theta
    pos[band] = np.arange(nb)
    pos[north & ~south] = nb                       # the north cap's common shift
    live = (pos[T] >= 0).any(axis=1)
    Tl, Bl = T[live], B[live]
    d = np.angle(np.exp(1j * (theta[Tl[:, 1:]] - theta[Tl[:, :1]])))     # wrapped differences
    loc = np.concatenate([np.zeros((len(Tl), 1)), d], axis=1)            # (0, d1, d2) per triangle
    w = area[live] * np.sin(phi[Tl].mean(axis=1)) ** 2
    Dm = np.array([[-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]])
    K = w[:, None, None] * (Dm.T @ (Bl @ Bl.transpose(0, 2, 1)) @ Dm)    # element Dirichlet stiffness
    rhs_t = np.einsum("tab,tb->ta", K, loc)
    p = pos[Tl]
    r, c = np.repeat(p, 3, axis=1).ravel(), np.tile(p, (1, 3)).ravel()
    ok = (r >= 0) & (c >= 0)
    L = sp.coo_matrix((K.ravel()[ok], (r[ok], c[ok])), shape=(nb + 1, nb + 1)).tocsr()
    rhs = np.bincount(p[p >= 0], rhs_t[p >= 0], minlength=nb + 1)
    if columns:
        # each triangle's widest edge in longitude is its ring edge; of its other two edges the
        # one nearer in longitude joins the apex to its column partner. Those column edges made
        # vertical (least squares, the harmonic energy as a COLUMN_TIE share ties the rest)
        k = np.argmax(np.abs(np.concatenate([d, (d[:, 1] - d[:, 0])[:, None]], axis=1)), axis=1)
        # corners (0, 1, 2); edge 0 = (0,1), 1 = (0,2), 2 = (1,2); the apex opposite edge k
        apex = np.array([2, 1, 0])[k]
        ends = np.array([[0, 1], [0, 2], [1, 2]])[k]
        th = np.stack([np.zeros(len(Tl)), d[:, 0], d[:, 1]], axis=1)
        rows = np.arange(len(Tl))
        da = th[rows, ends[:, 0]] - th[rows, apex]
        db = th[rows, ends[:, 1]] - th[rows, apex]
        near = np.where(np.abs(da) <= np.abs(db), ends[:, 0], ends[:, 1])
        u, v = Tl[rows, apex], Tl[rows, near]
        dd = np.where(np.abs(da) <= np.abs(db), da, db)       # theta_v - theta_u
        we = np.sin(0.5 * (phi[u] + phi[v])) ** 2
        pu, pv = pos[u], pos[v]
        ents = [(pv, pv, we), (pu, pu, we), (pu, pv, -we), (pv, pu, -we)]
        rr = np.concatenate([a for a, b, x in ents]); cc = np.concatenate([b for a, b, x in ents])
        vv = np.concatenate([x for a, b, x in ents])
        ok = (rr >= 0) & (cc >= 0)
        Lc = sp.coo_matrix((vv[ok], (rr[ok], cc[ok])), shape=(nb + 1, nb + 1)).tocsr()
        rc = np.bincount(pv[pv >= 0], we[pv >= 0] * dd[pv >= 0], minlength=nb + 1) \
            - np.bincount(pu[pu >= 0], we[pu >= 0] * dd[pu >= 0], minlength=nb + 1)
        tie = COLUMN_TIE * Lc.diagonal().sum() / max(L.diagonal().sum(), 1e-300)
        L, rhs = Lc + tie * L, rc + tie * rhs
    # definite through the south cap's fixed values; the shift only guards round-off
    L = L + sp.diags(np.full(nb + 1, 1e-12 * max(float(L.diagonal().mean()), 1e-300)))
    g = np.zeros(n)
    g[pos >= 0] = spd_solver(L)(-rhs)[pos[pos >= 0]]
    return np.mod(theta + g, TWO_PI)


# ---- local repair of a chart that folds in a few places (the paper route's cheap fallback)

def _kernel_centre(A, B, p0):
    """The point p of the unit sphere that maximises min_i N_i . p, N_i = unit(A_i x B_i) for the
    star's triangles (p, A_i, B_i), and that value (> 0 exactly when p is in the 1-ring's kernel).
    Exact: at the optimum at most three constraints are active, so it is a normal, the bisector of
    two, or the point equidistant from three; every candidate is evaluated at once. Only
    candidates that keep the star's summed solid angle of the current position p0 qualify: in an
    inverted patch the ring can wind twice round part of its kernel, and a move there would leave
    every triangle positive but the sphere covered twice (two branch points). Returns (None, -inf) when no candidate qualifies."""
    N = np.cross(A, B)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    k = len(N)
    i, j = np.triu_indices(k, 1)
    cands = [N, N[i] + N[j]]
    a, b, c = (x.ravel() for x in np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"))
    tri = (a < b) & (b < c)
    M = np.stack([N[a[tri]], N[b[tri]], N[c[tri]]], axis=1)
    ok = np.abs(np.linalg.det(M)) > 1e-12
    if ok.any():
        cands.append(np.linalg.solve(M[ok], np.ones((int(ok.sum()), 3, 1)))[:, :, 0])
    C = np.concatenate(cands)
    C /= np.maximum(np.linalg.norm(C, axis=1, keepdims=True), 1e-300)
    val = (C @ N.T).min(axis=1)
    # the star's signed solid angle, the same for every p up to multiples of 4 pi (the stars are
    # 2-chains with the ring as boundary): a candidate that changes it changes the coverage
    val[np.abs(_star_solid_angle(C, A, B) - _star_solid_angle(p0[None], A, B)) > TWO_PI] = -np.inf
    best = int(np.argmax(val))
    return (C[best], float(val[best])) if np.isfinite(val[best]) else (None, -np.inf)


def repair_folds(P, T, fixed, valid_det, rings=2, sweeps=1, max_patch=16, max_moves=32):
    """Untangle the few chord triangles of a chart that fold on the sphere (det <= valid_det) by
    local kernel moves: Gauss-Seidel sweeps that move each vertex near a fold into the kernel of
    its 1-ring, to the point farthest from the kernel's bounding great circles. A move only changes
    the moved vertex's star and never makes its worst triangle worse, so it creates no fold
    elsewhere, and keeps the star's summed solid angle, so the sphere stays covered once
    (_kernel_centre). Neighbours may have to move as well, so the patch that may move grows by one
    ring after `sweeps` sweeps, up to `rings` rings; in each sweep only the patch vertices within
    one ring of a fold move. Meant for a few isolated folds (hand, fandisk); an inverted patch is
    untangle_gnomonic's (on the oblong these moves reach no fold-free state within 8 rings of 12
    sweeps once they must keep the coverage; without that check they cover the sphere twice).
    `fixed` vertices (the path, the poles) never move. Returns the repaired copy of P, or None
    when the folds touch more than `max_patch` vertices, when more than `max_moves` moves would be
    needed or folds remain after the last sweep (then the caller takes the fold-free start of
    core.embedding): a bounded number of small solves, no retry."""
    P = P.copy()
    n, m = len(P), len(T)
    star = sp.csr_matrix((np.ones(3 * m), (T.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m))
    keep = np.ones(n, dtype=bool); keep[fixed] = False

    def ring(vs):
        near = np.zeros(n, dtype=bool)
        near[T[np.unique(star[vs].indices)].ravel()] = True
        return near

    bad = np.flatnonzero(chord_orientation(P, T) <= valid_det)
    patch = np.unique(T[bad])
    patch = patch[keep[patch]]
    if patch.size == 0 or patch.size > max_patch:
        return None
    moves = 0
    for _ in range(rings):
        for _ in range(sweeps):
            movers = patch[ring(np.unique(T[bad]))[patch]]
            moves += movers.size
            if moves > max_moves:
                return None
            for v in movers:
                t = star.indices[star.indptr[v]:star.indptr[v + 1]]
                c = np.argmax(T[t] == v, axis=1)
                A, B = P[T[t, (c + 1) % 3]], P[T[t, (c + 2) % 3]]
                p, val = _kernel_centre(A, B, P[v])
                N = np.cross(A, B)
                now = (N @ P[v] / np.maximum(np.linalg.norm(N, axis=1), 1e-300)).min()
                if p is not None and val > now:       # never worse than where it is
                    P[v] = p
            bad = np.flatnonzero(chord_orientation(P, T) <= valid_det)
            if bad.size == 0:
                # positive triangles covering the sphere once: an embedding (no branch points)
                return P if abs(_coverage(P, T) - 1) < 1e-6 else None
        patch = np.flatnonzero(ring(patch) & keep)
    return None


def _star_solid_angle(C, A, B):
    """Summed solid angle of the stars (C_m, A_i, B_i) over i, per candidate centre C_m."""
    Cb = np.broadcast_to(C[:, None], (len(C), len(A), 3))
    return unit_solid_angles(Cb, np.broadcast_to(A, Cb.shape), np.broadcast_to(B, Cb.shape)).sum(axis=1)


def _coverage(P, T):
    """Summed signed solid angle / 4 pi of a unit sphere image."""
    return float(solid_angles(P, T).sum() / (2 * TWO_PI))


def untangle_gnomonic(P, T, fixed, valid_det, passes=8, cap=0.5):
    """Untangle the inverted patches of a sphere image one at a time by a Floater map in the
    gnomonic chart of the patch's hemisphere. The gnomonic projection takes great circles to
    straight lines, so a chord triangle in that hemisphere faces outward exactly when its image is
    positive. Free are the vertices whose star lies within arccos(cap) of the patch's centre (60
    degrees; ~87 if the patch itself reaches further; never the `fixed` path); the others stay. Mean value
    weights (Floater 2003, unsigned angles) of the chart layout X0, solved as a correction to X0,
    reproduce X0 wherever its 1-rings are positive fans, so only the neighbourhood of the folds
    moves; the patch's outer ring is not
    convex, so fold-freeness is checked in the chart, not assumed. Kernel moves (repair_folds)
    cannot untangle such a patch: its ring winds twice round their kernels. At most `passes` small
    sparse solves; returns the untangled copy of P (fold-free, covering the sphere once) or None."""
    n = len(P)
    P = P.copy()
    keep = np.ones(n, dtype=bool); keep[fixed] = False

    for _ in range(passes):
        bad = np.flatnonzero(chord_orientation(P, T) <= valid_det)
        if bad.size == 0:
            return P if abs(_coverage(P, T) - 1) < 1e-6 else None
        # the first patch: folded triangles joined through shared vertices
        Eb = np.concatenate([T[bad][:, [0, 1]], T[bad][:, [1, 2]]])
        _, comp = connected_components(sp.csr_matrix((np.ones(len(Eb)), (Eb[:, 0], Eb[:, 1])), shape=(n, n)),
                                       directed=False)
        vb = np.unique(T[bad])
        F = vb[comp[vb] == comp[vb[0]]]
        ctr = P[F].sum(axis=0); ctr /= np.linalg.norm(ctr)
        z = P @ ctr
        inside = z > (cap if z[F].min() > cap + 0.2 else 0.05)
        tin = inside[T].all(axis=1)
        near_out = np.zeros(n, dtype=bool); near_out[T[~tin].ravel()] = True
        free = np.flatnonzero(inside & keep & ~near_out)
        if free.size == 0:
            return None
        e1 = np.cross(ctr, np.eye(3)[np.argmin(np.abs(ctr))]); e1 /= np.linalg.norm(e1)
        e2 = np.cross(ctr, e1)
        X0 = np.zeros((n, 2))
        X0[inside] = np.stack([P[inside] @ e1, P[inside] @ e2], axis=1) / z[inside, None]
        Wf = _mean_value_weights(T[tin], X0, n)[free]
        deg = np.asarray(Wf.sum(axis=1)).ravel()
        A = sp.csr_matrix((deg, (np.arange(free.size), free)), shape=(free.size, n)) - Wf
        X = X0.copy()
        X[free] += spla.splu(sp.csc_matrix(A[:, free]), permc_spec="COLAMD").solve(-(A @ X0))
        if (chart_areas(X[T[tin]]) <= 0).any():
            return None
        Q = ctr + X[free, :1] * e1 + X[free, 1:] * e2
        P[free] = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    return None


# ---- lat-long atlas of a fold-free sphere image (the hierarchical route, core.embedding)

def _wrap(a):
    return (a + np.pi) % TWO_PI - np.pi


def pole_lat_long(P, south, north, frame):
    """(phi, theta) per vertex of a unit sphere image whose south vertex sits at -frame[2]: an
    orientation-preserving Moebius map of the sphere (stereographic from the north pole,
    z -> z w / (w - z)) keeps S at phi = 0 and puts N exactly at phi = pi. Written as
    z' = z / (1 - z / w) in the southern hemisphere and 1/z' = 1/z - 1/w in the northern one, so
    neither form divides by a stereographic coordinate near its infinity."""
    x, y, z = P @ frame[0], P @ frame[1], P @ frame[2]
    zeta = (x + 1j * y) / np.maximum(1.0 - z, 1e-300)       # from the north pole: S -> 0
    eta = (x - 1j * y) / np.maximum(1.0 + z, 1e-300)        # = 1 / zeta, small near the north pole
    zeta[south] = 0.0
    eta_n = eta[north]
    south_half = z <= 0
    phi, theta = np.empty(len(P)), np.empty(len(P))
    zs = zeta[south_half] / (1.0 - zeta[south_half] * eta_n)
    phi[south_half], theta[south_half] = 2 * np.arctan(np.abs(zs)), np.angle(zs)
    en = eta[~south_half] - eta_n
    phi[~south_half], theta[~south_half] = np.pi - 2 * np.arctan(np.abs(en)), -np.angle(en)
    phi[south], phi[north] = 0.0, np.pi
    theta[[south, north]] = 0.0
    return phi, np.mod(theta, TWO_PI)


def ascending_path(n, edges, phi, theta, south, north):
    """Seam S -> N along mesh edges: the shortest path, among edges that gain phi, in the metric
    of the atlas rectangle itself, d = sqrt(dphi^2 + dtheta^2) with dtheta wrapped (an edge at a
    pole counts dphi only: the pole has every longitude). That metric charges a turn in longitude
    as much near a pole as at the equator, where a shortest path on the sphere (or a steepest
    ascent) turns freely; a seam that winds by dtheta over a small dphi shears every triangle
    beside it by dtheta (on a crushed tip: UV triangles more than half the atlas wide). Else the shortest such path on all edges; never the
    edge S-N itself (the cut would not be a disc). Then chords are short-cut, so no mesh edge
    joins two non-consecutive seam vertices (they would lie on one side of the atlas rectangle).
    Returns vertex indices S..N."""
    keep = ~(((edges[:, 0] == south) & (edges[:, 1] == north)) | ((edges[:, 0] == north) & (edges[:, 1] == south)))
    edges = edges[keep]
    a, b = np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]
    dth = _wrap(theta[b] - theta[a])
    dth[np.isin(a, [south, north]) | np.isin(b, [south, north])] = 0.0
    Q = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), -np.cos(phi)], axis=1)
    # + a hundredth of the chord on the sphere: among seams of equal atlas length (any two-edge
    # seam S-x-N measures pi) the one nearest a great circle
    length = np.hypot(phi[b] - phi[a], dth) + 0.01 * row_norm(Q[b] - Q[a])
    for up in (True, False):
        sel = phi[b] > phi[a] if up else np.ones(a.size, dtype=bool)
        G = sp.csr_matrix((length[sel] + 1e-300, (a[sel], b[sel])), shape=(n, n))
        d, pred = dijkstra(G, directed=True, indices=south, return_predecessors=True)
        if np.isfinite(d[north]):
            path = [int(north)]
            while path[-1] != south:
                path.append(int(pred[path[-1]]))
            path = path[::-1]
            break
    else:
        raise ValueError("the mesh graph does not connect the poles")
    path = np.array(path, dtype=np.int64)
    pos = np.full(n, -1); pos[path] = np.arange(path.size)
    on = (pos[a] >= 0) & (pos[b] > pos[a])
    far = np.arange(path.size)
    np.maximum.at(far, pos[a[on]], pos[b[on]])
    k, short = 0, [0]
    while k < path.size - 1:
        k = int(far[k]); short.append(k)
    return path[short]


def lift_theta(Tc, theta_raw, skip):
    """A continuous lift of theta on a cut mesh (triangles Tc into cut vertices with raw longitudes
    theta_raw): wrapped differences integrated over a BFS forest, one level at a time. Vertices in
    `skip` (the poles, where theta is undefined) are left out. Returns (lift, component label)."""
    nc = theta_raw.size
    e = np.concatenate([Tc[:, [0, 1]], Tc[:, [1, 2]], Tc[:, [2, 0]]])
    e = e[~(skip[e[:, 0]] | skip[e[:, 1]])]
    G = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nc, nc))
    _, comp = connected_components(G, directed=False)
    roots = np.unique(comp, return_index=True)[1]
    depth, pred = dijkstra(G, directed=False, unweighted=True, indices=roots,
                           return_predecessors=True, min_only=True)[:2]
    lift = theta_raw.astype(float).copy()
    depth = np.where(np.isfinite(depth), depth, -1).astype(np.int64)
    order = np.argsort(depth, kind="stable")
    bounds = np.searchsorted(depth[order], np.arange(1, depth.max() + 2))
    for k in range(depth.max()):
        v = order[bounds[k]:bounds[k + 1]]
        p = pred[v]
        lift[v] = lift[p] + _wrap(theta_raw[v] - theta_raw[p])
    return lift, comp


def _pole_fan(T, pole, p1, side):
    """The pole's triangles in order of increasing u (from the seam's right side, u = 0, to its
    left side, u = 1), and the link vertex shared by each consecutive pair."""
    rows, cols = np.nonzero(T == pole)
    nxt = dict(zip(T[rows, (cols + 1) % 3].tolist(), rows.tolist()))   # (pole, a, b): keyed by a
    tri_of_b = dict(zip(T[rows, (cols + 2) % 3].tolist(), rows.tolist()))
    r_p1 = [t for t in (nxt.get(int(p1)), tri_of_b.get(int(p1))) if t is not None]
    right = [t for t in r_p1 if (side[t][T[t] == p1] < 0).all()][0]
    forward = nxt.get(int(p1)) == right     # right triangle is (pole, p1, b): go on through b
    order, t = [right], right
    for _ in range(rows.size - 1):
        c = int(np.flatnonzero(T[t] == pole)[0])
        shared = int(T[t, (c + 2) % 3] if forward else T[t, (c + 1) % 3])
        t = nxt[shared] if forward else tri_of_b[shared]
        order.append(t)
    order = np.array(order)
    links = []
    for t0, t1 in zip(order[:-1], order[1:]):
        links.append(int(np.intersect1d(T[t0], T[t1])[~np.isin(np.intersect1d(T[t0], T[t1]), [pole])][0]))
    return order, np.array(links, dtype=np.int64)


def _mean_value_weights(Ta, X, n=None):
    """Mean value weights (Floater 2003) of every vertex's neighbours, from layout X, with unsigned
    angles: positive everywhere, and they reproduce X wherever its 1-ring is a positive fan."""
    W_rows, W_cols, W_vals = [], [], []
    for c in range(3):
        i, j, k = Ta[:, c], Ta[:, (c + 1) % 3], Ta[:, (c + 2) % 3]
        e1, e2 = X[j] - X[i], X[k] - X[i]
        l1, l2 = row_norm(e1), row_norm(e2)        # np.linalg.norm's numbers, in a third of its time
        ang = np.arctan2(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]), (e1 * e2).sum(axis=1))
        t = np.tan(np.minimum(ang, np.pi - 1e-9) / 2)
        tiny = 1e-300
        W_rows += [i, i]; W_cols += [j, k]
        W_vals += [t / np.maximum(l1, tiny), t / np.maximum(l2, tiny)]
    n = int(Ta.max()) + 1 if n is None else n
    W = sp.csr_matrix((np.concatenate(W_vals), (np.concatenate(W_rows), np.concatenate(W_cols))), shape=(n, n))
    return W


def sphere_atlas(P, T, south, north, frame, edges, side_fn):
    """Lat-long atlas of a fold-free unit sphere image P with the poles at the vertices `south`
    and `north` and the seam on mesh edges (for maps the paper's chart did not make). Returns (path, phi, theta, uv (m,3,2), info).

    phi, theta: `pole_lat_long`; the seam: `ascending_path`; theta is lifted on the mesh cut open
    along the seam and sheared by the seam's own theta (piecewise linear in phi, det 1) so the
    seam sits at u = 0 (its right side) and u = 1 (its left side). That layout X0 is lat-long, but
    the straight triangle between the lat-long images of a wide or a thin (crushed) spherical
    triangle can flip (a few percent of a creature's triangles). So X0 gives
    the mean value weights of a Tutte map (Floater) onto the rectangle [0,1]^2 with the seam on its
    sides and one corner per pole triangle on its bottom/top: X0 is reproduced wherever it is
    fold-free, and the result is fold-free by Floater's theorem. It is solved as a correction to
    X0, so the digits of tiny (crushed) triangles are not lost. side_fn = dissection.path_sides.
    The returned phi, theta are the atlas coordinates (v = phi / pi, u = theta / 2 pi)."""
    n = len(P)
    phi, theta = pole_lat_long(P, south, north, frame)
    path = ascending_path(n, edges, phi, theta, south, north)
    side = side_fn(T, path)
    inner = path[1:-1]
    copy_of = np.full(n, -1); copy_of[inner] = n + np.arange(inner.size)
    Tc = np.where(side > 0, copy_of[T], T)
    X0, monotone = _seam_layout(Tc, phi, theta, path, south, north)
    Ta, X0, fixed, extra = _pole_sides(n, T, Tc, X0, path, side)
    uv, phi_v, theta_v, info = _floater_atlas(n, Ta, np.r_[Ta, *extra], X0, fixed)
    phi_v[[south, north]] = 0.0, np.pi
    theta_v[[south, north]] = 0.0
    info = dict(seam_edges=int(path.size - 1), seam_phi_monotone=monotone, **info)
    return path, phi_v, np.mod(theta_v, TWO_PI), uv, info


def _seam_layout(Tc, phi, theta, path, south, north):
    """(X0, seam monotone in phi): the lat-long layout of the mesh cut open along the seam (Tc;
    the seam's inner vertices copied after the n originals), theta lifted and sheared so the seam
    sits at u = 0 and u = 1."""
    n = len(phi)
    Q = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), -np.cos(phi)], axis=1)
    inner = path[1:-1]
    nin = inner.size
    orig = np.r_[np.arange(n), inner]
    skip = np.zeros(orig.size, dtype=bool); skip[[south, north]] = True
    lift, comp = lift_theta(Tc, theta[orig], skip)
    vp = phi[inner]
    monotone = bool(np.all(np.diff(np.r_[0.0, vp, np.pi]) > 0))
    if monotone:
        # shear by the seam's longitude smoothed over SHEAR_SIGMA of latitude: the seam zigzags on
        # mesh edges, and the raw curve passes every zigzag to all vertices at that latitude
        # round the sphere; the seam itself is fixed on the rectangle's sides below, so the
        # layout stays fold-free (Floater) either way
        grid = np.linspace(0.0, np.pi, SHEAR_GRID)
        shear = gaussian_filter1d(np.interp(grid, vp, lift[inner]), SHEAR_SIGMA / (grid[1] - grid[0]), mode="nearest")
        lift -= np.interp(phi[orig], grid, shear)
    else:   # the seam's latitude on the rectangle's sides by arc length instead
        lift -= lift[inner[0]]
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(Q[path], axis=0), axis=1))]
        vp = np.pi * cum[1:-1] / cum[-1]
    # each component of the cut mesh (more than one only when an edge joins S and N) in one period
    for c in np.unique(comp[~skip]):
        sel = (comp == c) & ~skip
        if not comp[inner[0]] == c:
            lift[sel] -= TWO_PI * np.floor(np.median(lift[sel]) / TWO_PI)
    X0 = np.stack([lift / TWO_PI, phi[orig] / np.pi], axis=1)
    X0[inner] = np.stack([np.zeros(nin), vp / np.pi], axis=1)
    X0[n:] = np.stack([np.ones(nin), vp / np.pi], axis=1)
    return X0, monotone


def _pole_sides(n, T, Tc, X0, path, side):
    """(Ta, X0, fixed, extra) with one atlas vertex per pole triangle, on the bottom (S) / top (N)
    side, at the mean u of the triangle's other corners; consecutive ones and their shared link
    vertex close the side (the `extra` triangles). n: the mesh's vertex count."""
    south, north = path[0], path[-1]
    inner = path[1:-1]
    Ta, fixed, extra = Tc.copy(), np.zeros(len(X0), dtype=bool), []
    fixed[inner] = fixed[n:] = fixed[[south, north]] = True
    nv = len(X0)
    for pole, p1, v in ((south, path[1], 0.0), (north, path[-2], 1.0)):
        order, links = _pole_fan(T, pole, p1, side)
        c = np.argmax(T[order] == pole, axis=1)
        others = X0[Ta[order]][:, :, 0]
        u = (others.sum(axis=1) - others[np.arange(order.size), c]) / 2
        both = np.isin(T[order], [south, north]).sum(axis=1) == 2   # a triangle with both poles
        u = np.where(both, np.nan, u)
        if not (np.all(np.diff(u) > 0) and u[0] > 0 and u[-1] < 1):
            u = (np.arange(order.size) + 0.5) / order.size
        ids = nv + np.arange(order.size)
        Ta[order, c] = ids
        extra.append(np.stack([ids[:-1], ids[1:], links], axis=1))
        X0 = np.r_[X0, np.stack([u, np.full(order.size, v)], axis=1)]
        fixed = np.r_[fixed, np.ones(order.size, dtype=bool)]
        nv += order.size
    return Ta, X0, fixed, extra


def _floater_atlas(n, Ta, Tall, X0, fixed):
    """(uv, phi, theta, info): the Tutte (Floater) map with X0's mean value weights onto the
    rectangle, as a correction to X0 (which it reproduces wherever X0 is fold-free)."""
    m = len(Ta)
    e1, e2 = X0[Tall[:, 1]] - X0[Tall[:, 0]], X0[Tall[:, 2]] - X0[Tall[:, 0]]
    folded = int((e1[:m, 0] * e2[:m, 1] - e1[:m, 1] * e2[:m, 0] <= 0).sum())
    W = _mean_value_weights(Tall, X0)
    nv = len(X0)
    free = np.flatnonzero(~fixed)
    Wf = W[free]
    deg = np.asarray(Wf.sum(axis=1)).ravel()
    A = sp.csr_matrix((deg, (np.arange(free.size), free)), shape=(free.size, nv)) - Wf
    r = -(A @ X0)                      # zero where X0 is reproduced
    d = spla.splu(sp.csc_matrix(A[:, free]), permc_spec="COLAMD").solve(r)
    X = X0.copy(); X[free] += d
    uv = X[Ta]
    phi_v = np.pi * X[:n, 1]
    theta_v = TWO_PI * X[:n, 0]
    moved = row_norm(d) if free.size else np.zeros(1)
    off = np.zeros(nv); off[free] = moved if free.size else 0.0
    # triangles whose corners the repair left within 1e-3 of X0 (a texel of a 1k texture): lat-long
    lat_long_share = float((off[Ta].max(axis=1) < 1e-3).mean())
    # how far the repair moved vertices off the lat-long layout X0 (atlas units)
    info = dict(lat_long_folded=folded, lat_long_share=lat_long_share,
                repair_move_p50=float(np.median(moved)), repair_move_p95=float(np.percentile(moved, 95)),
                repair_move_max=float(moved.max()))
    return uv, phi_v, theta_v, info

