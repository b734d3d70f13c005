"""Inside mapping: solid -> ball, and path planning through it (paper, Sec. 3 and its
path-planning application, Fig. 4).

Pipeline: surface map (Sec. 2) -> fTetWild tets (cached by input and options: fTetWild is not
deterministic) -> transfer the surface map onto the tet boundary (nearest point on the input
surface, barycentric sphere position, renormalized); where a crushed surface map folds the
transferred triangles (thin limbs), unfold them by untangling the cones (centre, triangle) on
the sphere (unfold_sphere) -> truss FE interior (the paper) -> if any tet is inverted or flatter
than MIN_VOLUME_RATIO, one repair (repair_interior; core.volume): Garanzha untangling, local to
the bad tets, with the boundary vertices near them sliding on the sphere where it stalls, then
a flip-free barrier polish with sliding near the flattest tets, all within the time budget ->
point queries, and straight-line paths in the ball mapped back into the domain, raw (piecewise
linear) and smoothed (a spline checked to stay inside). The ball's boundary then departs from
the transferred surface map where it slid: report['boundary_slide'] says how far.
"""
import time
import warnings
from dataclasses import dataclass, field
import numpy as np
import scipy.sparse as sp

from . import tetrahedra as tt
from .quality import chord_orientation
from .queries import SurfaceLocator, TetLocator, winding_number
from .truss import truss_map
from . import volume
from .volume import TimeBudgetExceeded, hyperelastic_map, rest_energy, untangle

INTERIOR_MODES = ("auto", "truss", "hyperelastic")
MIN_VOLUME_RATIO = 1e-3     # issue 10: no tet flatter than this share of its rest volume
LOCAL_RINGS = 3      # the repair moves the vertices this many tet-rings around the bad tets
POLISH_BELOW = 0.05  # the polish works around the tets flatter than this volume ratio
POLISH_TOL = 1e-3    # with no tet below MIN_VOLUME_RATIO, polish until the energy falls by less
                    # than this share per step (maze7: 1e-6 took 10 steps, the last 7 left the
                    # min and p5 volume ratio unchanged)
STALL = 10         # unfolding: its trust region lets the fold count rise for a while first


@dataclass
class Path:
    """A planned path. `points` is the path to follow: the smooth path by default, else the raw
    one. The raw path is the image of the straight ball segment under the piecewise-linear map:
    its curvature spikes where it crosses tet faces. The smooth path is a cubic spline fitted
    to it (knots about two tet edges apart), checked to stay inside, blended back towards the
    raw path where it would not, and sampled at equal arc length (a follower moves evenly)."""
    points: np.ndarray        # (s,3) in the domain, points[0] == start, points[-1] == end
    ball_points: np.ndarray   # (s,3) the straight (or inward-bent) segment in the ball (raw path)
    clearance: np.ndarray     # (s,) distance of `points` to the input surface
    curvature: np.ndarray     # (s,) turning angle / mean adjacent segment length (0 at ends)
    length: float
    bend: float = 0.0         # inward bend applied in the ball (0 = straight segment)
    smooth: bool = False      # `points` is the smooth path
    raw_points: np.ndarray = None      # the raw path (from_ball of ball_points)
    raw_clearance: np.ndarray = None
    raw_curvature: np.ndarray = None
    raw_length: float = 0.0
    smooth_fallback: float = 0.0       # fraction of the smooth path blended back towards raw

    @property
    def max_curvature(self):
        return float(np.max(self.curvature))

    @property
    def raw_max_curvature(self):
        return float(np.max(self.raw_curvature))


def polyline_curvature(P):
    """Discrete curvature of a polyline: turning angle / mean adjacent segment length (0 at the
    two ends). Returns (curvature, total length)."""
    d = np.diff(P, axis=0)
    seglen = np.linalg.norm(d, axis=1)
    curv = np.zeros(P.shape[0])
    if P.shape[0] > 2:
        u = d / np.maximum(seglen, 1e-300)[:, None]
        cosang = np.clip(np.einsum("ij,ij->i", u[:-1], u[1:]), -1.0, 1.0)
        curv[1:-1] = np.arccos(cosang) / np.maximum(0.5 * (seglen[:-1] + seglen[1:]), 1e-300)
    return curv, float(seglen.sum())


def _arclength(P):
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    return s / max(s[-1], 1e-300)


def _resample(P, u, t):
    """Points of the polyline P (parameter u, increasing) at parameters t (linear)."""
    return np.stack([np.interp(t, u, P[:, k]) for k in range(3)], axis=1)


def smooth_polyline(P, spacing, samples):
    """Least-squares cubic B-spline through the polyline P with interior knots `spacing` apart in
    arc length (clamped ends, ends pinned exactly by a linear correction), sampled at `samples`
    points of equal arc length. Returns (samples,3)."""
    from scipy.interpolate import make_lsq_spline
    u = _arclength(P)
    L = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
    m = int(np.clip(np.floor(L / max(spacing, 1e-300)) - 1, 0, max(0, P.shape[0] // 3 - 4)))
    inner = np.linspace(0.0, 1.0, m + 2)[1:-1]
    knots = np.concatenate([[0.0] * 4, inner, [1.0] * 4])
    w = np.ones(P.shape[0]); w[[0, -1]] = 1e3
    spl = make_lsq_spline(u, P, knots, k=3, w=w)
    t = np.linspace(0.0, 1.0, 8 * samples)
    Q = spl(t)
    Q += (1.0 - t)[:, None] * (P[0] - Q[0]) + t[:, None] * (P[-1] - Q[-1])
    return _resample(Q, _arclength(Q), np.linspace(0.0, 1.0, samples))


@dataclass
class DomainMap:
    surface: object
    tet_vertices: np.ndarray
    tets: np.ndarray
    ball: np.ndarray
    boundary: np.ndarray      # (k,) bool, tet vertices on the boundary (mapped onto the sphere)
    boundary_faces: np.ndarray
    report: dict = field(default_factory=dict)

    def __post_init__(self):
        self._src = None; self._dst = None; self._surf = None

    # locators are built lazily (and timed in map_domain) so constructing a DomainMap is cheap
    def _locators(self):
        if self._src is None:
            self._src = TetLocator(self.tet_vertices, self.tets)
            self._dst = TetLocator(self.ball, self.tets)
        return self._src, self._dst

    def _surface_locator(self):
        if self._surf is None:
            self._surf = SurfaceLocator(self.surface.vertices, self.surface.triangles)
        return self._surf

    def to_ball(self, points):
        P = np.asarray(points, np.float64).reshape(-1, 3)
        return self._locators()[0].barycentric_map(P, self.ball)[0]

    def from_ball(self, points):
        Q = np.asarray(points, np.float64).reshape(-1, 3)
        return self._locators()[1].barycentric_map(Q, self.tet_vertices)[0]

    def clearance(self, points):
        return self._surface_locator().distance(np.asarray(points, np.float64).reshape(-1, 3))

    def _inside(self, P):
        """Samples strictly inside the user's surface (clearance > 0 and winding number > 1/2)."""
        V, T = self.surface.vertices, self.surface.triangles
        clr = self.clearance(P)
        return (clr > 0) & (winding_number(P, V, T) > 0.5), clr

    def plan_path(self, start, end, samples=200, smooth=True):
        """Path from start to end through the domain (paper, Fig. 4): the image of the straight
        ball segment between their images (bent towards the centre where the chord leaves the
        inscribed polyhedron). smooth=True (default) makes `points` the smooth path; the raw
        path is always in raw_points / raw_clearance / raw_curvature."""
        start = np.asarray(start, np.float64).reshape(3)
        end = np.asarray(end, np.float64).reshape(3)
        samples = max(2, int(samples))
        ends = self.to_ball(np.stack([start, end]))
        for name, p, q in (("start", start, ends[0]), ("end", end, ends[1])):
            if not np.all(np.isfinite(q)):
                raise ValueError(f"path {name} point {p.tolist()} is outside the domain "
                                 "(not inside any tetrahedron of the solid)")
        a, b = ends
        c = self.surface.center
        t = np.linspace(0.0, 1.0, samples)
        seg = a + t[:, None] * (b - a)
        bump = np.sin(np.pi * t)[:, None]
        inner = slice(1, samples - 1)
        # The ball image is a polyhedron inscribed in the sphere, star-shaped about the centre
        # (no flipped boundary triangle), not convex: if the chord leaves it, bend the segment
        # towards the centre with a smooth sin bump (end points fixed) until every sample maps
        # back strictly inside the user's surface.
        for delta in (0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9):
            Q = c + (1.0 - delta * bump) * (seg - c)
            P = self.from_ball(Q)
            if not np.all(np.isfinite(P[1:-1])):
                continue
            P[0], P[-1] = start, end
            ok, clr = self._inside(P)
            if samples > 2 and not np.all(ok[inner]):
                continue
            break
        else:
            raise RuntimeError("could not find a path inside the domain between these points")
        Q[0], Q[-1] = a, b
        curv, length = polyline_curvature(P)
        path = Path(points=P, ball_points=Q, clearance=clr, curvature=curv, length=length,
                    bend=float(delta), raw_points=P, raw_clearance=clr, raw_curvature=curv,
                    raw_length=length)
        if smooth and samples > 3:
            self._smooth_path(path)
        return path

    def _smooth_path(self, path):
        """Spline the raw path (knots two mean tet edges apart); where a sample of the spline is
        not strictly inside, blend towards the raw path (same arc-length parameter) with a
        smooth weight around it, widening until every sample is inside."""
        P = path.raw_points
        s = P.shape[0]
        X, tt_ = self.tet_vertices, self.tets
        h = 2.0 * float(np.mean(np.linalg.norm(X[tt_[:, 0]] - X[tt_[:, 1]], axis=1)))
        S = smooth_polyline(P, h, s)
        R = _resample(P, _arclength(P), np.linspace(0.0, 1.0, s))   # raw at equal arc length
        u = np.linspace(0.0, 1.0, s)
        w = np.zeros(s)
        width = h / max(path.raw_length, 1e-300)
        for _ in range(8):
            C = S + w[:, None] * (R - S)
            C[0], C[-1] = P[0], P[-1]
            ok, clr = self._inside(C)
            ok[[0, -1]] = True
            if ok.all():
                break
            # raised-cosine bumps of weight 1 at the outside samples
            bad = u[~ok]
            dist = np.abs(u[:, None] - bad[None]).min(axis=1)
            w = np.maximum(w, np.where(dist < width, 0.5 * (1 + np.cos(np.pi * dist / width)), 0.0))
            w[~ok] = 1.0
            width *= 2.0
        else:
            return                    # keep the raw path as `points`
        curv, length = polyline_curvature(C)
        path.points, path.clearance, path.curvature, path.length = C, clr, curv, length
        path.smooth = True
        path.smooth_fallback = float(np.mean(w > 0))


def count_inverted(Y, tets):
    return int((tt.signed_volumes(Y, tets) <= 0).sum())


def _sphere_flips(S, F, c):
    return chord_orientation(S, F, c) <= 0


def _boundary_adjacency(F, n):
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    return ((A + A.T) > 0).astype(np.float64)


def _grow(A, mask, rings):
    for _ in range(rings):
        mask = mask | ((A @ mask.astype(np.float64)) > 0)
    return mask


def _greedy_moves(Y, elems, movable, A, project=None, rounds=60, seed=0):
    """Greedy clean-up of the few inversions Newton leaves where the map squeezes elements to
    ~1e-10 of their volume share (the untangling stalls there: with J ~ -1e-11 its Hessian
    spans ~30 orders of magnitude). elems are tets (positive = positive signed volume; cones
    (centre, triangle) stand for triangles on a sphere). A movable vertex of an inverted
    element tries, in order: the mean of its neighbours, then steps of 1, 0.3, 0.1, 0.03 and
    0.01 of its mean edge length along the sum of its inverted elements' volume gradients
    (off the plane they lie flat in); `project` maps a try back (e.g. onto the sphere). The
    first try that lowers the number of inverted elements around it is kept. Moves are made
    on an independent set (no two adjacent, so no element sees two moves), chosen by seeded
    random priorities; vectorised per round."""
    n = Y.shape[0]
    deg = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1)
    rng = np.random.default_rng(seed)
    ev = np.repeat(np.arange(len(elems)), 4); vv = elems.ravel()
    Ar, Ac = A.nonzero()
    for r in range(rounds):
        bad = tt.signed_volumes(Y, elems) <= 0
        if not bad.any():
            break
        cand = np.zeros(n, bool); cand[elems[bad].ravel()] = True
        if r % 2:                     # every other round, their neighbours too
            cand = _grow(A, cand, 1)
        cand &= movable
        pri = np.where(cand, rng.random(n) + 1.0, 0.0)
        nb_max = np.asarray(A.multiply(pri[None, :]).max(axis=1).todense()).ravel()
        win = np.flatnonzero(cand & (pri > nb_max))
        if win.size == 0:
            continue
        # volume gradient of each inverted element at each corner: minus its face's normal
        Fc = Y[elems[bad][:, tt._FACES]]                                  # (b,4,3,3)
        grad = -np.cross(Fc[:, :, 1] - Fc[:, :, 0], Fc[:, :, 2] - Fc[:, :, 0])
        G = np.zeros((n, 3))
        np.add.at(G, elems[bad].ravel(), grad.reshape(-1, 3))
        G = G[win] / np.maximum(np.linalg.norm(G[win], axis=1, keepdims=True), 1e-300)
        mean = (A @ Y) / deg[:, None]
        h = (np.bincount(Ar, np.linalg.norm(Y[Ar] - Y[Ac], axis=1), n) / deg)[win]
        old = np.bincount(vv, bad[ev], n)[win]
        done = np.zeros(win.size, bool)
        for t in [None, 1.0, 0.3, 0.1, 0.03, 0.01]:
            P = mean[win] if t is None else Y[win] + t * h[:, None] * G
            if project is not None:
                P = project(P)
            Y2 = Y.copy(); Y2[win] = P
            bad2 = tt.signed_volumes(Y2, elems) <= 0
            ok = ~done & (np.bincount(vv, bad2[ev], n)[win] < old)
            Y[win[ok]] = P[ok]
            done |= ok
    return Y


def unfold_sphere(S, F, X, c, R, bverts, *, deadline=None, ring=2, max_rounds=5):
    """Unfold the boundary triangles F that the transfer left flipped on the sphere (fTetWild's
    boundary projected onto a crushed surface map folds where a thin limb is squeezed into a
    tiny patch). Garanzha untangling of the cones (centre, triangle) (volume.cone_energy: a
    cone is positive iff its triangle is) over the flipped triangles and `ring` rings around
    them, the vertices there sliding on the sphere, the rest fixed; the ring doubles while
    flips remain. Only vertices near flips move. Returns S, moved count, info."""
    n = S.shape[0]
    A = _boundary_adjacency(F, n)
    Y = np.vstack([S, c])
    moved = np.zeros(n, bool)
    info = {"rounds": 0, "flipped": int(_sphere_flips(S, F, c).sum())}
    for _ in range(max_rounds):
        flip = _sphere_flips(Y[:n], F, c)
        if not flip.any():
            break
        region = np.zeros(n, bool); region[F[flip].ravel()] = True
        region = _grow(A, region, ring) & bverts
        faces = F[region[F].any(axis=1)]
        E = volume.cone_energy(X, faces, n, R, region)
        sph = volume.Sphere(np.concatenate([region, [False]]), c, R)
        Y, _ = untangle(E, Y, deadline=deadline, sphere=sph, stall=STALL)
        moved |= region & (np.linalg.norm(Y[:n] - S, axis=1) > 0)
        info["rounds"] += 1
        ring *= 2
    S1 = Y[:n]
    left = _sphere_flips(S1, F, c)
    info["flipped_after_untangle"] = int(left.sum())
    if left.any():
        Ac = sp.bmat([[A, None], [None, sp.csr_matrix((1, 1))]]).tocsr()
        Yc = _greedy_moves(np.vstack([S1, c]), volume._cones(F, n), np.append(bverts, False), Ac,
                           project=lambda P: c + R * (P - c) / np.linalg.norm(P - c, axis=1,
                                                                              keepdims=True))
        moved |= np.linalg.norm(Yc[:n] - S1, axis=1) > 0
        S1 = Yc[:n]
    info["flipped_after"] = int(_sphere_flips(S1, F, c).sum())
    return S1, int(moved.sum()), info


def _tri_quality(S, F):
    """4 sqrt(3) area / sum of squared edge lengths: 1 for equilateral, 0 for degenerate."""
    a, b, d = S[F[:, 0]], S[F[:, 1]], S[F[:, 2]]
    A = 0.5 * np.linalg.norm(np.cross(b - a, d - a), axis=1)
    L2 = ((b - a) ** 2).sum(1) + ((d - b) ** 2).sum(1) + ((a - d) ** 2).sum(1)
    return 4.0 * np.sqrt(3.0) * A / np.maximum(L2, 1e-300)


def improve_sphere_slivers(S, F, c, R, bverts, q_min=0.15, rounds=30, max_move=0.02):
    """Tangential smoothing of the boundary triangulation on the sphere where the transferred
    triangles are slivers (quality < q_min). Why: a tet on a sliver boundary triangle must keep
    its free vertex on the inner side of that triangle's plane, and the plane of three almost
    collinear points on the sphere cuts deep into the ball at an arbitrary tilt; together with
    the neighbouring constraints there may be no valid position at all (oblong.off: one tet
    left inverted, its boundary face had aspect ~370 on the sphere). A vertex of a sliver moves
    to the renormalized mean of its neighbours only if that raises the minimum quality of its
    triangles and flips none, and stays within max_move * R of its transferred position, so the
    ball's boundary keeps following the surface map (vertices that break this are reverted).
    Returns S, moved count, max displacement / R."""
    n = S.shape[0]
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1)
    vt = np.repeat(np.arange(len(F)), 3); vv = F.ravel()
    S0 = S.copy()
    moved = np.zeros(n, bool)
    for _ in range(rounds):
        q = _tri_quality(S, F)
        bad = q < q_min
        if not bad.any():
            break
        cand = np.zeros(n, bool); cand[F[bad].ravel()] = True; cand &= bverts
        before = np.full(n, np.inf); np.minimum.at(before, vv, q[vt])
        m = (A @ S) / deg[:, None] - c
        Snew = S.copy()
        Snew[cand] = c + R * m[cand] / np.linalg.norm(m[cand], axis=1, keepdims=True)
        for _ in range(20):
            q2 = _tri_quality(Snew, F)
            fl = _sphere_flips(Snew, F, c)
            q2 = np.where(fl, -1.0, q2)
            after = np.full(n, np.inf); np.minimum.at(after, vv, q2[vt])
            # a vertex is rejected when a triangle around it got worse below q_min or flipped
            worse = np.zeros(n, bool)
            tri_bad = (q2 < np.minimum(q, q_min)) | fl
            worse[F[tri_bad].ravel()] = True
            rej = cand & (worse | (np.linalg.norm(Snew - S0, axis=1) > max_move * R))
            if not rej.any():
                break
            Snew[rej] = S[rej]; cand &= ~rej
        if not cand.any():
            break
        moved |= cand
        S = Snew
    disp = float(np.linalg.norm(S - S0, axis=1).max() / R) if moved.any() else 0.0
    return S, int(moved.sum()), disp


def transfer_boundary(surface, X, bverts):
    """Sphere position of each tet boundary vertex: nearest point on the user's surface, the
    barycentric combination of that triangle's sphere positions, renormalized onto the sphere."""
    loc = SurfaceLocator(surface.vertices, surface.triangles)
    dist, tri, _, bary = loc.query(X[bverts])
    S3 = surface.sphere[surface.triangles[tri]]                 # (b,3,3)
    p = np.einsum("ij,ijk->ik", bary, S3) - surface.center
    nrm = np.linalg.norm(p, axis=1, keepdims=True)
    return surface.center + surface.radius * p / nrm, dist


def volume_ratio_stats(X, Y, tets):
    r = _ratios(X, Y, tets)
    return float(r.min()), float(np.percentile(r, 5))


def refine_around(X, tets, boundary, Y, ring=1):
    """Local refinement for over-constrained inverted tets (too few free vertices around them
    to satisfy every adjacent tet against the fixed boundary): split every edge with a free end
    among the tets within `ring` tet-neighbourhoods of the inverted ones at its midpoint, in the
    rest mesh and in the current ball configuration alike (the halves add up to the whole, so
    the split itself inverts nothing new). Returns X, tets, boundary, Y, new vertex count."""
    n = X.shape[0]
    region = _near(tets, tt.signed_volumes(Y, tets) <= 0, ring, n)
    E = tt.edges_of(tets[region[tets].any(axis=1)])
    E = E[region[E[:, 0]] & region[E[:, 1]] & ~(boundary[E[:, 0]] & boundary[E[:, 1]])]
    tets, ends = tt.split_edges(tets, n, E)
    X = np.vstack([X, 0.5 * (X[ends[:, 0]] + X[ends[:, 1]])])
    Y = np.vstack([Y, 0.5 * (Y[ends[:, 0]] + Y[ends[:, 1]])])
    boundary = np.concatenate([boundary, np.zeros(len(ends), bool)])
    return X, tets, boundary, Y, int(len(ends))


def _near(tets, bad, rings, n=None):
    """Vertices (mask of n, default: those the tets use) of the tets `bad` and of `rings`
    vertex-rings of tets around them."""
    v = np.zeros(tets.max() + 1 if n is None else n, bool); v[tets[bad].ravel()] = True
    for _ in range(rings):
        v[tets[v[tets].any(axis=1)].ravel()] = True
    return v


def _ratios(X, Y, tets):
    """Volume ratio per tet, normalised: 1 = uniform scaling everywhere."""
    v0 = tt.signed_volumes(X, tets); v1 = tt.signed_volumes(Y, tets)
    return (v1 / v0) / (v1.sum() / v0.sum())


KERNEL_MAX = 50     # kernel moves for at most this many tets left inverted


def kernel_moves(Y, tets, movable, max_tets=KERNEL_MAX, rounds=6):
    """Move each movable vertex of the few tets left inverted to the Chebyshev centre of the
    kernel of its star, when that is non-empty: the point farthest from the planes of the
    faces opposite it, by a linear program, so every tet at it becomes positive (Freitag and
    Plassmann, "Local optimization-based untangling algorithms for 3D meshes", 2001). The
    untangling leaves a few tets where its regularized minimum sits at J ~ -1.6 eps, at the
    eps floor (measured: the noisy sphere's last inverted tet, cleared; an octopus's 2 -> 1).
    A move only changes the tets at that vertex and makes them all positive, so the inverted
    count never rises; vertices are taken one at a time (each LP sees the moves before it),
    odd rounds also centring the vertices around them. Returns Y and the vertices moved."""
    from scipy.optimize import linprog
    bad = tt.signed_volumes(Y, tets) <= 0
    if not bad.any() or bad.sum() > max_tets:
        return Y, 0
    Y = Y.copy()
    moved = 0
    for r in range(rounds):
        bad = tt.signed_volumes(Y, tets) <= 0
        if not bad.any():
            break
        # odd rounds: also centre the vertices around them, which opens their kernels
        cand = _near(tets, bad, r % 2)
        for v in np.flatnonzero(cand & movable):
            moved += _centre_in_kernel(Y, tets, v, linprog)
    return Y, moved


def _centre_in_kernel(Y, tets, v, linprog):
    """kernel_moves for one vertex, in place; 1 if it moved. It moves only when the centre's
    margin is more than twice the star's current one (a move must pay)."""
    st = tets[(tets == v).any(axis=1)]
    slot = st == v
    # the signed volume of each star tet is affine in v's position p: h + g . p
    Q = np.repeat(Y[st][None], 4, axis=0)                                # (4,s,4,3)
    for k in range(4):
        Q[k][slot] = 0.0 if k == 0 else np.eye(3)[k - 1]
    vols = tt.signed_volumes(Q.reshape(-1, 3), np.arange(4 * st.size).reshape(-1, 4)).reshape(4, -1)
    h, g = vols[0], (vols[1:] - vols[0]).T                               # (s,), (s,3)
    nrm = np.linalg.norm(g, axis=1)
    d = (h + g @ Y[v]) / nrm        # signed distance of v to each opposite face's plane
    # maximise the margin m over p = Y[v] + L q (L: the star's size; in these units the
    # distances are far above the LP's tolerances): ghat . q + d / L >= m
    L = float(np.linalg.norm(Y[st.ravel()] - Y[v], axis=1).max())
    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]),
                  A_ub=np.hstack([-g / nrm[:, None], np.ones((len(st), 1))]), b_ub=d / L,
                  bounds=[(None, None)] * 3 + [(None, 1.0)], method="highs")
    if res.status != 0 or res.x[3] <= 0 or res.x[3] * L <= 2.0 * max(d.min(), 0.0):
        return 0
    p = Y[v] + L * res.x[:3]
    if (h + g @ p).min() <= 0:          # checked, not trusted to the LP's tolerances
        return 0
    Y[v] = p
    return 1


def rescaled_untangle(X, tets, boundary, Y, *, deadline=None, rings=(1, 2, 3)):
    """Untangle the few tets left inverted once more, with the rest shapes of their neighbourhood
    (`rings` tet-rings, boundary fixed) scaled to the volume that neighbourhood has now in Y
    instead of the whole ball's. Under a crushed stretch of the surface map the tets around
    are ~1e-3 of their share, so with the global scale J ~ 1e-3 there and the eps floor of the
    untangle is of the same order: it stalls at J ~ -eps (measured: 3 of ~10 coarse maze7
    draws ended with one tet at J ~ -1e-9 that kernel moves, a lower eps, sliding and
    refinement did not clear; rescaled, the 1-ring solve clears it in 30 ms). A result is
    kept only when fewer tets are inverted. Returns Y and the number of solves kept."""
    kept = 0
    for r in rings:
        bad = tt.signed_volumes(Y, tets) <= 0
        if not bad.any() or bad.sum() > KERNEL_MAX:
            break
        free = _near(tets, bad, r) & ~boundary
        sub = tets[free[tets].any(axis=1)]
        have, rest = tt.signed_volumes(Y, sub).sum(), tt.signed_volumes(X, sub).sum()
        if not free.any() or have <= 0:
            continue
        E = volume.BarrierEnergy(X * np.cbrt(have / rest), sub, free)
        Yn, _ = untangle(E, Y, deadline=deadline)
        if count_inverted(Yn, tets) < bad.sum():
            Y, kept = Yn, kept + 1
    return Y, kept


def _edge_link(tets, a, b):
    """Ring of tets around the edge (a, b) and its link as a closed vertex cycle (None when the
    edge is on the boundary: its link is a path)."""
    ring = np.flatnonzero((tets == a).any(axis=1) & (tets == b).any(axis=1))
    pairs = [[int(v) for v in tets[i] if v != a and v != b] for i in ring]
    cyc, left = list(pairs[0]), pairs[1:]
    while left:
        nxt = [p for p in left if cyc[-1] in p]
        if not nxt:
            return ring, None
        left.remove(nxt[0])
        cyc.append(nxt[0][1] if nxt[0][0] == cyc[-1] else nxt[0][0])
    return ring, (cyc[:-1] if cyc[-1] == cyc[0] else None)


def remove_edges(X, tets, Y, max_tets=KERNEL_MAX, max_ring=7):
    """Edge removal (Shewchuk, "Two discrete optimization algorithms for the topological
    improvement of tetrahedral meshes", 2002) at the few tets left inverted: an interior edge
    (a, b) of an inverted tet is replaced by a fan triangulation of its link polygon, each
    triangle coned to a and to b, when every new tet is positive in the rest mesh X and in Y
    and the new tets fill the old ones' volume in X. The faces on the cluster's outside, and so
    the boundary, are unchanged. For a tet flattened between fixed neighbours no vertex move
    can help (measured: a coarse maze7 draw whose last inverted tet sits in a ring of 4 tets
    all at J ~ 1e-8 around one edge; a 4-4 flip made all positive). Returns tets, flips."""
    flips = 0
    for _ in range(max_tets):
        bad = np.flatnonzero(tt.signed_volumes(Y, tets) <= 0)
        if bad.size == 0 or bad.size > max_tets:
            break
        best = None
        for t in bad:
            for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
                a, b = int(tets[t, a]), int(tets[t, b])
                ring, cyc = _edge_link(tets, a, b)
                if cyc is None or len(cyc) > max_ring:
                    continue
                k = len(cyc)
                near = tets[np.isin(tets, cyc).any(axis=1)]
                for j in range(k):
                    diag = [cyc[(j + i) % k] for i in range(2, k - 1)]
                    # a diagonal that is already an edge would make a tet twice
                    if any(((near == cyc[j]).any(axis=1) & (near == d).any(axis=1)).any() for d in diag):
                        continue
                    tri = np.array([(cyc[j], cyc[(j + i) % k], cyc[(j + i + 1) % k]) for i in range(1, k - 1)])
                    new = np.concatenate([np.c_[np.full(len(tri), a), tri], np.c_[np.full(len(tri), b), tri]])
                    vx = tt.signed_volumes(X, new)
                    new[vx < 0] = new[vx < 0][:, [1, 0, 2, 3]]
                    vx, vy = tt.signed_volumes(X, new), tt.signed_volumes(Y, new)
                    v_old = tt.signed_volumes(X, tets[ring]).sum()
                    if vx.min() <= 1e-9 * v_old or vy.min() <= 0 or abs(vx.sum() - v_old) > 1e-9 * v_old:
                        continue
                    if best is None or vy.min() > best[0]:
                        best = (vy.min(), ring, new)
        if best is None:
            break
        keep = np.ones(len(tets), bool); keep[best[1]] = False
        tets = np.concatenate([tets[keep], best[2]])
        flips += 1
    return tets, flips


def repair_interior(X, tets, boundary, Y, *, sphere=None, deadline=None, progress=None,
                    refinements=2, polish_iter=10, min_ratio=MIN_VOLUME_RATIO):
    """One repair of an interior map with inverted (or near-flat) tets.

    Untangle (core.volume.untangle) with the boundary where Y has it. With sphere=(c, R,
    boundary faces), the boundary is on that sphere: where the untangle stalls, the boundary
    vertices near the tets still inverted slide on the sphere (volume.Sphere, no boundary
    triangle may flip) and it goes on; without, it refines around them (refine_around). After
    each pass that leaves a few inverted, kernel_moves re-centres their free vertices. Then a
    flip-free barrier polish (volume.polish) while any tet's volume ratio is below min_ratio,
    sliding the boundary vertices near the flattest tets when on a sphere: with the boundary
    fixed at a crushed surface map a tet under a triangle of 1e-9 of its area share cannot
    reach 1e-3 of its volume share. Returns X, tets, boundary, Y, info; info["slid_vertices"]
    counts the boundary vertices allowed to slide. Raises TimeBudgetExceeded past `deadline`."""
    t0 = time.perf_counter()
    info = {"method": "untangle the truss map (Garanzha et al. 2021), the boundary sliding on "
                      "the sphere where it stalls (else local refinement), barrier Newton polish"
                      + (" with the boundary sliding near the flattest tets" if sphere else ""),
            "passes": 0, "rounds": 0, "newton_steps": 0, "refinements": 0, "new_vertices": 0,
            "slid_vertices": 0, "untangled": True}
    slid = np.zeros(X.shape[0], bool)
    eps, ring, rings = None, 1, LOCAL_RINGS

    def energy(slide, free):
        """Energy, the sphere (None: boundary fixed) and the configuration it works on."""
        if not slide.any():
            return rest_energy(X, tets, boundary, Y, free), None, Y
        c, R, faces = sphere
        E = volume.sliding_energy(X, tets, boundary, Y, slide, R, faces, free)
        return E, volume.Sphere(np.concatenate([slide, [False]]), c, R), np.vstack([Y, c])

    def flipped():
        return np.zeros(0, bool) if sphere is None else _sphere_flips(Y, sphere[2], sphere[0])

    if flipped().any():                # folds the unfolding left: slide those from the start
        slid[sphere[2][flipped()].ravel()] = True
    while count_inverted(Y, tets) > 0 or flipped().any():
        if sphere is not None and info["rounds"] > 0:
            slid |= _near(tets, tt.signed_volumes(Y, tets) <= 0, 2 * ring) & boundary
            slid[sphere[2][flipped()].ravel()] = True
        # a local solve: only the vertices within `rings` tet-rings of the inverted tets move
        # (the noisy sphere: 1.3 s per Newton step over all its 59k tets)
        free = _near(tets, tt.signed_volumes(Y, tets) <= 0, rings)
        E, sph, Yw = energy(slid, free)
        try:
            Yw, u = untangle(E, Yw, eps=eps, deadline=deadline, progress=progress, sphere=sph,
                             n_tets=len(tets))
        except TimeBudgetExceeded as e:
            raise TimeBudgetExceeded(
                f"{e} in pass {info['passes'] + 1} of the repair ({info['rounds']} rounds, "
                f"{info['newton_steps']} Newton steps before it; {int(slid.sum())} boundary "
                "vertices sliding)") from None
        info["passes"] += 1
        Y = Yw[:X.shape[0]]
        info["rounds"] += u["rounds"]; info["newton_steps"] += u["newton_steps"]
        info["untangled"] = u["untangled"]
        eps = u["eps"]
        if not u["untangled"]:
            Y, nk = kernel_moves(Y, tets, ~boundary)
            info["kernel_moves"] = info.get("kernel_moves", 0) + nk
            if nk and count_inverted(Y, tets) == 0 and not flipped().any():
                info["untangled"] = True
        if info["untangled"]:
            break
        rings *= 2
        if sphere is not None:
            if sph is not None:
                ring += 1
            if ring > 3:
                break
            continue
        # refinement is for a few over-constrained tets; when many stay inverted the boundary
        # itself leaves them no room
        if info["refinements"] >= refinements or u["inverted"] > max(50, 0.01 * tets.shape[0]):
            break
        X, tets, boundary, Y, nnew = refine_around(X, tets, boundary, Y, ring)
        if nnew == 0:
            break
        # one ring each time: a growing ring multiplied a 3k-tet maze to 58k tets
        info["refinements"] += 1; info["new_vertices"] += nnew
        slid = np.concatenate([slid, np.zeros(nnew, bool)])
    if not info["untangled"]:        # the last resort, once: a few tets at the eps floor
        Y, info["rescaled_untangles"] = rescaled_untangle(X, tets, boundary, Y, deadline=deadline)
        tets, info["edge_removals"] = remove_edges(X, tets, Y)
        info["untangled"] = bool(count_inverted(Y, tets) == 0 and not flipped().any())
    info["seconds_untangle"] = time.perf_counter() - t0
    if info["untangled"]:
        info["polish_iterations"] = 0
        r = _ratios(X, Y, tets)
        for _ in range(3):         # more polish while the worst tet is flatter than min_ratio
            if sphere is not None:
                slid |= _near(tets, r < min_ratio, 2) & boundary
            E, sph, Yw = energy(slid, _near(tets, r < POLISH_BELOW, LOCAL_RINGS))
            # the loose stop only once the worst tet is fine: the energy of a few flat tets
            # falls slowly while their ratio still climbs (a creature: 9.5e-4 with it)
            tol = POLISH_TOL if r.min() >= min_ratio else 1e-6
            Yw, steps = volume.polish(E, Yw, sph, iters=polish_iter, tol=tol, deadline=deadline)
            Y = Yw[:X.shape[0]]
            info["polish_iterations"] += steps
            r = _ratios(X, Y, tets)
            if r.min() >= min_ratio or (deadline is not None and time.perf_counter() > deadline):
                break
    info["slid_vertices"] = int(slid.sum())
    info["seconds"] = time.perf_counter() - t0
    return X, tets, boundary, Y, info


def map_interior(X, tets, boundary, targets, *, interior="auto", progress=None, report=None,
                 deadline=None, hyperelastic_options=None, sphere=None):
    """Interior map of a tet mesh given boundary targets (positions of np.flatnonzero(boundary)).
    Exposed for tests without fTetWild. The repair may refine the mesh locally, so it returns
    (X, tets, boundary, Y, report)."""
    if interior not in INTERIOR_MODES:
        raise ValueError(f"interior must be one of {INTERIOR_MODES}, got {interior!r}")
    rep = {} if report is None else report
    sec = rep.setdefault("seconds", {})
    targets = np.asarray(targets, np.float64)
    t0 = time.perf_counter()
    if progress: progress("truss", 0.0)
    Y_truss = truss_map(X, tets, boundary, targets)
    sec["truss"] = time.perf_counter() - t0
    rep["inverted_truss"] = count_inverted(Y_truss, tets)
    rep["min_volume_ratio_truss"] = volume_ratio_stats(X, Y_truss, tets)[0]
    Y = Y_truss
    sec["hyperelastic"] = 0.0
    rep["hyperelastic_used"] = False
    flips = 0 if sphere is None else int(_sphere_flips(Y_truss, sphere[2], sphere[0]).sum())
    if interior == "hyperelastic" or (interior == "auto" and (
            rep["inverted_truss"] > 0 or rep["min_volume_ratio_truss"] < MIN_VOLUME_RATIO
            or flips > 0)):
        t0 = time.perf_counter()
        if progress: progress("repair", 0.0)
        rep["hyperelastic_used"] = True
        info = {}
        if interior == "hyperelastic":
            # incremental loading from the identity (always valid), barrier Newton
            opts = dict(hyperelastic_options or {})
            Y, info = hyperelastic_map(X, tets, boundary, targets, progress=progress, **opts)
            info["method"] = "incremental loading from identity, barrier Newton"
            if not info["boundary_reached"]:
                Y = Y.copy(); Y[np.flatnonzero(boundary)] = targets
        if (count_inverted(Y, tets) > 0 or _ratios(X, Y, tets).min() < MIN_VOLUME_RATIO
                or (sphere is not None and _sphere_flips(Y, sphere[2], sphere[0]).any())):
            X, tets, boundary, Y, rinfo = repair_interior(X, tets, boundary, Y, sphere=sphere,
                                                          deadline=deadline, progress=progress)
            if interior == "hyperelastic":
                info["repair_after"] = rinfo
            else:
                info = rinfo
        rep["hyperelastic"] = info
        sec["hyperelastic"] = time.perf_counter() - t0
    rep["inverted_final"] = count_inverted(Y, tets)
    rep["min_volume_ratio"], rep["p5_volume_ratio"] = volume_ratio_stats(X, Y, tets)
    return X, tets, boundary, Y, rep


def map_domain(vertices, triangles, *, surface=None, tet_edge_length=0.05, interior="auto",
               stop_energy=10.0, num_opt_iter=80, coarsen=False, simplify=False, tet_envelope=3e-3,
               num_threads=1,
               time_budget=120.0, tet_cache_dir=None, progress=None, **surface_options):
    """Map the solid bounded by a closed genus-0 surface onto the ball.

    tet_edge_length: fTetWild ideal edge length relative to the bbox diagonal (edge_length_fac).
    0.05 (fTetWild's own default, ~bbox/20) gives a few thousand to ~20k tets: the interactive
    default; use 0.02-0.03 for finer interiors. stop_energy, num_opt_iter, coarsen, simplify,
    num_threads and tet_envelope (fTetWild's epsilon: how far, relative to the bbox diagonal,
    its boundary may stray from the surface) are passed to fTetWild; bench/domain.py measures
    them. The defaults differ from fTetWild's (simplify on, envelope 1e-3): thin limbs inside a
    1e-3 envelope gave 432k tets for a quadruped, and simplifying a flat-faced maze took 3x
    longer; the boundary is projected onto the user's surface anyway. fTetWild is not
    deterministic, so its tets are cached by input and options (in memory, and in
    tet_cache_dir if given): the same input gives the same tets and the same map.
    time_budget (seconds, None = unlimited) bounds the whole call: fTetWild cannot be
    interrupted, so it is checked after it, and the interior repair checks it every Newton
    step; when it runs out, TimeBudgetExceeded (a RuntimeError) says where and how far it got.
    Remaining keyword options go to map_surface.
    """
    if interior not in INTERIOR_MODES:
        raise ValueError(f"interior must be one of {INTERIOR_MODES}, got {interior!r}")
    if not tt.have_pytetwild():
        raise tt.TetrahedralizationUnavailable(
            "interior features (map_domain, plan_path) need pytetwild (fTetWild), which is not "
            "installed on this platform; the surface map (map_surface) still works")
    t_start = time.perf_counter()
    deadline = None if time_budget is None else t_start + float(time_budget)

    def over_budget(where, detail=""):
        return TimeBudgetExceeded(
            f"map_domain: the time budget of {float(time_budget):.0f} s ran out {where} "
            f"after {time.perf_counter() - t_start:.1f} s{detail}; give a larger time_budget or "
            "a coarser tet_edge_length")
    from .surface import map_surface
    rep = {"interior": interior, "seconds": {}}
    sec = rep["seconds"]

    def prog(stage, f):
        if progress is not None:
            progress(stage, float(f))

    t0 = time.perf_counter()
    if surface is None:
        prog("surface", 0.0)
        surface = map_surface(vertices, triangles, progress=progress, **surface_options)
    sec["surface"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    prog("tetrahedralize", 0.0)
    X, tets, cached = tt.tetrahedralize(
        surface.vertices, surface.triangles, edge_length=tet_edge_length, stop_energy=stop_energy,
        num_opt_iter=num_opt_iter, coarsen=coarsen, simplify=simplify, num_threads=num_threads,
        epsilon=tet_envelope, cache_dir=tet_cache_dir)
    rep["tets_from_cache"] = bool(cached)
    sec["tetrahedralize"] = time.perf_counter() - t0
    if deadline is not None and time.perf_counter() > deadline:
        raise over_budget("in tetrahedralization (fTetWild)", f" ({tets.shape[0]} tets)")
    rep["tets_fTetWild"] = int(tets.shape[0])

    t0 = time.perf_counter()
    prog("boundary transfer", 0.0)
    bF = tt.boundary_faces(tets)
    boundary = np.zeros(X.shape[0], bool); boundary[bF.ravel()] = True
    bidx = np.flatnonzero(boundary)
    S_b, dist = transfer_boundary(surface, X, bidx)
    S = np.zeros_like(X); S[bidx] = S_b
    bidx0, S_transfer = bidx, S_b.copy()
    rep["boundary_projection_max_distance"] = float(dist.max())
    c, R = surface.center, surface.radius
    flips = _sphere_flips(S, bF, c)
    rep["boundary_flipped_before_repair"] = int(flips.sum())
    moved = 0
    if flips.any():
        S, moved, rep["boundary_unfold"] = unfold_sphere(S, bF, X, c, R, boundary,
                                                         deadline=deadline)
    rep["boundary_repaired_vertices"] = moved
    rep["boundary_min_quality_before_smoothing"] = float(_tri_quality(S, bF).min())
    S, nsm, dsm = improve_sphere_slivers(S, bF, c, R, boundary)
    rep["boundary_smoothed_vertices"] = nsm
    rep["boundary_smoothing_max_displacement"] = dsm        # relative to the sphere radius
    rep["boundary_min_quality"] = float(_tri_quality(S, bF).min())
    rep["boundary_flipped_after_unfold"] = int(_sphere_flips(S, bF, c).sum())
    bedges = np.unique(np.sort(np.concatenate([bF[:, [0, 1]], bF[:, [1, 2]], bF[:, [2, 0]]]), axis=1), axis=0)
    X, tets, boundary, nsplit = tt.split_boundary_spanning_edges(X, tets, boundary, bedges)
    rep["split_edges"] = int(nsplit)
    bidx = np.flatnonzero(boundary)
    targets = S[bidx] if nsplit == 0 else np.vstack([S, np.zeros((X.shape[0] - S.shape[0], 3))])[bidx]
    sec["boundary_transfer"] = time.perf_counter() - t0

    rep["tets_without_free_vertex"] = int(boundary[tets].all(axis=1).sum())
    if deadline is not None and time.perf_counter() > deadline:
        raise over_budget("before the interior solve", f" ({tets.shape[0]} tets)")

    try:
        X, tets, boundary, Y, rep = map_interior(X, tets, boundary, targets, interior=interior,
                                                 progress=progress, report=rep, deadline=deadline,
                                                 sphere=(c, R, tt.boundary_faces(tets)))
    except TimeBudgetExceeded as e:
        raise over_budget("in the interior repair",
                          f" ({e}; the truss left {rep['inverted_truss']} inverted)") from None
    if rep["inverted_final"] > 0:
        msg = (f"map_domain: {rep['inverted_final']} of {tets.shape[0]} tets are still inverted "
               "in the ball; the map is NOT bijective there (report['valid'] is False). Try "
               "another tet_edge_length.")
        rep.setdefault("warnings", []).append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    # the ball's own boundary (the repair may slide it): on the sphere and fold-free
    rep["boundary_flipped"] = int(_sphere_flips(Y, tt.boundary_faces(tets), c).sum())
    rep["valid"] = bool(rep["inverted_final"] == 0 and rep["boundary_flipped"] == 0)
    rep["tets"] = int(tets.shape[0])
    rep["tet_vertices"] = int(X.shape[0])
    rep["boundary_vertices"] = int(boundary.sum())

    dm = DomainMap(surface=surface, tet_vertices=X, tets=tets, ball=Y, boundary=boundary,
                   boundary_faces=bF, report=rep)
    t0 = time.perf_counter()
    prog("queries", 0.0)
    dm._locators(); dm._surface_locator()
    sec["queries"] = time.perf_counter() - t0
    # how far the ball's boundary is from the transferred surface map (unfolding, sliver
    # smoothing, sliding): |ball - transferred| / R over the tet boundary vertices
    slide = np.linalg.norm(Y[bidx0] - S_transfer, axis=1) / R
    rep["boundary_slide"] = float(slide.max())
    rep["boundary_slide_p95"] = float(np.percentile(slide, 95))
    # how far the ball map of the user's surface is from the surface map: max |to_ball(v) -
    # sphere(v)| / R over the input vertices inside the tets (fTetWild's boundary strays from
    # the surface inside its envelope, so a vertex can sit in a tet whose other corners are
    # interior: a thin limb reaches deep into the ball and its surface points with it)
    # (on at most 2000 evenly strided vertices: the 12k of the octopus took 2.2 s, mostly
    # locating the ones just outside the tets)
    sv = np.arange(0, len(surface.vertices), max(1, len(surface.vertices) // 2000))
    Q = dm.to_ball(surface.vertices[sv])
    ok = np.all(np.isfinite(Q), axis=1)
    dev = np.linalg.norm(Q[ok] - surface.sphere[sv][ok], axis=1) / surface.radius
    rep["surface_map_deviation"] = float(dev.max()) if ok.any() else float("nan")
    rep["surface_map_deviation_p95"] = float(np.percentile(dev, 95)) if ok.any() else float("nan")
    prog("done", 1.0)
    return dm
