"""Test and demo domains: closed genus-0 triangle meshes built with numpy.

The three domains of the paper (Patro, Voruganti, Dasgupta and Basu, "Domain Mapping using
Nonlinear Finite Element Formulation", Figs. 4-6) are

- ``revolution``: a surface of revolution of a spline profile about Y (a bottle with a neck),
- ``maze``: a cube with rectangular blind holes (pockets), as the boundary of a voxel set,
- ``star``: the union of three mutually perpendicular elongated ellipsoids sharing the centre,

collected in ``PAPER_DOMAINS``. Besides these the module builds an icosphere (the reference
sphere, and the 1k/10k/100k triangle rows of the benchmarks) and three shapes that are not
star-shaped, for the interior map: ``c_tube``, ``dumbbell`` and ``helix``.

Every generator returns ``(V, T)``: float64 vertices ``(n, 3)`` and int64 triangles ``(m, 3)``.
Each mesh is closed, 2-manifold, a single component of genus 0, oriented outwards (positive
signed volume), and has no duplicate vertex positions, no degenerate triangles and no loose
vertices. All are exact by construction (shared vertices are shared indices, never welded by
distance). Every generator has size parameters; ``COARSE`` and ``FINE`` give the sizes used by
the tests (about 1-4k triangles) and the benchmarks (about 80-100k triangles), and
``domain(name, fine=False)`` builds either. ``python -m demo_scenes.domains`` prints the counts.
"""
import numpy as np

__all__ = [
    "icosphere", "icosphere_with_faces", "geodesic_sphere", "revolution", "maze", "star",
    "c_tube", "dumbbell", "helix", "maze7", "PAPER_DOMAINS", "DOMAINS", "COARSE", "FINE", "domain",
]


# ----------------------------------------------------------------------------- building blocks

def _finish(V, T):
    """Cast, and flip the whole mesh if it came out inward (the winding is consistent)."""
    V = np.ascontiguousarray(V, dtype=np.float64)
    T = np.ascontiguousarray(T, dtype=np.int64)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        T = np.ascontiguousarray(T[:, ::-1])
    return V, T


def _unique_edges(T):
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def _normalize(X):
    return X / np.linalg.norm(X, axis=-1, keepdims=True)


def _tube_faces(n_rings, n_around):
    """Triangles of a closed tube: pole 0, rings 1 + r*n_around + j, pole 1 + n_rings*n_around.

    Consecutive rings are joined by quads split into two triangles, the poles by fans.
    """
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    r = np.arange(n_rings - 1)[:, None]
    a = 1 + r * n_around + j
    b = 1 + r * n_around + jn
    c = b + n_around
    d = a + n_around
    quads = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    last = 1 + (n_rings - 1) * n_around
    south = np.stack([np.zeros_like(j), 1 + jn, 1 + j], -1)
    end = 1 + n_rings * n_around
    north = np.stack([np.full_like(j, end), last + j, last + jn], -1)
    return np.concatenate([south, quads, north])


def _tube_mesh(pole0, rings, pole1):
    """(V, T) from a start pole, rings (n_rings, n_around, 3) and an end pole."""
    n_rings, n_around = rings.shape[:2]
    V = np.concatenate([np.asarray(pole0, float)[None], rings.reshape(-1, 3),
                        np.asarray(pole1, float)[None]])
    return _finish(V, _tube_faces(n_rings, n_around))


def _resample_arclength(Q, n):
    """n points at uniform arc length strictly inside the polyline Q (m, d)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))])
    t = s[-1] * np.arange(1, n + 1) / (n + 1)
    return np.stack([np.interp(t, s, Q[:, k]) for k in range(Q.shape[1])], axis=1)


def _revolve(profile, n_around, n_profile):
    """Revolve a profile polyline (m, 2) of (r, y), running pole to pole, about the Y axis.

    The profile must start and end on the axis (r = 0) and have r > 0 in between; it is
    resampled to n_profile rings at uniform arc length, with one pole vertex at each end.
    """
    if n_around < 3 or n_profile < 1:
        raise ValueError("need n_around >= 3 and n_profile >= 1")
    P = _resample_arclength(profile, n_profile)
    if not (P[:, 0] > 1e-6).all():
        raise ValueError("profile radius must be positive between the poles")
    th = 2 * np.pi * np.arange(n_around) / n_around
    rings = np.stack([P[:, :1] * np.cos(th), np.repeat(P[:, 1:2], n_around, 1),
                      -P[:, :1] * np.sin(th)], axis=-1)
    return _tube_mesh([0.0, profile[0, 1], 0.0], rings, [0.0, profile[-1, 1], 0.0])


def _sweep(C, Tg, N, B, radius, n_around, cap_rings=None):
    """Tube of a circle of `radius` swept along centres C with frames (Tg, N, B), all (n, 3).

    Both ends are closed with hemispherical caps: cap_rings - 1 extra rings (cap_rings defaults to max(2, n_around/4))
    and one pole vertex each, so the whole tube is a ring sequence between two poles.
    """
    if n_around < 3 or C.shape[0] < 2:
        raise ValueError("need n_around >= 3 and at least 2 centres")
    K = max(2, int(round(n_around / 4))) if cap_rings is None else int(cap_rings)
    th = 2 * np.pi * np.arange(n_around) / n_around
    circ = np.cos(th)[None, :, None] * N[:, None] + np.sin(th)[None, :, None] * B[:, None]
    body = C[:, None] + radius * circ
    phi = 0.5 * np.pi * np.arange(1, K) / K            # cap rings between the end ring and pole
    cs, sn = np.cos(phi)[:, None, None], np.sin(phi)[:, None, None]
    cap0 = C[0] - radius * sn * Tg[0] + radius * cs * circ[0][None]
    cap1 = C[-1] + radius * sn * Tg[-1] + radius * cs * circ[-1][None]
    rings = np.concatenate([cap0[::-1], body, cap1])
    return _tube_mesh(C[0] - radius * Tg[0], rings, C[-1] + radius * Tg[-1])


# ----------------------------------------------------------------------------- spheres

_PHI = (1 + 5 ** 0.5) / 2
_ICO_V = np.array([[-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
                   [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
                   [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1]], float)
_ICO_T = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                   [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                   [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                   [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)


def icosphere(subdivisions=2, radius=1.0):
    """Icosahedron with each triangle split into 4 `subdivisions` times, projected to the sphere.

    V = 10*4^k + 2, F = 20*4^k. Tests use k = 2-3 (320-1280 F); k = 6 gives 81920 F.
    """
    V = _normalize(_ICO_V)
    T = _ICO_T.copy()
    for _ in range(int(subdivisions)):
        e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
        edges, inv = np.unique(e, axis=0, return_inverse=True)
        inv = inv.ravel()
        m = T.shape[0]
        mid = V.shape[0] + inv
        a, b, c = T[:, 0], T[:, 1], T[:, 2]
        ab, bc, ca = mid[:m], mid[m:2 * m], mid[2 * m:]
        V = np.concatenate([V, _normalize(V[edges[:, 0]] + V[edges[:, 1]])])
        T = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
    return _finish(radius * V, T)


def geodesic_sphere(frequency=8, radius=1.0):
    """Class-I geodesic sphere: every icosahedron face cut into frequency^2 triangles.

    F = 20 f^2, V = 10 f^2 + 2, so any face count near a target is reachable
    (f = 8: 1280 F, f = 23: 10580 F, f = 71: 100820 F). Vertices shared by faces are
    identified exactly by their integer barycentric weights on the 12 icosahedron corners.
    """
    f = int(frequency)
    if f < 1:
        raise ValueError("frequency must be >= 1")
    # local lattice of one face: points (i, j) with i + j <= f, weights (f-i-j, i, j) on (a, b, c)
    ii, jj = np.meshgrid(np.arange(f + 1), np.arange(f + 1), indexing="ij")
    keep = ii + jj <= f
    ii, jj = ii[keep], jj[keep]
    lid = -np.ones((f + 1, f + 1), np.int64)
    lid[ii, jj] = np.arange(ii.size)
    # local triangles: up (i,j),(i+1,j),(i,j+1) and down (i+1,j),(i+1,j+1),(i,j+1)
    ui, uj = np.nonzero((np.add.outer(np.arange(f + 1), np.arange(f + 1)) <= f - 1))
    up = np.stack([lid[ui, uj], lid[ui + 1, uj], lid[ui, uj + 1]], 1)
    di, dj = np.nonzero((np.add.outer(np.arange(f + 1), np.arange(f + 1)) <= f - 2))
    down = np.stack([lid[di + 1, dj], lid[di + 1, dj + 1], lid[di, dj + 1]], 1)
    loc_T = np.concatenate([up, down])
    nl = ii.size
    W = np.zeros((20, nl, 12), np.int64)                 # weights of every local point
    fidx = np.arange(20)[:, None]
    pidx = np.arange(nl)[None]
    np.add.at(W, (fidx, pidx, _ICO_T[:, 0][:, None]), (f - ii - jj)[None])
    np.add.at(W, (fidx, pidx, _ICO_T[:, 1][:, None]), ii[None])
    np.add.at(W, (fidx, pidx, _ICO_T[:, 2][:, None]), jj[None])
    keys, inv = np.unique(W.reshape(-1, 12), axis=0, return_inverse=True)
    inv = inv.ravel().reshape(20, nl)
    V = _normalize(keys.astype(float) @ _normalize(_ICO_V))
    T = np.take_along_axis(inv, loc_T.reshape(1, -1).repeat(20, 0), 1).reshape(-1, 3)
    return _finish(radius * V, T)


def icosphere_with_faces(n_faces, exact=False):
    """Sphere with at least about n_faces triangles.

    Default: the icosphere with the smallest k such that 20*4^k >= 0.8*n_faces
    (1k -> 1280, 10k -> 20480, 100k -> 81920 F). With exact=True: the geodesic sphere
    with f = ceil(sqrt(n_faces/20)), i.e. the first 20 f^2 >= n_faces
    (1k -> 1280, 10k -> 10580, 100k -> 100820 F).
    """
    n = float(n_faces)
    if exact:
        return geodesic_sphere(max(1, int(np.ceil(np.sqrt(n / 20.0) - 1e-9))))
    k = 0
    while 20 * 4 ** k < 0.8 * n:
        k += 1
    return icosphere(k)


# ----------------------------------------------------------------------------- paper domains

# bottle profile control points (y, r) on y in (-1, 1): rounded foot, body, neck, lip, dome
_BOTTLE = np.array([[-0.96, 0.50], [-0.80, 0.80], [-0.50, 0.90], [-0.10, 0.80], [0.25, 0.50],
                    [0.50, 0.29], [0.70, 0.30], [0.86, 0.42], [0.94, 0.34]])


def revolution(n_around=48, n_profile=40):
    """Surface of revolution of a cubic-spline profile about Y (paper's first domain, Fig. 4).

    The profile is a bottle on y in [-1, 1]: body of radius ~0.9, a neck of radius ~0.26 at
    y ~ 0.6 (so the surface is not convex), a lip of ~0.42 and a domed top. It is
    r(y) = sqrt(1 - y^2) * g(y) with g a natural cubic spline through fixed control points,
    so r meets the axis perpendicularly and the two poles are the strict Y extremes. It is
    resampled at uniform arc length to n_profile rings of n_around vertices, closed by one pole
    vertex at the bottom (0, -1, 0) and at the top (0, 1, 0).
    V = n_around*n_profile + 2, F = 2*n_around*n_profile.
    Coarse (default) 48x40: 1922 V / 3840 F; fine 256x196: 50178 V / 100352 F.
    """
    from scipy.interpolate import CubicSpline
    yc, rc = _BOTTLE[:, 0], _BOTTLE[:, 1]
    g = CubicSpline(yc, rc / np.sqrt(1 - yc ** 2), bc_type="natural")
    y = -np.cos(np.pi * np.linspace(0.0, 1.0, 8001))    # dense near the poles
    y[0], y[-1] = -1.0, 1.0
    r = np.sqrt(np.clip(1 - y ** 2, 0, None)) * g(y)
    return _revolve(np.stack([r, y], 1), int(n_around), int(n_profile))


# pockets of the maze in unit-cube coordinates [0,1]^3 (y up): (face, lo, hi) boxes of removed
# material, each touching one face of the cube only.
_MAZE_POCKETS = [
    # three pockets in the top face (y = 1): a long slot and two square holes of other depths
    ((2 / 12, 6 / 12, 2 / 12), (5 / 12, 1.0, 10 / 12)),
    ((7 / 12, 8 / 12, 2 / 12), (10 / 12, 1.0, 5 / 12)),
    ((7 / 12, 6 / 12, 7 / 12), (10 / 12, 1.0, 10 / 12)),
    # one pocket in the side face (x = 1)
    ((8 / 12, 2 / 12, 4 / 12), (1.0, 4 / 12, 8 / 12)),
]


# The paper-style maze (Fig. 5 shows a block with many blind holes): seven pockets on five faces,
# some deep (more than half the edge), so the solid has thin walls between neighbouring holes.
_MAZE7_POCKETS = _MAZE_POCKETS + [
    ((2 / 12, 0.0, 2 / 12), (5 / 12, 4 / 12, 5 / 12)),       # bottom face (y = -1)
    ((7 / 12, 2 / 12, 0.0), (10 / 12, 5 / 12, 3 / 12)),      # back face (z = -1)
    ((0.0, 1 / 12, 7 / 12), (4 / 12, 4 / 12, 10 / 12)),      # left face (x = -1)
]


def maze(resolution=12, pockets=None):
    """Cube with rectangular blind holes (paper's second domain, Fig. 5).

    A cube [-1,1]^3 on a uniform grid of `resolution` cells per edge; box-shaped pockets are
    removed from the voxel set (default: three of different depths in the top face +Y, one in
    the side face +X; ``maze7`` has seven on five faces). Each pocket opens on exactly one face,
    none goes through, none touches another or a cube edge. The surface is
    the boundary of the voxel set: every boundary voxel face is a quad on the grid, split into
    two triangles with the same diagonal, with grid-point vertices shared by index, so there
    are no T-junctions. The pocket boxes are given in twelfths of the edge, so any multiple of
    12 reproduces them exactly; other resolutions round them to cells (>= 12 required).
    Coarse (default) 12: 1166 V / 2328 F; 24: 4658 V / 9312 F; fine 72: 41906 V / 83808 F.
    """
    N = int(resolution)
    if N < 12:
        raise ValueError("maze needs resolution >= 12 cells per edge")
    solid = np.ones((N, N, N), bool)
    boxes = []
    for lo, hi in (_MAZE_POCKETS if pockets is None else pockets):
        lo = np.rint(np.array(lo) * N).astype(int)
        hi = np.rint(np.array(hi) * N).astype(int)
        boxes.append((lo, hi))
        solid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = False
    for i, (lo, hi) in enumerate(boxes):              # separation and margins (guards)
        open_ = (lo == 0) | (hi == N)                  # the axis along which the pocket opens
        if (open_.sum() != 1 or ((lo == 0) & (hi == N)).any()
                or ((lo < 1) & ~open_).any() or ((hi > N - 1) & ~open_).any()):
            raise ValueError("maze pocket touches a cube edge or goes through at this resolution")
        for lo2, hi2 in boxes[i + 1:]:
            if ((lo - 1 < hi2) & (lo2 < hi + 1)).all():
                raise ValueError("maze pockets touch at this resolution")
    pad = np.zeros((N + 2, N + 2, N + 2), bool)
    pad[1:-1, 1:-1, 1:-1] = solid
    M = N + 1
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        eb, ec = np.eye(3, dtype=np.int64)[b], np.eye(3, dtype=np.int64)[c]
        for s in (1, -1):
            nb = np.roll(pad, -s, axis=a)[1:-1, 1:-1, 1:-1]
            idx = np.argwhere(solid & ~nb)
            if s == 1:
                idx[:, a] += 1
            corners = np.stack([idx, idx + eb, idx + eb + ec, idx + ec], 1)  # CCW about +a
            if s == -1:
                corners = corners[:, ::-1]
            quads.append(corners)
    Q = np.concatenate(quads)
    lin = (Q[..., 0] * M + Q[..., 1]) * M + Q[..., 2]
    used, inv = np.unique(lin, return_inverse=True)
    inv = inv.reshape(lin.shape)
    G = np.stack([used // (M * M), (used // M) % M, used % M], 1)
    V = G * (2.0 / N) - 1.0
    T = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]])
    return _finish(V, T)


_STAR_AXES = np.array([[1.0, 0.35, 0.35], [0.35, 1.0, 0.35], [0.35, 0.35, 1.0]])


def _ellipsoid_r(D, axes):
    """Distance from the centre along unit directions D (n,3) to each ellipsoid: (n, k)."""
    return 1.0 / np.sqrt(((D[:, None, :] / axes[None]) ** 2).sum(-1))


def star(subdivisions=3, semi_axes=(1.0, 0.35), snap_creases=True):
    """Union of three perpendicular elongated ellipsoids sharing the centre (paper's third
    domain, Fig. 6): a 3-D jack with arms along X, Y and Z (semi-axes 1 and 0.35).

    The union is star-shaped about the centre, so it is an icosphere (``icosphere``
    subdivisions) with every vertex moved radially to r(d) = max_i of the ray-ellipsoid
    distances. With snap_creases, before that, the direction of a vertex next to a crease
    (an edge whose ends lie on different ellipsoids) is slid along that edge onto the crease
    (at most half the edge), so the concave creases are followed by a line of vertices
    instead of a zigzag; moves that would flip or squash a triangle on the sphere are undone.
    Coarse (default) 3: 642 V / 1280 F; fine 6: 40962 V / 81920 F.
    """
    long_, short = float(semi_axes[0]), float(semi_axes[1])
    axes = np.full((3, 3), short)
    np.fill_diagonal(axes, long_)
    V0, T = icosphere(subdivisions)
    D = V0.copy()
    if snap_creases:
        D = _snap_creases(D, T, axes)
    r = _ellipsoid_r(D, axes).max(1)
    return _finish(D * r[:, None], T)


def _snap_creases(D0, T, axes, passes=2):
    E = _unique_edges(T)
    D = D0.copy()
    moved = np.zeros(D.shape[0], bool)

    def det(X):
        return np.einsum("ij,ij->i", X[T[:, 0]], np.cross(X[T[:, 1]], X[T[:, 2]]))

    det0 = det(D0)
    for _ in range(passes):
        R = _ellipsoid_r(D, axes)
        rmax = R.max(1, keepdims=True)
        on = R >= rmax * (1 - 1e-9)                       # ellipsoids a vertex lies on
        a, b = E[:, 0], E[:, 1]
        cross = ~(on[a] & on[b]).any(1)
        a, b = a[cross], b[cross]
        i, j = R[a].argmax(1), R[b].argmax(1)
        lo, hi = np.zeros(a.size), np.ones(a.size)
        Da, Db = D[a], D[b]
        rows = np.arange(a.size)
        for _ in range(40):                               # bisection for r_i = r_j on the edge
            t = 0.5 * (lo + hi)
            Rt = _ellipsoid_r(_normalize((1 - t)[:, None] * Da + t[:, None] * Db), axes)
            pos = Rt[rows, i] >= Rt[rows, j]
            lo = np.where(pos, t, lo)
            hi = np.where(pos, hi, t)
        t = 0.5 * (lo + hi)
        target = _normalize((1 - t)[:, None] * Da + t[:, None] * Db)
        mover = np.where(t <= 0.5, a, b)
        dist = np.minimum(t, 1 - t)
        ok = ~moved[mover]
        mover, dist, target = mover[ok], dist[ok], target[ok]
        order = np.lexsort((dist, mover))                 # nearest crease point per vertex
        mover, target = mover[order], target[order]
        first = np.unique(mover, return_index=True)[1]
        mv, tg = mover[first], target[first]
        Dn = D.copy()
        Dn[mv] = tg
        for _ in range(50):                               # undo moves that spoil triangles
            bad = det(Dn) <= 0.2 * det0
            if not bad.any():
                break
            vs = np.unique(T[bad])
            Dn[vs] = D[vs]
        moved[mv] = True
        moved &= (Dn != D0).any(1)
        D = Dn
    return D


PAPER_DOMAINS = {"revolution": revolution, "maze": maze, "star": star}


# ----------------------------------------------------------------------------- non-star shapes

def c_tube(n_around=16, n_along=48, radius=0.3, bend_radius=1.0):
    """C-shaped tube: a circle of `radius` swept along a 3/4 circle of `bend_radius` in the XY
    plane (from +X round to -Y), closed with hemispherical caps (each n_around/4 - 1 rings and
    a pole). Not star-shaped. n_along rings on the arc.
    Coarse (default) 16x48: 866 V / 1728 F; fine 128x320: 48898 V / 97792 F.
    """
    t = 1.5 * np.pi * np.linspace(0.0, 1.0, int(n_along))
    z = np.zeros_like(t)
    C = bend_radius * np.stack([np.cos(t), np.sin(t), z], 1)
    Tg = np.stack([-np.sin(t), np.cos(t), z], 1)
    N = -np.stack([np.cos(t), np.sin(t), z], 1)
    B = np.cross(Tg, N)
    return _sweep(C, Tg, N, B, radius, int(n_around))


def _smax(a, b, k):
    h = np.clip(0.5 + 0.5 * (a - b) / k, 0.0, 1.0)
    return b + (a - b) * h + k * h * (1 - h)


def dumbbell(n_around=32, n_profile=40, ball_radius=0.5, neck_radius=0.12, gap=0.4):
    """Two balls of ball_radius joined by a thin neck (neck_radius, length ~gap), as a surface
    of revolution about Y (the profile is a smooth max of the two circles and the neck).
    Not star-shaped for a thin neck. n_profile rings at uniform arc length, a pole at each end.
    Coarse (default) 32x40: 1282 V / 2560 F; fine 192x240: 46082 V / 92160 F.
    """
    R, c = ball_radius, ball_radius + 0.5 * gap
    y = np.linspace(-(c + R), c + R, 40001)
    s1 = np.sqrt(np.clip(R * R - (y + c) ** 2, 0, None))
    s2 = np.sqrt(np.clip(R * R - (y - c) ** 2, 0, None))
    balls = np.maximum(s1, s2)                       # the balls do not overlap
    r = np.where(np.abs(y) < c, _smax(balls, neck_radius, 0.6 * neck_radius), balls)
    return _revolve(np.stack([r, y], 1), int(n_around), int(n_profile))


def helix(n_around=12, n_along=72, turns=1.5, radius=0.22, coil_radius=0.8, pitch=0.9):
    """Tube of `radius` swept along a helix about Y (coil_radius, `pitch` per turn, `turns`
    turns, centred on the origin), with hemispherical end caps; Frenet frames (exact for a
    helix). Not star-shaped. n_along rings along the helix.
    Coarse (default) 12x72: 914 V / 1824 F; fine 96x480: 50498 V / 100992 F.
    """
    t = 2 * np.pi * turns * np.linspace(0.0, 1.0, int(n_along))
    cz = pitch / (2 * np.pi)
    yc = cz * t - 0.5 * cz * t[-1]
    C = np.stack([coil_radius * np.cos(t), yc, coil_radius * np.sin(t)], 1)
    Tg = _normalize(np.stack([-coil_radius * np.sin(t), np.full_like(t, cz),
                              coil_radius * np.cos(t)], 1))
    N = -np.stack([np.cos(t), np.zeros_like(t), np.sin(t)], 1)
    B = np.cross(Tg, N)
    return _sweep(C, Tg, N, B, radius, int(n_around))


# ----------------------------------------------------------------------------- registry

def maze7(resolution=12):
    """The paper-style maze: a cube with seven blind holes on five faces (see maze)."""
    return maze(resolution, _MAZE7_POCKETS)


DOMAINS = {"icosphere": icosphere, **PAPER_DOMAINS, "maze7": maze7,
           "c_tube": c_tube, "dumbbell": dumbbell, "helix": helix}

COARSE = {"icosphere": dict(subdivisions=3), "revolution": dict(n_around=48, n_profile=40),
          "maze": dict(resolution=12), "maze7": dict(resolution=12), "star": dict(subdivisions=3),
          "c_tube": dict(n_around=16, n_along=48), "dumbbell": dict(n_around=32, n_profile=40),
          "helix": dict(n_around=12, n_along=72)}

FINE = {"icosphere": dict(subdivisions=6), "revolution": dict(n_around=256, n_profile=196),
        "maze": dict(resolution=72), "maze7": dict(resolution=72), "star": dict(subdivisions=6),
        "c_tube": dict(n_around=128, n_along=320), "dumbbell": dict(n_around=192, n_profile=240),
        "helix": dict(n_around=96, n_along=480)}


def domain(name, fine=False):
    """Build a named domain (a key of DOMAINS, e.g. of PAPER_DOMAINS) at its coarse or fine size."""
    if name not in DOMAINS:
        raise KeyError(f"unknown domain {name!r}; choose from {sorted(DOMAINS)}")
    return DOMAINS[name](**(FINE if fine else COARSE)[name])


if __name__ == "__main__":
    for nm in DOMAINS:
        (Vc, Tc), (Vf, Tf) = domain(nm), domain(nm, fine=True)
        print(f"{nm:11s} coarse {Vc.shape[0]:6d} V {Tc.shape[0]:6d} F   "
              f"fine {Vf.shape[0]:6d} V {Tf.shape[0]:6d} F")
