"""The boundary map (paper, Sec. 2): closed genus-0 surface -> sphere, fold-free.

`map_surface` runs: mesh checks -> paper chart (dissection into caps, path, peel, shell; atlas
values for caps and path; Mooney-Rivlin membrane on the shell in the plane of stretch) -> sphere
(eq. 1) with a fold check (a tube's folded chart untwisted: atlas.untwist_theta; a few folds
repaired locally) -> if the chart still folds or is crushed, a start that is fold-free by
construction (core.embedding) -> optional flip-free relaxation on the sphere -> checks and report.
"""
import operator
import time
from dataclasses import dataclass, field
import numpy as np
from scipy.sparse.csgraph import dijkstra

from .mesh import MeshError, check_closed_genus0
from . import dissection as dis
from .dissection import DissectionError
from . import atlas, embedding, membrane, quality
from .linalg import dot, norm, row_norm, triangle_areas

SOUTH_CAP, NORTH_CAP, PEEL, SHELL = 0, 1, 2, 3
VALID_DET = 1e-11  # det[p0,p1,p2] on the unit sphere below this counts as folded
HEIGHT_TIE = 1e-9  # pole heights closer than this (the mesh scaled to a unit diagonal) tie
PART_NAMES = ("south cap", "north cap", "path peel", "shell")


CRUSHED = 1e-8    # Tutte-start area share / rest area share below this counts as crushed
# mean membrane energy density (on the sphere's metric) at which the chart stops: strain of a few
# percent, which the relaxation removes in a few steps (ico-sphere 10k: the chart took 11 steps
# down to 0.0033 and the relaxation 6 more; stopped at 0.006 after 5 steps, it leaves the same 6)
NEAR_ISOMETRIC = 1e-2
# A chart crushing fewer than this share of the triangles has a pole pair off the shape's ends,
# not protrusions off its band: the coils' first pairs (mid-tube) crush 0.5% and 2.9%, and at the
# ends of a graph diameter they do not crush (coil: chart area p95 1.08, 0.15 s; relaxed with the
# area term in 3 steps, 2.7 -> 0.4 s). Every creature's first crushed pair crushes 7-40%, and its
# diameter pair as many (a retry would cost octopus_fine 0.48 s for nothing). A tube is retried
# whatever its first chart crushes: a flat spiral's principal-axis extremes crush 43%, and at its
# diameter's ends the chart maps it in 0.7 s instead of 6.3 s (helper "probe")
CRUSH_RETRY = 0.05
# an elongated tube's paper chart is relaxed with the area term from the first step, as the crush
# retry's is (_elongated_tube): the membrane alone trades a long tube's area for angle (100:1
# cigar, 10k triangles: 11 steps, 0.63 s, area p95 1.18; with the term 4 steps, 0.26 s, p95 0.46,
# mean angle 46.4 -> 46.7 deg); on a round shape the term costs angle (noisy sphere 25.3 -> 30.5)
ELONGATED = 4.0


class ChartCrushed(DissectionError):
    """The chart is crushed: the Tutte start shrinks a protrusion exponentially (area shares of
    1e-10..1e-26 measured on creatures and a coil, >= 1.5e-4 on every mesh whose chart works), and
    the membrane's few flip-free steps cannot decompress it. Another pole pair crushes the same
    limbs, so this goes straight to the fold-free start (but see CRUSH_RETRY). `count` = crushed
    triangles."""

    def __init__(self, msg, count):
        super().__init__(msg)
        self.count = int(count)


@dataclass
class SurfaceMap:
    vertices: np.ndarray      # (n,3) the (welded) input vertices
    triangles: np.ndarray     # (m,3) outward-facing triangles into `vertices`
    sphere: np.ndarray        # (n,3) image of every vertex on the sphere
    center: np.ndarray        # (3,)
    radius: float
    phi: np.ndarray           # (n,) latitude, 0 at south pole, pi at north pole
    theta: np.ndarray         # (n,) longitude in [0, 2pi), 0 on the path
    uv: np.ndarray            # (m,3,2) atlas per triangle corner
    labels: np.ndarray        # (m,) SOUTH_CAP / NORTH_CAP / PEEL / SHELL
    south: int
    north: int
    path: np.ndarray          # vertex indices S..N
    frame: np.ndarray         # (3,3) rows: pole-frame axes (x, y, z=S->N) in world space
    report: dict = field(default_factory=dict)
    vertex_map: np.ndarray = None  # (n_input,) input vertex -> welded vertex (identity if none welded)

    @property
    def part_names(self):
        return PART_NAMES



def _frame(V, south, north, path):
    z = V[north] - V[south]
    if not norm(z) > 1e-12:
        # the poles share a position (a surface that touches itself there; the C-tube whose cap
        # tips meet: they are its graph diameter's ends): any axis makes a frame
        z = dis.pole_frame(V, None)
    z = z / norm(z)
    mid = V[path[len(path) // 2]] - 0.5 * (V[south] + V[north])
    x = mid - dot(mid, z) * z
    if norm(x) < 1e-9:
        x = np.cross(z, np.eye(3)[np.argmin(np.abs(z))])
    x = x / norm(x)
    return np.stack([x, np.cross(z, x), z])


def _cap_latitudes(V, T, path, dS, dN, KS, KN, tri_area):
    """Latitudes of the path vertices (DESIGN step 7): ring k of a cap at the latitude whose
    spherical cap has the surface's area share of the cap's first k layers (equal-area rings, the
    paper's "phi = k Delta" with Delta chosen per ring); the band's path vertices by arc length
    between the two outer rings, as in the paper. By arc length along the whole path (as before)
    a pole whose star has one short edge and long ones got its ring at a tiny latitude: the
    oblong's one-layer cap (edges 4 to 54 long, the band 78) sat at phi 0.099 and its triangles'
    chord area ratios at 5e-3..2e-2, 30800 of the relaxation's start energy 31000; equal-area:
    phi 0.58, start energy 145, relaxation 23 -> 15 steps. Fandisk's chart then no longer folds
    (relaxation 8 -> 6 steps); measured (loaded machine, CPU): oblong -13%, fandisk -6%, star,
    revolution, maze -5..-15%, hand, blobby, ico-spheres within noise, spot +10% (7 -> 8 steps);
    relaxed area p95 and mean angle equal to 0.01 (oblong 1.075 -> 1.063, 11.60 -> 11.51 deg)."""
    total = tri_area.sum()
    phi = np.zeros(len(path))
    for k in range(1, KS + 1):
        a = tri_area[(dS[T] <= k).all(axis=1)].sum() / total
        phi[k] = np.arccos(np.clip(1 - 2 * a, -1, 1))
    phi[-1] = np.pi
    for k in range(1, KN + 1):
        a = tri_area[(dN[T] <= k).all(axis=1)].sum() / total
        phi[-1 - k] = np.pi - np.arccos(np.clip(1 - 2 * a, -1, 1))
    seg = np.linalg.norm(np.diff(V[path[KS:len(path) - KN]], axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    phi[KS:len(path) - KN] = phi[KS] + (phi[-1 - KN] - phi[KS]) * cum / cum[-1]
    return phi


def _chart(V, T, south, north, cap_layers, material, prog, graph):
    """Dissect and lay out the chart for one pole pair. Returns a dict or raises DissectionError.
    graph = (edge-length adjacency, edges, edge_triangles table, triangle areas) of the mesh,
    shared by every pole pair."""
    n = V.shape[0]
    A_len, edges, table, tri_area = graph
    dS, dN = dis.bfs_distance(A_len, south), dis.bfs_distance(A_len, north)   # hops: unweighted BFS
    K = {"S": min(cap_layers, int(dS[north]) - 1), "N": min(cap_layers, int(dN[south]) - 1)}
    rings = {}
    for side, d in (("S", dS), ("N", dN)):
        while True:
            if K[side] < 1:
                raise DissectionError("poles are too close for caps")
            try:
                rings[side] = dis.cap_rings(T, d, K[side], edges)
                break
            except DissectionError:
                K[side] -= 1
    while ((dS <= K["S"]) & (dN <= K["N"])).any():
        big = "S" if K["S"] >= K["N"] else "N"
        if K[big] == 1:
            raise DissectionError("the caps touch even with one layer each")
        K[big] -= 1
    for _ in range(2 * cap_layers + 2):
        KS, KN = K["S"], K["N"]
        path = dis.band_path(A_len, T, dS, dN, KS, KN, south, north)
        phi_path = _cap_latitudes(V, T, path, dS, dN, KS, KN, tri_area)
        frame = _frame(V, south, north, path)
        phi = np.zeros(n); theta = np.zeros(n)
        phi[path] = phi_path
        # caps: ring k at the latitude of its path vertex, theta by arc length from it
        for side, d, kk in (("S", dS, KS), ("N", dN, KN)):
            for k in range(1, kk + 1):
                start = path[k] if side == "S" else path[-1 - k]
                loop, th = atlas.ring_theta(V, rings[side][k - 1], start, reverse=(side == "S"))
                theta[loop] = th
                phi[loop] = phi[start]
        capS = (dS[T] <= KS).all(axis=1)
        capN = (dN[T] <= KN).all(axis=1)
        P = atlas.to_sphere(phi, theta, frame, np.zeros(3), 1.0)
        badS = (quality.chord_orientation(P, T[capS]) <= 0).any()
        badN = (quality.chord_orientation(P, T[capN]) <= 0).any()
        if not (badS or badN):
            break
        if (badS and KS == 1) or (badN and KN == 1):
            raise DissectionError("a one-layer cap folds on the sphere")
        if badS:
            K["S"] -= 1; rings["S"] = rings["S"][:-1]
        if badN:
            K["N"] -= 1; rings["N"] = rings["N"][:-1]
    prog("dissection", 1.0)
    side = dis.path_sides(T, path)
    band = ~(capS | capN)
    labels = np.where(capS, SOUTH_CAP, np.where(capN, NORTH_CAP, SHELL))
    on_path = np.zeros(n, dtype=bool); on_path[path] = True
    labels[band & on_path[T].any(axis=1)] = PEEL
    labels = dis.make_shell_disc(T, labels, SHELL, PEEL, table=table)

    # ---- the band, cut open along the path, on the plane of stretch (the paper's rectangle)
    pm = path[KS:len(path) - KN]
    Tb = T[band].copy()
    copy_of = np.full(n, -1); copy_of[pm] = n + np.arange(pm.size)
    left = side[band] > 0
    Tb[left] = copy_of[Tb[left]]
    used, Tl = np.unique(Tb, return_inverse=True)
    Tl = Tl.reshape(-1, 3)
    orig = np.where(used < n, used, pm[np.clip(used - n, 0, pm.size - 1)])
    th_b = np.where(used >= n, 2 * np.pi, theta[orig])
    ph_b = phi[orig]
    ringKS = dS[orig] == KS
    ringKN = dN[orig] == KN
    pathv = on_path[orig]
    fixed = ringKS | ringKN | pathv
    th_b[pathv & (used < n)] = 0.0
    phS, phN = phi[pm[0]], phi[pm[-1]]
    seg = np.linalg.norm(np.diff(V[pm], axis=0), axis=1)
    H = float(seg.sum())
    Ab = float(tri_area[band].sum())
    W = Ab / H
    Xfix = np.stack([th_b / (2 * np.pi) * W, (ph_b - phS) / (phN - phS) * H], axis=1)
    prog("shell: Tutte start", 0.0)
    ew = membrane._edge_weights(Tl, V[orig])      # for both Tutte maps
    X, lap_solve = membrane.tutte(used.size, Tl, np.flatnonzero(fixed), Xfix[fixed], V[orig], ew)
    B, Ar, n_deg = membrane.rest_shapes(V[orig], Tl)
    J0 = membrane._plane_terms(X, Tl, B, Ar, *material, False)[0]
    if not np.isfinite(J0):
        e1, e2 = X[Tl[:, 1]] - X[Tl[:, 0]], X[Tl[:, 2]] - X[Tl[:, 0]]
        flat = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] <= 0
        if fixed[Tl[flat]].all(axis=1).any():   # a chord on the rectangle's side: other poles may do
            raise DissectionError("the Tutte start has a degenerate triangle (a chord on the rectangle's side)")
        raise ChartCrushed(f"the Tutte start crushes {int(flat.sum())} triangles to zero area",
                           int(flat.sum()))
    e1, e2 = X[Tl[:, 1]] - X[Tl[:, 0]], X[Tl[:, 2]] - X[Tl[:, 0]]
    share = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / (W * H)
    crushed = int((share < CRUSHED * Ar / Ar.sum()).sum())
    if crushed:
        raise ChartCrushed(f"the Tutte start crushes {crushed} triangles below {CRUSHED:g} of their "
                           "area share", crushed)
    X = membrane.tutte_reweighted(X, Tl, np.flatnonzero(fixed), V[orig], weights=ew)
    prog("shell: membrane", 0.0)
    # The membrane measures strain as it will be on the sphere: eq. (1) takes plane (x, y) to
    # theta = 2 pi x / W, phi = phS + (phN - phS) y / H, so the sphere (radius R, 4 pi R^2 = the
    # surface's area) has the metric diag(a, b), a = 2 pi R sin(phi) / W, b = R (phN - phS) / H,
    # in plane coordinates, taken at each triangle's mean latitude. In the plane's own metric the
    # membrane's minimum is not the sphere's (the band keeps its width W up to the caps, where the
    # sphere's circles shrink), and the relaxation then had to undo it (maze fine: its first steps
    # from 250 down to 11; with the sphere's metric it starts at 7.4, paper area p95 0.87 -> 0.44).
    R = np.sqrt(float(tri_area.sum()) / (4 * np.pi))
    b_y = R * (phN - phS) / H

    def sphere_metric(X):
        a = (2 * np.pi * R / W) * np.sin(phS + X[:, 1].take(Tl).mean(axis=1) * ((phN - phS) / H))
        return np.stack([a, a, np.full_like(a, b_y), np.full_like(a, b_y)], axis=1)
    X, iters, _ = membrane.solve_plane(X, Tl, ~fixed, B, Ar, material, precond=lap_solve,
                                       progress=lambda f: prog("shell: membrane", f),
                                       metric=sphere_metric, done=NEAR_ISOMETRIC * float(Ar.sum()))
    free = ~fixed
    theta[orig[free]] = 2 * np.pi * X[free, 0] / W
    phi[orig[free]] = phS + X[free, 1] / H * (phN - phS)
    return dict(path=path, phi=phi, theta=theta, side=side, labels=labels, frame=frame,
                layers=(KS, KN), newton_iterations=iters, rest_degenerate=n_deg,
                caps=(dS <= KS, dN <= KN))


def _pole_pairs(V, T, axis, poles, A, vertex_map=None):
    if poles is not None:
        # the user's poles index the input's vertices; the map's, the welded ones (vertex_map:
        # input -> welded; None: the same)
        vertex_map = np.arange(len(V)) if vertex_map is None else vertex_map
        n_in = len(vertex_map)
        try:
            s, nn = (operator.index(p) for p in poles)
        except (TypeError, ValueError):
            raise MeshError(f"poles must be a pair of vertex indices, got {poles!r}") from None
        if not (0 <= s < n_in and 0 <= nn < n_in) or s == nn:
            raise MeshError(f"poles must be two different vertex indices in 0..{n_in - 1}, got {poles!r}")
        s, nn = int(vertex_map[s]), int(vertex_map[nn])
        if s == nn:
            raise MeshError(f"poles {poles!r} are one vertex once coincident vertices are welded")
        return [(s, nn)]
    south, north = _extremes(V, dis.pole_frame(V, axis))
    # the extremes first; the next-most-extreme vertices are fallbacks when a pole's first ring
    # is not a simple chordless cycle (e.g. next to a flat triangle)
    k = min(3, len(V) // 2)
    pairs = [(int(south[i]), int(north[j])) for i in range(k) for j in range(k)]
    if axis is None:
        # fall back to the ends of a graph diameter: the caps then have the most room
        pairs.append(_diameter(A, pairs[0][0]))
    return pairs


def _extremes(V, a):
    """Vertex orders from the lowest and from the highest along the axis a. Heights within
    HEIGHT_TIE tie (a flat end, e.g. a cube's face): the tied vertex nearest the axis through the
    centroid comes first (the face's centre), not the one of the lowest index."""
    h = (V * a).sum(axis=1)
    r = row_norm(V - V.mean(axis=0) - h[:, None] * a)
    q = np.round(h / HEIGHT_TIE)
    return np.lexsort((r, q)), np.lexsort((r, -q))


def _diameter(A, start):
    """The ends of a graph diameter (two BFS sweeps from `start`), the second sweep's source last."""
    far = int(np.argmax(dis.bfs_distance(A, start)))
    return int(np.argmax(dis.bfs_distance(A, far))), far


def _elongated_tube(A, pair, area, tips=None):
    """A tube (one branch tip seen from the diameter's end pair[1]: dissection.branch_tips, or
    `tips` if already counted) whose
    geodesic length D between the diameter's ends is long for its area, D^2 / area > ELONGATED:
    cigars and coils 6-65, round shapes (ico-spheres, the paper domains, a noisy sphere) 0.5-1.0.
    The diameter is one of hops, which follows the geometry on an evenly sampled mesh (not on a
    stretched ico-sphere: such a mesh keeps the membrane alone, and the hand-back of _relax)."""
    if (dis.branch_tips(A, pair[1]) if tips is None else tips) != 1:
        return False
    D = float(dijkstra(A, indices=pair[1])[pair[0]])
    return D * D > ELONGATED * area


def _paper_chart(V, T, pairs, cap_layers, material, prog, secs, graph, retry=None, tube=False):
    """The paper's chart for the first pole pair that dissects. A failed dissection costs
    milliseconds and moves on to the next pair. A crushed chart stops: another pair crushes the
    same protrusions. Only a chart that crushes fewer than CRUSH_RETRY of the triangles, or one of
    a tube (`tube`: a single branch tip seen from the diameter's end, dissection.branch_tips),
    gets one more try, at `retry` (the ends of a graph diameter). Returns (chart or None, reasons, crushed
    triangle count, whether the chart is the retry's)."""
    why = []
    tic = time.perf_counter()
    chart, crushed, retried = None, 0, False
    for s, nn in pairs:
        try:
            chart = _chart(V, T, s, nn, cap_layers, material, prog, graph)
            break
        except ChartCrushed as e:
            why.append(str(e))
            crushed = e.count
            if retry is not None and {s, nn} != set(retry) and (
                    e.count < CRUSH_RETRY * len(T) or tube):
                try:
                    chart = _chart(V, T, *retry, cap_layers, material, prog, graph)
                    retried = True
                except DissectionError as e2:
                    why.append(str(e2))
            break
        except DissectionError as e:
            why.append(str(e))
    secs["dissection+shell"] = time.perf_counter() - tic
    return chart, why, crushed, retried


def _face_like_object(P, V):
    """Rotate a sphere image so it faces like the object (least-squares rotation of the image onto
    the directions from the centroid, Kabsch): the shape key then does not swing."""
    D = V - V.mean(axis=0)
    D /= np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-300)
    U, _, Wt = np.linalg.svd(P.T @ D)
    R = Wt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Wt.T @ U.T))]) @ U.T
    return P @ R.T


def _south_down(P, south, frame):
    """Rotate the sphere image (the smallest rotation) so the south pole vertex sits exactly at
    latitude 0 of `frame`; the north pole becomes the vertex nearest the opposite point."""
    a, b = P[south], -frame[2]
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:     # opposite: half a turn about any axis orthogonal to a
        w = np.cross(a, np.eye(3)[np.argmin(np.abs(a))]); w /= np.linalg.norm(w)
        R = 2 * np.outer(w, w) - np.eye(3)
    else:
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K / (1 + c)
    P = P @ R.T
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    return P, int(np.argmax(P @ frame[2]))


def _seam_labels(T, south, north, path, A, cap_layers, table=None):
    """Parts of a map the paper's chart did not make, named as the paper's dissection names them:
    the caps are the triangles within min(cap_layers, a little under half the pole distance) rings
    of S and N, the path peel the other triangles at an inner vertex of the atlas seam, the shell
    the rest, made a disc (the poles' stars alone, the old parts, left an annulus that was not a
    disc: every triangle but one became peel). A = the mesh's edge adjacency, table = its
    mesh.edge_triangles."""
    dS, dN = dis.bfs_distance(A, south), dis.bfs_distance(A, north)
    k = max(1, min(cap_layers, (int(dS[north]) - 1) // 2))
    cap_s = (dS[T] <= k).all(axis=1)
    cap_n = (dN[T] <= k).all(axis=1) & ~cap_s
    inner = np.zeros(len(dS), dtype=bool); inner[path[1:-1]] = True
    labels = np.where(cap_s, SOUTH_CAP, np.where(cap_n, NORTH_CAP, SHELL))
    labels[(labels == SHELL) & inner[T].any(axis=1)] = PEEL
    if (labels == SHELL).any():
        try:
            labels = dis.make_shell_disc(T, labels, SHELL, PEEL, table=table)
        except DissectionError:  # keep one shell triangle, a disc
            sh = np.flatnonzero(labels == SHELL)
            labels[sh[1:]] = PEEL
    return labels


# weight kappa / C10 of the relaxation's area term kappa (log chord area ratio)^2 on the
# hierarchical route (membrane._area_dW; past the paper). Measured (area p95 / mean angle, loaded
# machine): spider 2.03 / 54.3 deg at 0, 1.53 / 54.4 at 32, 1.28 / 54.9 at 64, 1.07 / 55.8 at 128;
# quadruped 1.23 -> 0.37, octopus 1.43 -> 0.52 at 64 (angle +2.5 / +3.3 deg); relaxation time
# 1.0x-1.75x. Off on the paper route: its rows already have p95 <= 0.72, and the term raised
# their mean angle by 2-4 deg (kappa 32: maze 11.9 -> 14.9, fandisk 12.8 -> 15.1, past 15).
# The same term is in the start's whole-level steps (embedding.embed's kappa): the coarse levels
# decide how area is shared between the parts. Measured (loaded machine, relaxation unchanged):
# start energy / start area p95 / final area p95, without -> with: spider_fine 1092 / 2.06 / 1.64
# -> 957 / 1.66 / 1.29 (22 steps each), octopus 717 / 1.80 / 0.58 -> 562 / 1.39 / 0.53 (both to the
# time budget), quadruped 277 / 1.54 / 0.37 -> 227 / 1.11 / 0.38, hand creature 437 / 1.38 / 0.22
# -> 358 / 1.14 / 0.21, coil 5425 / 4.35 / 3.28 -> 5423 / 4.08 / 3.23; start time within noise
RELAX_AREA = 64.0
RELAX_REWEIGHT = 10     # newton_sphere's preconditioner refresh period
# steps over which the hierarchical route's stop averages the decrease. spider_fine's old stop
# ('converged' at 22 steps, area p95 1.64) was a stale preconditioner's plateau: steps 19-22 fell
# by ~1e-3 each, the refresh at 23-24 by 1e-2 and 2e-2. A window of one refresh period (10) runs
# past it, but costs +6 steps on the quadruped and the hand creature and runs the coil to its
# budget, for area p95 0.37 -> 0.36, 0.22 -> 0.21, 3.28 -> 3.10 (loaded machine). With the area
# term in the start's levels spider_fine keeps falling by 0.4-1% a step (p95 1.31 at 20 steps,
# 1.18 at 40) and stops on its time budget, not on the window: so the window stays 3
HIER_WINDOW = 3
# The default relaxation budget: the time rule (RULE_FLOORS floors + 1 s per map) counted in
# relaxation steps of the whole mesh, the map's unit of work, never timed (docs/tuning.md).
RULE_FLOORS, FLOOR_STEPS, SLACK_TRIANGLE_STEPS, RULE_SHARE = 30.0, 0.5, 3e5, 0.8
# work before and after the relaxation, in steps: the fold-free start, the chart's
# factorisations beside its membrane steps, the atlas and the report
START_STEPS, CHART_SETUP_STEPS, ATLAS_STEPS = 12.0, 3.0, 1.5
# the hard budget for a map still outside the area target: HARD_STEPS steps plus HARD_SLACK
# times the rule's slack, at most MAX_STEPS
HARD_STEPS, HARD_SLACK, MAX_STEPS = 30.0, 3.0, 500
# a relaxation stops as converged only with area p95 at most this, and past its soft budget at
# the first step that meets it
FAIR_AREA_P95 = 1.5
# a start within the area target is the map when less than this many steps are left (set-up and
# first step: on the hierarchical route the stiffness changes most)
FIRST_STEPS, FIRST_STEPS_PAPER = 4.0, 2.0
# a tube chart's relaxation area weight per unit of its start's median stretch (_tube_area_weight)
TUBE_AREA_PER_STRETCH = 0.5
# atlas.untwist_theta's modes, in the order tried (columns=False, then True). The harmonic one
# follows the tube's own geometry (the probe's coils, swept with parallel-transport frames: 0
# folds on 9 of 13 where the chart folded 86-2157); the columns one follows the mesh's columns,
# which is what a coil swept with Frenet frames needs (a Screw-modifier-like helix, 8 around,
# 300 rings: chart 56 folds, harmonic 20, columns 10, repaired locally), while on the probe's
# coils it leaves 8-10 folds where the harmonic one leaves 0-2
UNTWIST_MODES = (False, True)


def map_surface(vertices, triangles, *, axis=None, poles=None, cap_layers=3, area_ratio=1.0,
                material=(1.0, 0.1), relax=True, relax_time=None, relax_area=None, progress=None):
    """Map a closed genus-0 triangle mesh onto a sphere without folds.

    axis, poles: the pole pair (DESIGN Stage 1 step 2); with neither, the principal axis's
    extremes, except on an elongated tube (_elongated_tube), whose poles are its graph diameter's
    ends, the extremes along its own axis.
    material = (C10, C01), Mooney-Rivlin constants. Only their ratio matters (no forces act, only
    prescribed boundary displacements); the default C01/C10 = 0.1 is a typical rubber ratio and
    keeps the energy dominated by the neo-Hookean term, whose J^-2 barrier prevents collapse.
    relax_time: a wall-clock cap in seconds on the relaxation on the sphere, which then runs to
    convergence (energy plateau with area p95 at most FAIR_AREA_P95) or to the cap; a map cut by
    it has report['time_limited'] True. None (the default): no clock; the budget is counted in
    relaxation steps of the whole mesh (relax_budget: the time rule of RULE_FLOORS floors plus a
    slack, counted in work), past which the relaxation stops at the first step within
    FAIR_AREA_P95, so the same input gives the same map on any machine.
    report['relax'] says why it stopped.
    relax_area: weight (per C10) of an area term kappa (log chord area ratio)^2 added to the
    relaxation's energy, past the paper (membrane.newton_sphere). None: RELAX_AREA on the
    hierarchical route (long thin shapes: spider area p95 2.03 -> 1.28), on a tube's chart from
    the first step and at least TUBE_AREA_PER_STRETCH times its median stretch
    (_tube_area_weight), on the paper route 0 up to the budget, then RELAX_AREA for a map still
    worse than FAIR_AREA_P95 (_relax); 0 turns it off.
    """
    t_start = time.perf_counter()
    secs = {}
    prog = (lambda s, f: progress(s, float(f))) if progress else (lambda s, f: None)
    tic = time.perf_counter()
    prog("checking mesh", 0.0)
    V_in, T, info, table = check_closed_genus0(vertices, triangles, with_table=True)
    material, cap_layers = _check_options(area_ratio, material, relax_time, cap_layers, relax_area)
    vertex_map = info.pop("vertex_map")
    # work on a normalised copy so 1e-6 and 1e6 sized inputs behave like size 1
    V = (V_in - V_in.mean(axis=0)) / norm(np.ptp(V_in, axis=0))
    # (edge-length adjacency, edges, mesh.edge_triangles from the check, triangle areas): built once
    graph = dis.adjacency(len(V), T, V, edges=table[0]) + (table, triangle_areas(V, T))
    pairs = _pole_pairs(V, T, axis, poles, graph[0], vertex_map)
    secs["check"] = time.perf_counter() - tic

    retry = pairs[-1] if axis is None and poles is None else None
    area_total = float(graph[3].sum())
    diam = retry or _diameter(graph[0], pairs[0][0])
    tips = dis.branch_tips(graph[0], diam[1])      # 1: a tube, seen from the diameter's end
    elongated = _elongated_tube(graph[0], diam, area_total, tips)
    if elongated and retry is not None:
        # an elongated tube's poles: its graph diameter's ends (the extremes along its own axis)
        # first. The principal axis's extremes sit on a coil's end rings, off its tips, and their
        # chart folds more: coil_25t 5.8 s (10 steps, area p95 1.06) against 2.5 s (3 steps,
        # 1.02), the fat 3-turn coil 2.0 s (p95 1.43, repaired) against 0.7 s (0.18, fold-free)
        pairs = [retry] + [p for p in pairs if set(p) != set(retry)]
    chart, why, crushed, retried = _paper_chart(V, T, pairs, cap_layers, material, prog, secs, graph,
                                                retry, tube=tips == 1)
    tic = time.perf_counter()
    B, Ar, _ = membrane.rest_shapes(V, T, np.sqrt(4 * np.pi / area_total))
    # a tube's chart: from the crush retry, or of an elongated tube
    tube = chart is not None and (retried or elongated)
    # the hierarchical route's area weight, in its start's whole-level steps and its relaxation
    kappa = RELAX_AREA if relax_area is None else float(relax_area)
    start = _sphere_start(V, T, chart, pairs, material, prog, kappa * material[0],
                          untwist=(B, Ar) if tube else None)
    P = start["P"]
    secs["sphere"] = time.perf_counter() - tic

    relax_info = dict(steps=0, stopped="relax=False")
    if relax:
        tic = time.perf_counter()
        if tube and relax_area is None and start["route"] != "hierarchical":
            kappa = _tube_area_weight(P, T, B, Ar, material, kappa)
        # the area term from the first step on the hierarchical route, on a chart from the crush
        # retry and on an elongated tube's (the membrane alone trades their area for angle)
        area = relax_area if relax_area is not None else (
            kappa if start["route"] == "hierarchical" or tube else None)
        chart_steps = CHART_SETUP_STEPS + (chart["newton_iterations"] if chart is not None else 0)
        start_steps = chart_steps + (START_STEPS if start["route"] == "hierarchical" else 0.0)
        budget = relax_budget(len(T), start_steps, relax_time)
        P, relax_info = _relax(P, T, B, Ar, material, start["route"], kappa, area, budget, prog, table)
        secs["relax"] = time.perf_counter() - tic


    tic = time.perf_counter()
    aw = triangle_areas(V_in, T)
    radius = float(np.sqrt(area_ratio * aw.sum() / (4 * np.pi)))
    tri_c = (V_in[T[:, 0]] + V_in[T[:, 1]] + V_in[T[:, 2]]) / 3
    center = (tri_c * aw[:, None]).sum(axis=0) / aw.sum()
    south, north, frame = start["south"], start["north"], start["frame"]
    if start["route"] == "hierarchical":
        P, nearest = _south_down(P, south, frame)
        north = north if poles is not None else nearest
    sphere = center + radius * P
    labels, path, phi, theta, uv, atlas_info = _parts_and_atlas(P, T, chart, start, south, north, frame,
                                                                graph, cap_layers)
    rep = dict(info)
    rest = quality.rest_measures(V_in, T, aw)
    q = quality.sphere_quality(V_in, T, sphere, center, radius, rest)
    rep.update(q)
    # 'paper' (the paper's chart), 'paper+repair' (it, with its few folds repaired locally: _repair),
    # 'paper+untwist' (a tube's chart whose twist made it fold, untwisted: atlas.untwist_theta)
    # or 'hierarchical' (core.embedding)
    rep["path"] = start["route"]
    rep["paper_map"] = _paper_report(V_in, T, start, chart, why, crushed, center, radius, q, rest)
    rep["relaxed"] = bool(relax)
    rep["layers"] = tuple(int(k) for k in chart["layers"]) if chart is not None else (0, 0)
    rep["newton_iterations"] = int(chart["newton_iterations"]) if chart is not None else 0
    rep["relax_iterations"] = int(relax_info["steps"])
    rep["relax"] = relax_info
    # the caller's relax_time cut the relaxation: the map depends on the machine's speed
    rep["time_limited"] = bool(relax_info.get("time_limited", False))
    # the chart is from the ends of a graph diameter (CRUSH_RETRY): why the first pair was not used
    rep["crush_retry"] = why[-1] if retried else None
    # a tube's folded chart untwisted (atlas.untwist_theta): its folds per mode tried, else None
    rep["untwisted_folded"] = start.get("untwisted_folded")
    rep["embedding_levels"] = int(start["embedding"].get("levels", 0))
    # the old untangle-per-pole-pair and subdivision retries are gone (issue 8): kept, always 0
    rep["untangled_triangles"] = 0
    rep["subdivided_for_layout"] = 0
    rep["uv_flipped"] = int((atlas.chart_areas(uv) <= 0).sum())
    rep["atlas"] = atlas_info
    secs["atlas+report"] = time.perf_counter() - tic
    secs["total"] = time.perf_counter() - t_start
    rep["seconds"] = secs
    prog("done", 1.0)
    return SurfaceMap(vertices=V_in, triangles=T, sphere=sphere, center=center, radius=radius,
                      phi=phi, theta=theta, uv=uv, labels=np.asarray(labels, dtype=np.int64),
                      south=int(south), north=int(north), path=np.asarray(path, dtype=np.int64),
                      frame=frame, report=rep, vertex_map=vertex_map)


@dataclass(frozen=True)
class RelaxBudget:
    """The relaxation's budget in steps of the whole mesh, and the caller's wall-clock cap."""
    soft_steps: float       # past this, stop at the first map within FAIR_AREA_P95 (inf: none)
    max_steps: int          # hard budget
    time_cap: float = None  # relax_time: seconds, None for no clock at all


def relax_budget(m, start_steps, relax_time=None):
    """The default budget of a map of m triangles whose chart and start cost `start_steps`
    steps: the time rule counted in steps (RULE_FLOORS floors + the slack). With the caller's
    relax_time, no soft budget: the relaxation runs to convergence or to that many seconds."""
    slack = SLACK_TRIANGLE_STEPS / max(m, 1)
    hard = int(min(MAX_STEPS, HARD_STEPS + HARD_SLACK * SLACK_TRIANGLE_STEPS / max(m, 1)))
    if relax_time is not None:
        return RelaxBudget(np.inf, MAX_STEPS, float(relax_time))
    soft = RULE_SHARE * (RULE_FLOORS * FLOOR_STEPS + slack) - start_steps - ATLAS_STEPS
    return RelaxBudget(soft, hard)


def _relax(P, T, B, Ar, material, route, kappa, relax_area, budget, prog, table=None):
    """The flip-free relaxation on the sphere (membrane.newton_sphere) with its budget and
    gates: returns (P, report['relax']). table: the mesh's mesh.edge_triangles, if known."""
    prog("relaxing on the sphere", 0.0)
    tic = time.perf_counter()
    # from the paper's chart (near its minimum) one step below tol is convergence; from the
    # hierarchical start a single small step is often a stall
    window = HIER_WINDOW if route == "hierarchical" else 1
    paper_only = route != "hierarchical" and relax_area is None
    fair = lambda X: quality.area_p95(X, T, Ar) <= FAIR_AREA_P95
    start_fair = fair(P)
    P_start = P
    soft = np.isfinite(budget.soft_steps)
    # from a start within the target, the soft budget stops whatever the map's area; a paper
    # map not within it hands back to the area term
    good = (lambda X: start_fair and not paper_only or fair(X)) if soft else None
    first = FIRST_STEPS if route == "hierarchical" else FIRST_STEPS_PAPER
    base = dict(reweight=RELAX_REWEIGHT, window=window, good_enough=good,
                converged_if=lambda X: start_fair or fair(X))
    if soft and good(P) and budget.soft_steps < first:
        info = dict(steps=0, stopped="soft budget", time_limited=False)
    else:
        run = lambda X, k, **kw: membrane.newton_sphere(
            X, T, B, Ar, material, membrane.RelaxOptions(area=k * material[0], **base, **kw),
            progress=lambda f: prog("relaxing on the sphere", f), table=table)
        P, info, _ = run(P, 0.0 if paper_only else kappa, time_budget=budget.time_cap,
                         soft_steps=budget.soft_steps, max_steps=budget.max_steps,
                         hand_back=paper_only and soft)
        info["area_term_from"] = None if paper_only or kappa == 0 else 0
        if paper_only and (info["stopped"] == "not good enough"
                           or info["stopped"] == "converged" and not fair(P)):
            # the paper's membrane alone spreads area unevenly on elongated shapes: past the
            # budget, or at such a plateau, the map relaxes on with the area term
            cap = None if budget.time_cap is None else max(budget.time_cap - info["seconds"], 1e-3)
            P, more, _ = run(P, kappa, time_budget=cap, soft_steps=0.0,
                             max_steps=max(budget.max_steps - info["steps"], 1))
            info = dict(more, steps=info["steps"] + more["steps"], area_term_from=info["steps"],
                        energy_start=info["energy_start"], energies=info["energies"] + more["energies"])
    if start_fair and P is not P_start and not fair(P):
        # thin tubes: the membrane trades area for angle; a start within the target is kept
        P, info["start_kept"] = P_start, True
    info.update(seconds=time.perf_counter() - tic, soft_budget=budget.soft_steps if soft else None,
                max_steps=budget.max_steps)
    return P, info


def _check_options(area_ratio, material, relax_time, cap_layers, relax_area=None):
    if not (np.isfinite(area_ratio) and area_ratio > 0):
        raise MeshError(f"area_ratio must be a positive number, got {area_ratio!r}")
    try:
        C10, C01 = (float(x) for x in material)
    except (TypeError, ValueError):
        raise MeshError(f"material must be a pair (C10, C01), got {material!r}") from None
    if not (C10 > 0 and C01 >= 0):
        raise MeshError(f"material constants need C10 > 0 and C01 >= 0, got {material!r}")
    if relax_area is not None:
        try:
            ok = np.isfinite(float(relax_area)) and float(relax_area) >= 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise MeshError(f"relax_area must be a number >= 0, got {relax_area!r}")
    if relax_time is not None and not (np.isfinite(relax_time) and relax_time > 0):
        raise MeshError(f"relax_time must be a positive number of seconds, got {relax_time!r}")
    cap_layers = int(cap_layers)
    if cap_layers < 1:
        raise MeshError(f"cap_layers must be at least 1, got {cap_layers}")
    return (C10, C01), cap_layers


def _tube_area_weight(P, T, B, Ar, material, kappa):
    """The relaxation's area weight on a tube's chart: at least TUBE_AREA_PER_STRETCH times the
    start's median stretch s = |F|^2 (per C10). The membrane's pull on a triangle's area grows
    like s (scaling a triangle's area by J scales s by J), the area term's like kappa log J, so at
    a fixed kappa a thin tube, whose rings are stretched ~20-50x round the sphere (s ~ 100-2500),
    is drawn into the poles where the rings are short: from the untwisted start of the thinnest
    coils (s ~ 480) the relaxation at kappa 64 ran 72-128 steps to its time budget while raising
    the area p95 from 1.65-1.75 to 1.8-2.1; at 256 it converged in 4-5 steps at 0.67-0.88, mean
    angle 59 -> 55 deg. Tubes with s <= 128 (the bench coil, cigars up to 200:1) keep kappa."""
    keep = {}
    membrane._sphere_terms(P, T, B, Ar, material[0], material[1], keep=keep)
    return max(kappa, TUBE_AREA_PER_STRETCH * float(np.median(keep["s"])))


def _sphere_start(V, T, chart, pairs, material, prog, area=0.0, untwist=None):
    """The sphere of eq. (1) with its fold check: the paper's chart if every chord triangle has
    det > VALID_DET; if a few fold, the chart repaired locally (_repair: the folded patch's Floater
    map, else kernel moves; milliseconds) when that leaves the sphere and an atlas fold-free;
    else (many folds, crushed, or no chart) the fold-free start of core.embedding, once: no
    untangling per pole pair, no subdivided retries. `area`: the weight of the area term
    in its whole-level membrane steps (embedding.embed's kappa). A tube's chart (`untwist` = the
    rest shapes (B, area)) that folds is untwisted before the repair (atlas.untwist_theta)."""
    out = dict(P=None, paper_P=None, route="paper", embedding={}, folded=0, inverted=0, repaired=0)
    if chart is not None:
        _chart_start(out, T, chart, untwist)
    else:
        s, nn = pairs[0]
        out.update(south=s, north=nn, frame=_frame(V, s, nn, np.array([s, nn])))
    if out["P"] is None:
        out["route"] = "hierarchical"
        prog("fold-free start", 0.0)
        P, out["embedding"] = embedding.embed(T, len(V), V, material, kappa=area,
                                              progress=lambda f: prog("fold-free start", f))
        out["P"] = _face_like_object(P, V)
    return out


def _chart_start(out, T, chart, untwist):
    """The chart's sphere with its fold check, untwist (tubes) and local repair, into `out`
    (P stays None if all of them leave folds)."""
    out["paper_P"] = atlas.to_sphere(chart["phi"], chart["theta"], chart["frame"], np.zeros(3), 1.0)
    out.update(phi=chart["phi"], theta=chart["theta"])
    det = quality.chord_orientation(out["paper_P"], T)
    # a NaN determinant (a non-finite chart) counts as folded and inverted, never as valid
    out["folded"], out["inverted"] = int((~(det > VALID_DET)).sum()), int((~(det > 0)).sum())
    out.update(south=int(chart["path"][0]), north=int(chart["path"][-1]), frame=chart["frame"])
    if out["folded"] == 0:
        out["P"] = out["paper_P"]
        return
    base = out["paper_P"]
    if untwist is not None and np.isfinite(chart["phi"]).all() and np.isfinite(chart["theta"]).all():
        # a tube's chart folds where its rings twist (atlas.untwist_theta): untwisted, in the
        # sphere's harmonic way first, then with the mesh's columns made meridians
        best = out["folded"]
        for columns in UNTWIST_MODES:
            th = atlas.untwist_theta(T, chart["phi"], chart["theta"], *chart["caps"], *untwist,
                                     columns=columns)
            P_u = atlas.to_sphere(chart["phi"], th, chart["frame"], np.zeros(3), 1.0)
            folded = int((~(quality.chord_orientation(P_u, T) > VALID_DET)).sum())
            out.setdefault("untwisted_folded", []).append(folded)
            if folded < best:
                base, best = P_u, folded
            if folded == 0:
                out.update(P=P_u, route="paper+untwist")
                return
    _repair(out, T, chart, base, untwisted=base is not out["paper_P"])


def _repair(out, T, chart, base, untwisted=False):
    """Try the local repair of a folded chart; on success set out's P, phi, theta and route.
    First a Floater map of the folded patch in its gnomonic chart (atlas.untangle_gnomonic: the
    oblong's inverted patch, 7 ms instead of 0.18 s for the fold-free start); if it cannot, kernel
    moves (atlas.repair_folds). The Floater map first: on the oblong the kernel moves spent 12 ms
    before giving up, and from the Floater map the relaxation needs fewer steps (hand 11 -> 9,
    bunny_30k 16 -> 11: CPU 2.40 -> 1.69 s; relaxed area p95 +0.004, mean angle +0.08 deg at
    most). From either the relaxation reaches the same quality as from the fold-free start. The
    atlas is the lat-long of the repaired sphere if that is fold-free, else the paper's chart
    itself; the repair is kept only if one of them is fold-free."""
    path = chart["path"]
    # an untwisted start's atlas is the chart, whatever moves: only the poles are kept
    fixed = path[[0, -1]] if untwisted else path
    P = atlas.untangle_gnomonic(base, T, fixed, VALID_DET)
    if P is None:
        P = atlas.repair_folds(base, T, fixed, VALID_DET)
    if P is None:
        return
    # the Floater correction also moves vertices away from the folds by round-off only
    moved = np.flatnonzero(np.linalg.norm(P - base, axis=1) > 1e-9)
    local = P[moved] @ chart["frame"].T
    phi, theta = chart["phi"].copy(), chart["theta"].copy()
    phi[moved] = np.arccos(np.clip(-local[:, 2], -1.0, 1.0))
    theta[moved] = np.mod(np.arctan2(local[:, 1], local[:, 0]), 2 * np.pi)
    uv = atlas.corner_uv(T, theta, phi, chart["side"], path[0], path[-1])
    if untwisted or (atlas.chart_areas(uv) <= 0).any():
        # lat-long of the moved vertices folds the atlas (long chart triangles: measured on
        # jittered oblongs, 1-8 UV triangles): the atlas stays the paper's chart, as it does for
        # every vertex once the relaxation has moved them; it must be fold-free itself
        phi, theta = chart["phi"], chart["theta"]
        uv = atlas.corner_uv(T, theta, phi, chart["side"], path[0], path[-1])
        if (atlas.chart_areas(uv) <= 0).any():
            return
    out.update(P=P, phi=phi, theta=theta, route="paper+untwist" if untwisted else "paper+repair",
               repaired=int(moved.size))


def _parts_and_atlas(P, T, chart, start, south, north, frame, graph, cap_layers):
    """(labels, path, phi, theta, uv, info): the paper's parts and lat-long atlas when its chart
    (repaired or not) made the map; otherwise a lat-long atlas of the sphere itself with its poles
    at S and N and its seam on mesh edges (atlas.sphere_atlas), and parts around those poles and
    that seam (_seam_labels). graph = (edge adjacency, edges, edge_triangles table, areas)."""
    A, edges, table, _ = graph
    if start["route"] != "hierarchical":
        phi, theta = start["phi"], start["theta"]
        uv = atlas.corner_uv(T, theta, phi, chart["side"], south, north)
        return chart["labels"], chart["path"], phi, theta, uv, {}
    path, phi, theta, uv, info = atlas.sphere_atlas(P, T, south, north, frame, edges, dis.path_sides)
    return _seam_labels(T, south, north, path, A, cap_layers, table), path, phi, theta, uv, info


def _paper_report(V_in, T, start, chart, why, crushed, center, radius, q, rest):
    """report['paper_map']: what the paper's chart gave, honestly (quality keys None if no chart)."""
    if start["paper_P"] is not None:
        rep = quality.sphere_quality(V_in, T, center + radius * start["paper_P"], center, radius, rest)
    else:
        rep = dict.fromkeys(q)
    ok = start["route"] == "paper"
    fail = (f"{start['folded']} chart triangles folded or crushed on the sphere (det <= {VALID_DET:g}; "
            f"{start['inverted']} of them inverted)")
    if "untwisted_folded" in start:
        fail += f"; {' then '.join(map(str, start['untwisted_folded']))} once untwisted"
    if start["repaired"]:
        fail += f"; repaired locally by moving {start['repaired']} vertices"
    rep.update({
        "dissected": chart is not None or crushed > 0,
        "failure": None if ok else (fail if chart is not None else "; ".join(why[-2:])),
        "folded_or_crushed": start["folded"] if chart is not None else crushed,
        "repaired_vertices": start["repaired"],
        "flipped_before_untangle": start["folded"]})
    return rep
