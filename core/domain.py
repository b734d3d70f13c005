"""Inside mapping: solid -> ball, and path planning through it (paper, Sec. 3 and its
path-planning application, Fig. 4).

Pipeline: surface map (Sec. 2) -> conforming TetGen tets, whose boundary is the user's surface
(core.tetrahedra) -> every boundary node fixed at its sphere-map position, the interior solved
by the truss FE model (the paper) and, where it inverts or flattens tets, the flip-free repair
(core.interior.fixed_interior): the ball map extends the surface map exactly -> point queries,
and straight-line paths in the ball mapped back into the domain, raw (piecewise linear) and
smoothed (a spline checked to stay inside).

A self-intersecting surface has no conforming tets. It takes fTetWild (cached by input and
options: fTetWild is not deterministic), the surface map transferred onto its boundary (nearest
point on the input surface, barycentric sphere position, renormalized), folds of the transfer
unfolded on the sphere (unfold_sphere), and the repair lets boundary vertices slide on the
sphere where it must: report['boundary_slide'] says how far.
"""
import time
import warnings
from dataclasses import dataclass, field
import numpy as np
import scipy.sparse as sp

from . import prefetch
from . import tetrahedra as tt
from .queries import SurfaceLocator, TetLocator, self_intersections, winding_number
from .truss import truss_map
from . import volume
from .volume import TimeBudgetExceeded, hyperelastic_map, untangle
from .interior import (MIN_VOLUME_RATIO, count_inverted, fixed_interior, repair_interior, spring_map,
                       volume_ratio_stats, _ratios, _sphere_flips)

INTERIOR_MODES = ("auto", "truss", "hyperelastic")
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


def map_interior(X, tets, boundary, targets, *, interior="auto", progress=None, report=None,
                 deadline=None, hyperelastic_options=None, sphere=None):
    """Interior map of a tet mesh given boundary targets (positions of np.flatnonzero(boundary)):
    interior='truss' the paper's truss alone; 'auto' the springs (interior.spring_map), then the
    repair where needed, the boundary sliding on `sphere` where it must; 'hyperelastic'
    incremental loading from the identity. Exposed for tests without fTetWild. The repair may
    refine the mesh locally, so it returns (X, tets, boundary, Y, report)."""
    if interior not in INTERIOR_MODES:
        raise ValueError(f"interior must be one of {INTERIOR_MODES}, got {interior!r}")
    rep = {} if report is None else report
    sec = rep.setdefault("seconds", {})
    targets = np.asarray(targets, np.float64)
    t0 = time.perf_counter()
    start = "truss" if interior == "truss" else "springs"
    if progress: progress(start, 0.0)
    Y = (truss_map if start == "truss" else spring_map)(X, tets, boundary, targets)
    sec["start"] = time.perf_counter() - t0
    rep.update(start=start, inverted_start=count_inverted(Y, tets),
               min_volume_ratio_start=volume_ratio_stats(X, Y, tets)[0])
    Y_start = Y
    sec["hyperelastic"] = 0.0
    rep["hyperelastic_used"] = False
    flips = 0 if sphere is None else int(_sphere_flips(Y_start, sphere[2], sphere[0]).sum())
    if interior == "hyperelastic" or (interior == "auto" and (
            rep["inverted_start"] > 0 or rep["min_volume_ratio_start"] < MIN_VOLUME_RATIO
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


@dataclass
class _Stage:
    """Seconds one step of map_domain took; group is what the budget message sums over (the
    surface map, the conforming attempt, the fallback)."""
    group: str
    name: str
    seconds: float


@dataclass
class _Budget:
    """map_domain's time budget: every stage records its seconds (spend) and, when the budget
    runs out, the message names the stage that ran out, the group where most time went, and
    every stage's seconds."""
    time_budget: float = None
    start: float = field(default_factory=time.perf_counter)
    stages: list = field(default_factory=list)

    @property
    def deadline(self):
        return None if self.time_budget is None else self.start + float(self.time_budget)

    def share(self, fraction):
        """The time `fraction` of the budget from its start (None: unlimited)."""
        return None if self.time_budget is None else self.start + fraction * float(self.time_budget)

    def spend(self, group, name, seconds):
        self.stages.append(_Stage(group, name, float(seconds)))

    def error(self, stage, detail="", group=None):
        """TimeBudgetExceeded for `stage` (of `group`), which ran since the last spend."""
        elapsed = time.perf_counter() - self.start
        self.spend(group or stage, stage, elapsed - sum(x.seconds for x in self.stages))
        per = {}
        for x in self.stages:
            per[x.group] = per.get(x.group, 0.0) + x.seconds
        most = max(per, key=per.get)
        steps = ", ".join(f"{x.name} {x.seconds:.1f} s" for x in self.stages)
        return TimeBudgetExceeded(
            f"map_domain: the time budget of {float(self.time_budget):g} s ran out in {stage} "
            f"after {elapsed:.1f} s{detail}; most of it went to the {most} ({per[most]:.1f} s); "
            f"seconds per stage: {steps}; give a larger time_budget or a coarser tet_edge_length")

    def check(self, stage, detail="", group=None):
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise self.error(stage, detail, group)


@dataclass
class _Ball:
    """The solid's tets and their ball positions, and how they were made."""
    X: np.ndarray
    tets: np.ndarray
    boundary: np.ndarray
    Y: np.ndarray
    report: dict


@dataclass
class TetWildOptions:
    """fTetWild's options for the fallback route (self-intersecting surfaces). envelope: how
    far, relative to the bbox diagonal, its boundary may stray from the surface; simplify off
    and a 3e-3 envelope keep thin limbs from exploding the tet count."""
    stop_energy: float = 10.0
    num_opt_iter: int = 80
    coarsen: bool = False
    simplify: bool = False
    envelope: float = 3e-3
    num_threads: int = 1
    cache_dir: str = None


def _max_volume(surface, tet_edge_length):
    """A regular tet's volume at an edge of tet_edge_length times the bbox diagonal."""
    return prefetch.max_volume(surface.vertices, tet_edge_length)


FINER = (1.0, 0.5, 0.25)    # tet sizes tried, relative to tet_edge_length
RETRY_DROP = 0.5            # a finer size must at least halve the inverted count to go on
RETRY_SHARE = 0.5           # finer-size retries must end within this share of the budget
FIRST_SHARE = 0.75          # the first conforming attempt, when fTetWild can take the rest


class _FirstTooLong(Exception):
    """The first conforming attempt ran past FIRST_SHARE of the budget: take the fallback."""
CONFORMING = "conforming attempt"


def _conforming_ball(surface, tet_edge_length, interior, budget, progress):
    """_conforming_try with the given tet size, then finer ones while the interior is not
    valid: the boundary is the input's, so finer tets only add free interior nodes, which is
    what a fixed boundary leaves the solve short of (thin parts a tet or two across).
    Retries stop when they do not help (the inverted count did not halve, or a finer size
    hardly adds tets) and, so that the fTetWild fallback keeps its share of the budget, when
    the next one could not end within RETRY_SHARE of it (report['time_limited'] then)."""
    seconds, tets, prev, b = {}, 0, None, None
    for k, f in enumerate(FINER):
        if k:
            stop = _retry_stop(b, prev, tets, f / FINER[k - 1], budget)
            if stop:
                b.report["conforming_retry_stopped"] = stop
                b.report["time_limited"] = "time" in stop
                break
        first = budget.share(FIRST_SHARE) if tt.have_pytetwild() else budget.deadline
        try:
            nb = _conforming_try(surface, f * tet_edge_length, interior, budget, progress,
                                 deadline=budget.share(RETRY_SHARE) if k else first)
        except TimeBudgetExceeded as e:
            if budget.deadline is not None and time.perf_counter() > budget.deadline:
                raise
            if not k:                # the fallback keeps the rest of the budget
                raise _FirstTooLong(
                    f"the conforming attempt did not end within {FIRST_SHARE:g} of the time "
                    f"budget ({FIRST_SHARE * budget.time_budget:.1f} s)") from e
            b.report["conforming_retry_stopped"] = (
                f"time: the attempt at tet size {f * tet_edge_length:g} did not end within "
                f"{RETRY_SHARE:g} of the time budget")
            b.report["time_limited"] = True
            break
        prev, b = b, nb
        for st, t in b.report["seconds"].items():
            seconds[st] = seconds.get(st, 0.0) + t
        b.report["seconds"] = seconds
        b.report["tet_edge_length_used"] = f * tet_edge_length
        b.report["conforming_attempts"] = k + 1
        if b.report["inverted_final"] == 0 or interior != "auto":
            break
        if k and b.report["tets_tetgen"] < 1.2 * tets:
            break             # a finer size hardly adds tets (the boundary's own make them)
        tets = b.report["tets_tetgen"]
    return b


def _retry_stop(b, prev, tets, ratio, budget):
    """Why not to try the next finer tet size (edge `ratio` times the last), or ''. On counts:
    the last retry did not cut the inverted count by RETRY_DROP. On the clock (it may only
    stop): the last attempt's seconds times its expected growth (tets ~ ratio^-3) would not
    end within RETRY_SHARE of the budget."""
    n = b.report["inverted_final"]
    if prev is not None and n > RETRY_DROP * prev.report["inverted_final"]:
        return (f"the inverted count fell only from {prev.report['inverted_final']} to {n} "
                f"at tet size {b.report['tet_edge_length_used']:g}")
    cut = budget.share(RETRY_SHARE)
    last = b.report["attempt_seconds"]
    if cut is not None and time.perf_counter() + last * ratio ** -3 > cut:
        return (f"time: a finer attempt (about {last * ratio ** -3:.1f} s) would not end within "
                f"{RETRY_SHARE:g} of the time budget")
    return ""


def _conforming_try(surface, tet_edge_length, interior, budget, progress, deadline=None):
    """TetGen tets keeping the user's surface (tetrahedra.conforming_tets), its vertices fixed
    at their sphere-map positions, the interior solved (interior.fixed_interior), by
    `deadline` (default: the budget's)."""
    deadline = budget.deadline if deadline is None else deadline
    size = f"tet size {tet_edge_length:g}"
    t0 = time.perf_counter()
    vol = _max_volume(surface, tet_edge_length)
    try:
        got = prefetch.take_tets(surface.vertices, surface.triangles, vol, deadline, progress)
        X, tets = got if got is not None else tt.conforming_tets(
            surface.vertices, surface.triangles, deadline=deadline, max_volume=vol,
            progress=progress)
    except TimeBudgetExceeded as e:
        raise budget.error(f"tetrahedralization (TetGen, {size})", f" ({e})", CONFORMING) from None
    rep = {"route": "conforming", "conforming": True, "seconds": {}}
    rep["seconds"]["tetrahedralize"] = time.perf_counter() - t0
    budget.spend(CONFORMING, f"TetGen ({size})", rep["seconds"]["tetrahedralize"])
    rep["tets_tetgen"] = int(len(tets))
    boundary = np.zeros(len(X), bool)
    boundary[:len(surface.vertices)] = True
    t1 = time.perf_counter()
    try:
        b = _solve_conforming(surface, X, tets, boundary, interior, rep, deadline, progress)
    except TimeBudgetExceeded as e:
        raise budget.error(f"the interior solve ({size})", f" ({e})", CONFORMING) from None
    budget.spend(CONFORMING, f"interior solve ({size})", time.perf_counter() - t1)
    rep["attempt_seconds"] = time.perf_counter() - t0
    return b


def _solve_conforming(surface, X, tets, boundary, interior, rep, deadline, progress):
    """The conforming tets' interior with the boundary fixed at the sphere map: _Ball."""
    if interior == "auto":
        I = fixed_interior(X, tets, boundary, surface.sphere, progress=progress,
                           deadline=deadline)
        r = I.report
        rep.update(split_edges=r.split_edges, split_faces=r.split_faces,
                   start=r.start, inverted_start=r.inverted_start,
                   min_volume_ratio_start=r.min_volume_ratio_start,
                   hyperelastic_used=r.repaired, hyperelastic=r.repair,
                   refined_vertices=r.refined_vertices, inverted_final=r.inverted)
        rep["seconds"].update(r.seconds)
        return _Ball(I.vertices, I.tets, I.boundary, I.ball, rep)
    s = tt.split_fixed(X, tets, boundary)
    rep.update(split_edges=s.edges, split_faces=s.faces)
    X, tets, boundary, Y, rep = map_interior(s.X, s.tets, s.boundary, surface.sphere,
                                             interior=interior, progress=progress,
                                             report=rep, deadline=deadline)
    return _Ball(X, tets, boundary, Y, rep)


FALLBACK = "fTetWild fallback"


def _tetwild_ball(surface, tet_edge_length, interior, opts, budget, progress):
    """fTetWild tets (which re-mesh the surface), the surface map transferred onto their
    boundary, the interior solved with the boundary sliding where it must (map_interior)."""
    t0 = time.perf_counter()
    try:
        X, tets, cached = tt.tetrahedralize(
            surface.vertices, surface.triangles, edge_length=tet_edge_length,
            stop_energy=opts.stop_energy, num_opt_iter=opts.num_opt_iter, coarsen=opts.coarsen,
            simplify=opts.simplify, num_threads=opts.num_threads, epsilon=opts.envelope,
            cache_dir=opts.cache_dir, deadline=budget.deadline)
    except TimeBudgetExceeded as e:
        raise budget.error("tetrahedralization (fTetWild)", f" ({e})", FALLBACK) from None
    rep = {"route": "fTetWild", "conforming": False, "seconds": {}, "tets_from_cache": bool(cached),
           "tets_fTetWild": int(tets.shape[0])}
    rep["seconds"]["tetrahedralize"] = time.perf_counter() - t0
    budget.spend(FALLBACK, "fTetWild", rep["seconds"]["tetrahedralize"])
    t0 = time.perf_counter()
    X, tets, boundary, targets = _transfer(surface, X, tets, rep, budget.deadline)
    rep["seconds"]["boundary_transfer"] = time.perf_counter() - t0
    budget.check("the boundary transfer", f" ({tets.shape[0]} tets)", FALLBACK)
    budget.spend(FALLBACK, "boundary transfer", rep["seconds"]["boundary_transfer"])
    try:
        X, tets, boundary, Y, rep = map_interior(
            X, tets, boundary, targets, interior=interior, progress=progress, report=rep,
            deadline=budget.deadline, sphere=(surface.center, surface.radius, tt.boundary_faces(tets)))
    except TimeBudgetExceeded as e:
        raise budget.error("the interior repair",
                           f" ({e}; the {rep['start']} left {rep['inverted_start']} inverted)",
                           FALLBACK) from None
    return _Ball(X, tets, boundary, Y, rep)


def _transfer(surface, X, tets, rep, deadline):
    """Sphere positions for fTetWild's boundary vertices: transferred from the surface map,
    unfolded where the transfer folds, slivers smoothed; then split_fixed."""
    bF = tt.boundary_faces(tets)
    boundary = np.zeros(X.shape[0], bool); boundary[bF.ravel()] = True
    bidx = np.flatnonzero(boundary)
    S_b, dist = transfer_boundary(surface, X, bidx)
    S = np.zeros_like(X); S[bidx] = S_b
    rep["boundary_projection_max_distance"] = float(dist.max())
    c, R = surface.center, surface.radius
    flips = _sphere_flips(S, bF, c)
    rep["boundary_flipped_before_repair"] = int(flips.sum())
    moved = 0
    if flips.any():
        S, moved, rep["boundary_unfold"] = unfold_sphere(S, bF, X, c, R, boundary, deadline=deadline)
    rep["boundary_repaired_vertices"] = moved
    S, nsm, dsm = improve_sphere_slivers(S, bF, c, R, boundary)
    rep["boundary_smoothed_vertices"] = nsm
    rep["boundary_smoothing_max_displacement"] = dsm        # relative to the sphere radius
    rep["boundary_flipped_after_unfold"] = int(_sphere_flips(S, bF, c).sum())
    split = tt.split_fixed(X, tets, boundary)
    rep["split_edges"], rep["split_faces"] = split.edges, split.faces
    rep["_transferred"] = (bidx, S_b)
    return split.X, split.tets, split.boundary, S[bidx]


def _route(surface, tet_edge_length, interior, route, opts, budget, progress):
    """The conforming route, unless the surface is self-intersecting (TetGen refuses it), the
    route is forced, or its interior is not valid: then fTetWild, saying why."""
    why, carried = "route='fTetWild' was asked for", {}
    t0 = time.perf_counter()
    pairs = self_intersections(surface.vertices, surface.triangles) if route == "auto" else ()
    budget.spend("surface map", "self-intersection check", time.perf_counter() - t0)
    if len(pairs):        # TetGen would refuse it, at a cost that can eat the whole budget
        why = f"the surface intersects itself ({len(pairs)} pairs of triangles cross)"
    elif route == "auto":
        try:
            b = _conforming_ball(surface, tet_edge_length, interior, budget, progress)
            if b.report["inverted_final"] == 0 or interior != "auto":
                return b
            why = (f"the interior with the boundary fixed left {b.report['inverted_final']} "
                   f"inverted tets at tet size {b.report['tet_edge_length_used']:g}")
            if "conforming_retry_stopped" in b.report:
                why += f" (finer sizes not tried: {b.report['conforming_retry_stopped']})"
            carried = {k: b.report[k] for k in ("conforming_attempts", "time_limited")
                       if k in b.report}
        except tt.MesherFailed as e:
            why = f"TetGen refused the surface ({e})"
        except _FirstTooLong as e:
            why, carried = str(e), {"time_limited": True}
    if not tt.have_pytetwild():
        raise tt.TetrahedralizationUnavailable(
            f"no conforming tets ({why}) and pytetwild (fTetWild), the fallback, is not "
            "installed on this platform; the surface map (map_surface) still works")
    b = _tetwild_ball(surface, tet_edge_length, interior, opts, budget, progress)
    b.report["conforming_reason"] = why
    b.report.update(carried)
    return b


def _finish_report(dm, rep, surface):
    """Validity, sizes and how the ball map meets the surface map on the input's vertices."""
    X, tets, Y = dm.tet_vertices, dm.tets, dm.ball
    rep["inverted_final"] = count_inverted(Y, tets)
    rep["min_volume_ratio"], rep["p5_volume_ratio"] = volume_ratio_stats(X, Y, tets)
    rep["boundary_flipped"] = int(_sphere_flips(Y, dm.boundary_faces, surface.center).sum())
    rep["valid"] = bool(rep["inverted_final"] == 0 and rep["boundary_flipped"] == 0)
    rep["tets"], rep["tet_vertices"] = int(tets.shape[0]), int(X.shape[0])
    rep["boundary_vertices"] = int(dm.boundary.sum())
    if "_transferred" in rep:   # how far the fTetWild ball's boundary left the transferred map
        bidx, S_b = rep.pop("_transferred")
        slide = np.linalg.norm(Y[bidx] - S_b, axis=1) / surface.radius
        rep["boundary_slide"] = float(slide.max())
        rep["boundary_slide_p95"] = float(np.percentile(slide, 95))
    # on at most 2000 evenly strided input vertices (locating is the cost)
    sv = np.arange(0, len(surface.vertices), max(1, len(surface.vertices) // 2000))
    Q = dm.to_ball(surface.vertices[sv])
    ok = np.all(np.isfinite(Q), axis=1)
    dev = np.linalg.norm(Q[ok] - surface.sphere[sv][ok], axis=1) / surface.radius
    rep["surface_vertices_outside"] = float(np.mean(~ok))
    rep["surface_map_deviation"] = float(dev.max()) if ok.any() else float("nan")
    rep["surface_map_deviation_p95"] = float(np.percentile(dev, 95)) if ok.any() else float("nan")


def _surface_and_tets(vertices, triangles, tet_edge_length, route, progress, surface_options):
    """map_surface, with the conforming tets begun first in the background (core.prefetch):
    they need the surface, not its map, so TetGen meshes while the surface is mapped. Returns
    the SurfaceMap and the prefetch's key (None: none begun)."""
    from .surface import map_surface
    key = prefetch.prefetch_tets(vertices, triangles, tet_edge_length) if route == "auto" else None
    if progress:
        progress("surface", 0.0)
    try:
        return map_surface(vertices, triangles, progress=progress, **surface_options), key
    except BaseException:
        prefetch.discard(key)
        raise


def map_domain(vertices, triangles, *, surface=None, tet_edge_length=0.05, interior="auto",
               route="auto", time_budget=120.0, tet_cache_dir=None, progress=None,
               stop_energy=10.0, num_opt_iter=80, coarsen=False, simplify=False, tet_envelope=3e-3,
               num_threads=1, **surface_options):
    """Map the solid bounded by a closed genus-0 surface onto the ball (paper, Sec. 3).

    The solid is tetrahedralized with the user's (welded) triangles as its boundary faces and
    its vertices as nodes (TetGen), every boundary node fixed at its sphere-map position and
    the interior solved (interior.fixed_interior): the ball map extends the surface map
    exactly and is the same on every run. A self-intersecting surface has no such tets; it
    takes fTetWild instead, which re-meshes the surface (report['conforming'] False and
    report['conforming_reason'] say so).

    Parameters
    ----------
    vertices, triangles : the closed surface (ignored for the map when `surface` is given).
    surface : SurfaceMap, optional; else map_surface(vertices, triangles, **surface_options).
    tet_edge_length : the largest tet's edge relative to the bbox diagonal (TetGen's volume
        bound; fTetWild's ideal edge length).
    interior : 'auto' (truss, then the flip-free repair where needed), 'truss' (the paper's
        model alone) or 'hyperelastic' (incremental loading from the identity).
    route : 'auto' (conforming unless it cannot be) or 'fTetWild'.
    time_budget : seconds for the whole call (None: unlimited), tet meshing included (it runs
        in a worker process that is ended at the budget); TimeBudgetExceeded names the stage.
    tet_cache_dir : folder for fTetWild's tets (not deterministic, so kept by input and options).
    progress : callable(stage, fraction), optional.
    stop_energy, num_opt_iter, coarsen, simplify, tet_envelope, num_threads : fTetWild's options.

    Returns
    -------
    DomainMap (its report says the route, the times per stage, validity and volume ratios).
    """
    if interior not in INTERIOR_MODES:
        raise ValueError(f"interior must be one of {INTERIOR_MODES}, got {interior!r}")
    if route not in ("auto", "fTetWild"):
        raise ValueError(f"route must be 'auto' or 'fTetWild', got {route!r}")
    budget = _Budget(time_budget)
    opts = TetWildOptions(stop_energy, num_opt_iter, coarsen, simplify, tet_envelope, num_threads,
                          tet_cache_dir)
    t0 = time.perf_counter()
    key = None
    if surface is None:
        surface, key = _surface_and_tets(vertices, triangles, tet_edge_length, route, progress,
                                         surface_options)
    elif route == "auto":           # TetGen meshes while the surface is checked for crossings
        key = prefetch.prefetch_tets(surface.vertices, surface.triangles, tet_edge_length)
    t_surface = time.perf_counter() - t0
    budget.check("the surface map")
    budget.spend("surface map", "surface map", t_surface)
    if progress:
        progress("tetrahedralize", 0.0)
    try:
        b = _route(surface, tet_edge_length, interior, route, opts, budget, progress)
    finally:
        prefetch.discard(key)         # not taken: the surface intersects itself, or an error
    rep = dict(b.report, interior=interior)
    rep["seconds"] = dict(surface=t_surface, **rep["seconds"])
    dm = DomainMap(surface=surface, tet_vertices=b.X, tets=b.tets, ball=b.Y, boundary=b.boundary,
                   boundary_faces=tt.boundary_faces(b.tets), report=rep)
    t0 = time.perf_counter()
    if progress:
        progress("queries", 0.0)
    dm._locators(); dm._surface_locator()
    rep["seconds"]["queries"] = time.perf_counter() - t0
    _finish_report(dm, rep, surface)
    if not rep["valid"]:
        msg = (f"map_domain: {rep['inverted_final']} of {rep['tets']} tets are still inverted in "
               "the ball; the map is NOT bijective there (report['valid'] is False). Try "
               "another tet_edge_length.")
        rep.setdefault("warnings", []).append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    if progress:
        progress("done", 1.0)
    return dm
