"""The boundary map (paper, Sec. 2): closed genus-0 surface -> sphere, fold-free.

`map_surface` runs: mesh checks -> paper chart (dissection into caps, path, peel, shell; atlas
values for caps and path; Mooney-Rivlin membrane on the shell in the plane of stretch) -> sphere
(eq. 1) with a fold check (a tube's folded chart untwisted: atlas.untwist_theta; a few folds
repaired locally) -> if the chart still folds or is crushed, a start that is fold-free by
construction (core.embedding) -> optional flip-free relaxation on the sphere -> checks and report.
"""
import operator
import time
from dataclasses import dataclass, field, replace
import numpy as np
from scipy.sparse.csgraph import dijkstra

from .mesh import MeshError, check_closed_genus0, edge_table
from . import dissection as dis
from .dissection import DissectionError
from . import atlas, embedding, membrane, quality
from .linalg import dot, norm, one_blas_thread, row_norm, triangle_areas

SOUTH_CAP, NORTH_CAP, PEEL, SHELL = 0, 1, 2, 3
VALID_DET = 1e-11  # det[p0,p1,p2] on the unit sphere below this counts as folded
HEIGHT_TIE = 1e-9  # pole heights closer than this (the mesh scaled to a unit diagonal) tie
PART_NAMES = ("south cap", "north cap", "path peel", "shell")


CRUSHED = 1e-8    # Tutte-start area share / rest area share below this counts as crushed
# mean membrane energy density (on the sphere's metric) at which the chart stops: strain of a few
# percent, which the relaxation removes in a few steps
NEAR_ISOMETRIC = 1e-2
# a chart crushing fewer than this share of the triangles has its poles off the shape's ends,
# not protrusions off its band: it is retried at a graph diameter's ends (a tube always is)
CRUSH_RETRY = 0.05
# D^2 / area above which a tube is elongated: its chart is relaxed with the area term from the
# first step, as the membrane alone trades a long tube's area for angle
ELONGATED = 4.0


class ChartCrushed(DissectionError):
    """The chart is crushed: the Tutte start shrinks a protrusion exponentially, and the
    membrane's few flip-free steps cannot decompress it. Another pole pair crushes the same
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


@dataclass(frozen=True)
class MeshGraph:
    """The mesh's edge structure, built once per map and shared by every pole pair."""
    adjacency: object         # (n, n) sparse edge-length adjacency
    edges: np.ndarray         # (e, 2) sorted unique edges
    table: tuple              # mesh.edge_triangles: (edges, tri_edge, edge_tris)
    areas: np.ndarray         # (m,) triangle areas


@dataclass(frozen=True)
class Chart:
    """The paper's chart for one pole pair: the dissection and the atlas values."""
    path: np.ndarray          # vertex indices S..N (the meridian theta = 0)
    phi: np.ndarray           # (n,) latitudes
    theta: np.ndarray         # (n,) longitudes
    side: np.ndarray          # (m,) dissection.path_sides: +1 left of the path, -1 right, 0 off it
    labels: np.ndarray        # (m,) SOUTH_CAP / NORTH_CAP / PEEL / SHELL
    frame: np.ndarray         # (3, 3) pole frame
    layers: tuple             # (KS, KN) rings per cap
    newton_iterations: int    # membrane steps in the plane
    rest_degenerate: int      # shell triangles given an equilateral rest shape
    caps: tuple               # ((n,) bool, (n,) bool) vertices within each cap


@dataclass(frozen=True)
class _Caps:
    """The caps and path of one pole pair, laid out on the sphere without folding."""
    dS: np.ndarray            # hop distance from the south pole
    dN: np.ndarray
    KS: int
    KN: int
    path: np.ndarray
    phi: np.ndarray
    theta: np.ndarray
    frame: np.ndarray
    capS: np.ndarray          # (m,) triangles of the south cap
    capN: np.ndarray


@dataclass(frozen=True)
class _Band:
    """The band between the caps, cut open along the path: the shell's plane problem."""
    Tl: np.ndarray            # (k, 3) band triangles on the band's own vertices
    orig: np.ndarray          # (nb,) mesh vertex of each band vertex (path vertices twice)
    fixed: np.ndarray         # (nb,) on the rectangle's sides
    Xfix: np.ndarray          # (nb, 2) the rectangle's boundary values
    W: float                  # rectangle width (band area / height)
    H: float                  # rectangle height (path length between the caps)
    phS: float                # latitudes of the rectangle's bottom and top
    phN: float
    table: tuple = None       # (edges, tri_edge) of Tl (mesh.edge_table's)


def _cap_latitudes(V, T, path, dS, dN, KS, KN, tri_area):
    """Latitudes of the path vertices: ring k of a cap at the latitude whose spherical cap has
    the surface's area share of the cap's first k layers (equal-area rings, the paper's
    "phi = k Delta" with Delta chosen per ring); the band's path vertices by arc length between
    the two outer rings, as in the paper. By arc length along the whole path, a pole with one
    short edge among long ones put its ring at a tiny latitude (docs/tuning.md)."""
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


def _cap_rings(T, graph, dS, dN, north, south, cap_layers):
    """(K, rings): the most layers (up to cap_layers) per cap whose rings are simple cycles and
    whose caps do not touch."""
    K = {"S": min(cap_layers, int(dS[north]) - 1), "N": min(cap_layers, int(dN[south]) - 1)}
    rings = {}
    for side, d in (("S", dS), ("N", dN)):
        while True:
            if K[side] < 1:
                raise DissectionError("poles are too close for caps")
            try:
                rings[side] = dis.cap_rings(T, d, K[side], graph.edges)
                break
            except DissectionError:
                K[side] -= 1
    while ((dS <= K["S"]) & (dN <= K["N"])).any():
        big = "S" if K["S"] >= K["N"] else "N"
        if K[big] == 1:
            raise DissectionError("the caps touch even with one layer each")
        K[big] -= 1
    return K, rings


def _lay_out_caps(V, T, graph, south, north, cap_layers):
    """The caps, the path and their atlas values; a cap whose rings fold on the sphere loses
    its outer ring until none folds. Returns _Caps or raises DissectionError."""
    n = V.shape[0]
    dS, dN = dis.bfs_distance(graph.adjacency, south), dis.bfs_distance(graph.adjacency, north)
    K, rings = _cap_rings(T, graph, dS, dN, north, south, cap_layers)
    for _ in range(2 * cap_layers + 2):
        KS, KN = K["S"], K["N"]
        path = dis.band_path(graph.adjacency, T, dS, dN, KS, KN, south, north)
        phi_path = _cap_latitudes(V, T, path, dS, dN, KS, KN, graph.areas)
        frame = _frame(V, south, north, path)
        phi = np.zeros(n); theta = np.zeros(n)
        phi[path] = phi_path
        # caps: ring k at the latitude of its path vertex, theta by arc length from it
        for side, kk in (("S", KS), ("N", KN)):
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
    return _Caps(dS, dN, KS, KN, path, phi, theta, frame, capS, capN)


def _parts(T, caps, table):
    """(m,) labels: the caps, the path peel (band triangles at a path vertex) and the shell,
    made a topological disc."""
    band = ~(caps.capS | caps.capN)
    labels = np.where(caps.capS, SOUTH_CAP, np.where(caps.capN, NORTH_CAP, SHELL))
    on_path = np.zeros(len(caps.phi), dtype=bool); on_path[caps.path] = True
    labels[band & on_path[T].any(axis=1)] = PEEL
    return dis.make_shell_disc(T, labels, SHELL, PEEL, table=table)


def _cut_band(V, T, caps, side, tri_area):
    """The band between the caps cut open along the path (the path's band vertices get a copy
    on its left side) with the paper's rectangle as its boundary values."""
    n = V.shape[0]
    band = ~(caps.capS | caps.capN)
    pm = caps.path[caps.KS:len(caps.path) - caps.KN]
    Tb = T[band].copy()
    copy_of = np.full(n, -1); copy_of[pm] = n + np.arange(pm.size)
    left = side[band] > 0
    Tb[left] = copy_of[Tb[left]]
    used, Tl = np.unique(Tb, return_inverse=True)
    Tl = Tl.reshape(-1, 3)
    orig = np.where(used < n, used, pm[np.clip(used - n, 0, pm.size - 1)])
    th_b = np.where(used >= n, 2 * np.pi, caps.theta[orig])
    ph_b = caps.phi[orig]
    on_path = np.zeros(n, dtype=bool); on_path[caps.path] = True
    pathv = on_path[orig]
    fixed = (caps.dS[orig] == caps.KS) | (caps.dN[orig] == caps.KN) | pathv
    th_b[pathv & (used < n)] = 0.0
    phS, phN = caps.phi[pm[0]], caps.phi[pm[-1]]
    H = float(np.linalg.norm(np.diff(V[pm], axis=0), axis=1).sum())
    W = float(tri_area[band].sum()) / H
    Xfix = np.stack([th_b / (2 * np.pi) * W, (ph_b - phS) / (phN - phS) * H], axis=1)
    return _Band(Tl, orig, fixed, Xfix, W, H, phS, phN, edge_table(Tl)[:2])


def _tutte_start(V, band, material):
    """The band's Tutte start, checked for crushed triangles, then reweighted: (X, its
    factorised Laplacian, rest shapes B, rest areas, degenerate rest shapes)."""
    Tl, orig, fixed = band.Tl, band.orig, band.fixed
    ew = membrane.edge_weights(Tl, V[orig], band.table[0])      # for both Tutte maps
    X, lap_solve = membrane.tutte(orig.size, Tl, np.flatnonzero(fixed), band.Xfix[fixed], V[orig], ew)
    B, Ar, n_deg = membrane.rest_shapes(V[orig], Tl)
    e1, e2 = X[Tl[:, 1]] - X[Tl[:, 0]], X[Tl[:, 2]] - X[Tl[:, 0]]
    if not np.isfinite(membrane.plane_energy(X, Tl, B, Ar, material)):
        flat = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] <= 0
        if fixed[Tl[flat]].all(axis=1).any():   # a chord on the rectangle's side: other poles may do
            raise DissectionError("the Tutte start has a degenerate triangle (a chord on the rectangle's side)")
        raise ChartCrushed(f"the Tutte start crushes {int(flat.sum())} triangles to zero area",
                           int(flat.sum()))
    share = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / (band.W * band.H)
    crushed = int((share < CRUSHED * Ar / Ar.sum()).sum())
    if crushed:
        raise ChartCrushed(f"the Tutte start crushes {crushed} triangles below {CRUSHED:g} of their "
                           "area share", crushed)
    X = membrane.tutte_reweighted(X, Tl, np.flatnonzero(fixed), V[orig], weights=ew)
    return X, lap_solve, B, Ar, n_deg


def _sphere_metric(band, R):
    """metric(X) for solve_plane: eq. (1) takes the plane (x, y) to theta = 2 pi x / W,
    phi = phS + (phN - phS) y / H, so the sphere of radius R has the metric diag(a, b),
    a = 2 pi R sin(phi) / W, b = R (phN - phS) / H, per triangle at its mean latitude. In the
    plane's own metric the membrane's minimum is not the sphere's (the band keeps its width up
    to the caps, where the sphere's circles shrink)."""
    W, H, phS, phN = band.W, band.H, band.phS, band.phN
    b_y = R * (phN - phS) / H

    def metric(X):
        a = (2 * np.pi * R / W) * np.sin(phS + X[:, 1].take(band.Tl).mean(axis=1) * ((phN - phS) / H))
        return np.stack([a, a, np.full_like(a, b_y), np.full_like(a, b_y)], axis=1)
    return metric


def _chart(V, T, south, north, cap_layers, material, prog, graph):
    """The paper's chart for one pole pair (Chart), or DissectionError / ChartCrushed."""
    caps = _lay_out_caps(V, T, graph, south, north, cap_layers)
    prog("dissection", 1.0)
    side = dis.path_sides(T, caps.path)
    labels = _parts(T, caps, graph.table)
    band = _cut_band(V, T, caps, side, graph.areas)
    prog("shell: Tutte start", 0.0)
    X, lap_solve, B, Ar, n_deg = _tutte_start(V, band, material)
    prog("shell: membrane", 0.0)
    # the membrane measures strain as it will be on the sphere (4 pi R^2 = the surface's area)
    metric = _sphere_metric(band, np.sqrt(float(graph.areas.sum()) / (4 * np.pi)))
    free = ~band.fixed
    X, iters, _ = membrane.solve_plane(X, band.Tl, free, B, Ar, material, precond=lap_solve,
                                       progress=lambda f: prog("shell: membrane", f),
                                       metric=metric, done=NEAR_ISOMETRIC * float(Ar.sum()),
                                       table=band.table)
    phi, theta = caps.phi.copy(), caps.theta.copy()
    theta[band.orig[free]] = 2 * np.pi * X[free, 0] / band.W
    phi[band.orig[free]] = band.phS + X[free, 1] / band.H * (band.phN - band.phS)
    return Chart(path=caps.path, phi=phi, theta=theta, side=side, labels=labels, frame=caps.frame,
                 layers=(caps.KS, caps.KN), newton_iterations=iters, rest_degenerate=n_deg,
                 caps=(caps.dS <= caps.KS, caps.dN <= caps.KN))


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
    `tips` if already counted) whose geodesic length D between the diameter's ends is long for
    its area, D^2 / area > ELONGATED (cigars and coils, not round shapes). The diameter is one of
    hops, which follows the geometry on an evenly sampled mesh."""
    if (dis.branch_tips(A, pair[1]) if tips is None else tips) != 1:
        return False
    D = float(dijkstra(A, indices=pair[1])[pair[0]])
    return D * D > ELONGATED * area


@dataclass(frozen=True)
class _ChartSearch:
    """What the search for the paper's chart found."""
    chart: Chart = None       # None: no pole pair dissected, or the chart crushed
    pairs: list = None        # the pole pairs, in the order tried
    why: list = None          # why the pairs before failed
    crushed: int = 0          # triangles the crushed chart crushed
    retried: bool = False     # the chart is the crush retry's, at a graph diameter's ends
    elongated: bool = False   # an elongated tube (_elongated_tube)


def _find_chart(V, T, pairs, graph, cap_layers, material, prog, auto):
    """The paper's chart for the first pole pair that dissects. A failed dissection costs
    milliseconds and moves on to the next pair. A crushed chart stops: another pair crushes the
    same protrusions. Only a chart that crushes fewer than CRUSH_RETRY of the triangles, or one
    of a tube (a single branch tip seen from the diameter's end), gets one more try at the ends
    of a graph diameter. `auto`: the poles are the map's choice (the last pair is the
    diameter's), and an elongated tube is charted at its diameter's ends first."""
    retry = pairs[-1] if auto else None
    diam = retry or _diameter(graph.adjacency, pairs[0][0])
    tips = dis.branch_tips(graph.adjacency, diam[1])      # 1: a tube, seen from the diameter's end
    elongated = _elongated_tube(graph.adjacency, diam, float(graph.areas.sum()), tips)
    if elongated and retry is not None:
        # the principal axis's extremes sit on a coil's end rings, off its tips: its chart folds more
        pairs = [retry] + [p for p in pairs if set(p) != set(retry)]
    why, crushed = [], 0
    for s, nn in pairs:
        try:
            return _ChartSearch(_chart(V, T, s, nn, cap_layers, material, prog, graph), pairs, why,
                                elongated=elongated)
        except ChartCrushed as e:
            why.append(str(e))
            crushed = e.count
            if retry is not None and {s, nn} != set(retry) and (e.count < CRUSH_RETRY * len(T) or tips == 1):
                try:
                    chart = _chart(V, T, *retry, cap_layers, material, prog, graph)
                    return _ChartSearch(chart, pairs, why, crushed, True, elongated)
                except DissectionError as e2:
                    why.append(str(e2))
            break
        except DissectionError as e:
            why.append(str(e))
    return _ChartSearch(None, pairs, why, crushed, False, elongated)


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
    the rest, made a disc. A = the mesh's edge adjacency, table = its mesh.edge_triangles."""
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
# hierarchical route and in its start's whole-level steps (past the paper): the membrane alone
# shrinks long limbs; off on the paper route, where it costs angle
RELAX_AREA = 64.0
RELAX_REWEIGHT = 10     # newton_sphere's preconditioner refresh period
# steps over which the hierarchical route's stop averages the decrease: from the crushed start a
# single small step is often a stall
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
# atlas.untwist_theta's modes, in the order tried: the harmonic one follows the tube's own
# geometry, the columns one the mesh's columns (a coil swept with Frenet frames)
UNTWIST_MODES = (False, True)


@one_blas_thread
def map_surface(vertices, triangles, *, axis=None, poles=None, cap_layers=3, area_ratio=1.0,
                material=(1.0, 0.1), relax=True, relax_time=None, relax_area=None, progress=None):
    """Map a closed genus-0 triangle mesh onto a sphere without folds (paper Sec. 2).

    Parameters
    ----------
    vertices : (n, 3) float array; triangles : (m, 3) int array (a closed, oriented or not,
        2-manifold genus-0 surface; coincident boundary vertices are welded).
    axis : None, 'x', 'y', 'z' or a 3-vector. The poles are the extremes along it; None: the
        principal axis (z for a round or cubic mesh), or a graph diameter's ends on an elongated
        tube (_elongated_tube).
    poles : (south, north) input vertex indices, instead of axis.
    cap_layers : rings per pole cap (the paper's K = 3), fewer where a cap cannot have them.
    area_ratio : lambda in 4 pi r^2 = lambda A, the sphere's area against the surface's.
    material : (C10, C01), Mooney-Rivlin constants; only their ratio matters (no forces act).
    relax : run the flip-free relaxation on the sphere after the paper's chart.
    relax_time : None, or a wall-clock cap in seconds on the relaxation, which then runs to
        convergence (an energy plateau with area p95 at most FAIR_AREA_P95) or to the cap;
        report['time_limited'] says whether the cap cut it. None: no clock at all; the budget is
        counted in steps from the mesh (relax_budget), so the same input gives the same map on
        any machine.
    relax_area : weight (per C10) of an area term kappa (log chord area ratio)^2 in the
        relaxation. None: RELAX_AREA on the hierarchical route, on a tube's chart at least
        TUBE_AREA_PER_STRETCH times its median stretch, on the paper route only for a map still
        past FAIR_AREA_P95 at its budget; 0 turns it off.
    progress : callable(stage, fraction) or None.

    Returns
    -------
    SurfaceMap, whose report gives the repairs made to the mesh, the quality of the map and of
    the paper's chart ('paper_map'), the route ('path'), why the relaxation stopped ('relax')
    and the seconds per stage (the only part that depends on the machine).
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
    graph = MeshGraph(*dis.adjacency(len(V), T, V, edges=table[0]), table, triangle_areas(V, T))
    pairs = _pole_pairs(V, T, axis, poles, graph.adjacency, vertex_map)
    secs["check"] = time.perf_counter() - tic

    tic = time.perf_counter()
    found = _find_chart(V, T, pairs, graph, cap_layers, material, prog, axis is None and poles is None)
    secs["dissection+shell"] = time.perf_counter() - tic
    tic = time.perf_counter()
    B, Ar, _ = membrane.rest_shapes(V, T, np.sqrt(4 * np.pi / float(graph.areas.sum())))
    # a tube's chart: from the crush retry, or of an elongated tube
    tube = found.chart is not None and (found.retried or found.elongated)
    # the hierarchical route's area weight, in its start's whole-level steps and its relaxation
    kappa = RELAX_AREA if relax_area is None else float(relax_area)
    start = _sphere_start(V, T, found.chart, found.pairs, material, prog, kappa * material[0],
                          untwist=(B, Ar) if tube else None)
    secs["sphere"] = time.perf_counter() - tic

    P, relax_info = start.P, None
    if relax:
        tic = time.perf_counter()
        P, relax_info = _relax_start(start, found, graph.table, T, (B, Ar), material, kappa,
                                     (relax_area, relax_time), prog, tube)
        secs["relax"] = time.perf_counter() - tic
    tic = time.perf_counter()
    m, aw, atlas_info = _surface_map(V_in, T, P, start, found, graph, cap_layers, area_ratio,
                                     poles is not None)
    m.vertex_map = vertex_map
    m.report = _report(m, aw, info, start, found, relax_info, atlas_info)
    secs["atlas+report"] = time.perf_counter() - tic
    secs["total"] = time.perf_counter() - t_start
    m.report["seconds"] = secs
    prog("done", 1.0)
    return m


def _relax_start(start, found, table, T, rest, material, kappa, options, prog, tube):
    """The relaxation of the start with map_surface's area weight and budget: (P, report).
    rest = (B, areas) of T; options = map_surface's (relax_area, relax_time)."""
    (B, Ar), (relax_area, relax_time) = rest, options
    hier = start.route == "hierarchical"
    if tube and relax_area is None and not hier:
        kappa = _tube_area_weight(start.P, T, B, Ar, material, kappa)
    # the area term from the first step on the hierarchical route, on a chart from the crush
    # retry and on an elongated tube's (the membrane alone trades their area for angle)
    area = relax_area if relax_area is not None else (kappa if hier or tube else None)
    chart_steps = CHART_SETUP_STEPS + (found.chart.newton_iterations if found.chart is not None else 0)
    budget = relax_budget(len(T), chart_steps + (START_STEPS if hier else 0.0), relax_time)
    return _relax(start.P, T, B, Ar, material, start.route, kappa, area, budget, prog, table)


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
        # the area run goes on from the first run's map: it keeps that run's factorisation
        setup = membrane.relax_setup(P / np.linalg.norm(P, axis=1, keepdims=True), T, B, table)
        run = lambda X, k, **kw: membrane.newton_sphere(
            X, T, B, Ar, material, membrane.RelaxOptions(area=k * material[0], **base, **kw),
            progress=lambda f: prog("relaxing on the sphere", f), table=table, setup=setup)
        P, info, _ = run(P, 0.0 if paper_only else kappa, time_budget=budget.time_cap,
                         soft_steps=budget.soft_steps, max_steps=budget.max_steps,
                         hand_back=paper_only and soft)
        info["area_term_from"] = None if paper_only or kappa == 0 else 0
        if paper_only and (info["stopped"] == "not good enough"
                           or info["stopped"] == "converged" and not fair(P)):
            # the paper's membrane alone spreads area unevenly on elongated shapes: past the
            # budget, or at such a plateau, the map relaxes on with the area term
            P, info = _area_run(run, P, P_start, info, budget, kappa, start_fair)
    if start_fair and P is not P_start and not fair(P):
        # thin tubes: the membrane trades area for angle; a start within the target is kept
        P, info["start_kept"] = P_start, True
    info.update(seconds=time.perf_counter() - tic, soft_budget=budget.soft_steps if soft else None,
                max_steps=budget.max_steps)
    return P, info


def _area_run(run, P, P_start, info, budget, kappa, start_fair):
    """The area-term run that goes on from the paper-membrane run's map P (its report `info`):
    (P, the joined report). From a start within the area target it gets only the soft budget
    left, and none when less than a step is left: the start is the map then (_relax keeps it)."""
    max_steps = max(budget.max_steps - info["steps"], 1)
    if start_fair and np.isfinite(budget.soft_steps):
        max_steps = int(min(max_steps, budget.soft_steps - info["steps"]))
        if max_steps < 1:
            return P_start, dict(info, start_kept=True)
    cap = None if budget.time_cap is None else max(budget.time_cap - info["seconds"], 1e-3)
    P, more, _ = run(P, kappa, time_budget=cap, soft_steps=0.0, max_steps=max_steps)
    return P, dict(more, steps=info["steps"] + more["steps"], area_term_from=info["steps"],
                   energy_start=info["energy_start"], energies=info["energies"] + more["energies"])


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
    like s, the area term's like kappa log J, so at a fixed kappa a thin tube, whose rings are
    stretched round the sphere, is drawn into the poles where the rings are short."""
    return max(kappa, TUBE_AREA_PER_STRETCH * float(np.median(membrane.sphere_stretch(P, T, B, Ar, material))))


@dataclass
class Start:
    """The map's start on the unit sphere and how it was made."""
    P: np.ndarray = None          # (n, 3) fold-free start, or None while none is found
    route: str = "paper"          # 'paper', 'paper+repair', 'paper+untwist' or 'hierarchical'
    south: int = 0
    north: int = 0
    frame: np.ndarray = None      # (3, 3) pole frame
    paper_P: np.ndarray = None    # the paper chart's sphere (eq. 1), folded or not; None: no chart
    phi: np.ndarray = None        # the atlas values of the paper routes
    theta: np.ndarray = None
    folded: int = 0               # chart triangles with det <= VALID_DET
    inverted: int = 0             # ... with det <= 0
    repaired: int = 0             # vertices the local repair moved
    untwisted_folded: list = None  # folds left per untwist mode tried (tubes), or None
    embedding: dict = field(default_factory=dict)   # embedding.embed's info (hierarchical)


def _sphere_start(V, T, chart, pairs, material, prog, area=0.0, untwist=None):
    """The sphere of eq. (1) with its fold check: the paper's chart if every chord triangle has
    det > VALID_DET; if a few fold, the chart repaired locally (_repair) when that leaves the
    sphere and an atlas fold-free; else (many folds, crushed, or no chart) the fold-free start of
    core.embedding, once. `area`: the weight of the area term in its whole-level membrane steps
    (embedding.embed's kappa). A tube's chart (`untwist` = the rest shapes (B, area)) that folds
    is untwisted before the repair (atlas.untwist_theta). Returns a Start."""
    if chart is not None:
        start = _chart_start(T, chart, untwist)
    else:
        s, nn = pairs[0]
        start = Start(south=s, north=nn, frame=_frame(V, s, nn, np.array([s, nn])))
    if start.P is None:
        prog("fold-free start", 0.0)
        P, info = embedding.embed(T, len(V), V, material, kappa=area,
                                  progress=lambda f: prog("fold-free start", f))
        start = replace(start, P=_face_like_object(P, V), route="hierarchical", embedding=info)
    return start


def _chart_start(T, chart, untwist):
    """The chart's sphere with its fold check, untwist (tubes) and local repair: a Start whose
    P is None if all of them leave folds."""
    paper_P = atlas.to_sphere(chart.phi, chart.theta, chart.frame, np.zeros(3), 1.0)
    det = quality.chord_orientation(paper_P, T)
    # a NaN determinant (a non-finite chart) counts as folded and inverted, never as valid
    start = Start(paper_P=paper_P, phi=chart.phi, theta=chart.theta, folded=int((~(det > VALID_DET)).sum()),
                  inverted=int((~(det > 0)).sum()), south=int(chart.path[0]), north=int(chart.path[-1]),
                  frame=chart.frame)
    if start.folded == 0:
        return replace(start, P=paper_P)
    base = paper_P
    if untwist is not None and np.isfinite(chart.phi).all() and np.isfinite(chart.theta).all():
        # a tube's chart folds where its rings twist (atlas.untwist_theta): untwisted, in the
        # sphere's harmonic way first, then with the mesh's columns made meridians
        best, counts = start.folded, []
        for columns in UNTWIST_MODES:
            th = atlas.untwist_theta(T, chart.phi, chart.theta, *chart.caps, *untwist, columns=columns)
            P_u = atlas.to_sphere(chart.phi, th, chart.frame, np.zeros(3), 1.0)
            folded = int((~(quality.chord_orientation(P_u, T) > VALID_DET)).sum())
            counts.append(folded)
            if folded < best:
                base, best = P_u, folded
            if folded == 0:
                return replace(start, P=P_u, route="paper+untwist", untwisted_folded=counts)
        start = replace(start, untwisted_folded=counts)
    fixed = _repair(T, chart, base, untwisted=base is not paper_P)
    return start if fixed is None else replace(start, **fixed)


def _repair(T, chart, base, untwisted=False):
    """The local repair of a folded chart: dict(P, phi, theta, route, repaired), or None. First a
    Floater map of the folded patch in its gnomonic chart (atlas.untangle_gnomonic), else kernel
    moves (atlas.repair_folds); the Floater map first, as the relaxation then needs fewer steps.
    The atlas is the lat-long of the repaired sphere if that is fold-free, else the paper's chart
    itself; the repair is kept only if one of them is fold-free."""
    path = chart.path
    # an untwisted start's atlas is the chart, whatever moves: only the poles are kept
    fixed = path[[0, -1]] if untwisted else path
    P = atlas.untangle_gnomonic(base, T, fixed, VALID_DET)
    if P is None:
        P = atlas.repair_folds(base, T, fixed, VALID_DET)
    if P is None:
        return None
    # the Floater correction also moves vertices away from the folds by round-off only
    moved = np.flatnonzero(np.linalg.norm(P - base, axis=1) > 1e-9)
    local = P[moved] @ chart.frame.T
    phi, theta = chart.phi.copy(), chart.theta.copy()
    phi[moved] = np.arccos(np.clip(-local[:, 2], -1.0, 1.0))
    theta[moved] = np.mod(np.arctan2(local[:, 1], local[:, 0]), 2 * np.pi)
    uv = atlas.corner_uv(T, theta, phi, chart.side, path[0], path[-1])
    if untwisted or (atlas.chart_areas(uv) <= 0).any():
        # the lat-long of moved vertices can fold the atlas (long chart triangles): the atlas
        # stays the paper's chart, as it does once the relaxation has moved the vertices
        phi, theta = chart.phi, chart.theta
        uv = atlas.corner_uv(T, theta, phi, chart.side, path[0], path[-1])
        if (atlas.chart_areas(uv) <= 0).any():
            return None
    return dict(P=P, phi=phi, theta=theta, route="paper+untwist" if untwisted else "paper+repair",
                repaired=int(moved.size))


def _surface_map(V_in, T, P, start, found, graph, cap_layers, area_ratio, poles_given):
    """(SurfaceMap without report and vertex_map, input triangle areas, atlas info) of the
    unit-sphere map P: the sphere of eq. (1), its parts and its atlas."""
    aw = triangle_areas(V_in, T)
    radius = float(np.sqrt(area_ratio * aw.sum() / (4 * np.pi)))
    tri_c = (V_in[T[:, 0]] + V_in[T[:, 1]] + V_in[T[:, 2]]) / 3
    center = (tri_c * aw[:, None]).sum(axis=0) / aw.sum()
    south, north, frame = start.south, start.north, start.frame
    if start.route == "hierarchical":
        P, nearest = _south_down(P, south, frame)
        north = north if poles_given else nearest
    chart = found.chart
    if start.route != "hierarchical":
        phi, theta, labels, path = start.phi, start.theta, chart.labels, chart.path
        uv = atlas.corner_uv(T, theta, phi, chart.side, south, north)
        atlas_info = {}
    else:
        # a lat-long atlas of the sphere itself with its poles at S and N and its seam on mesh
        # edges, and parts around those poles and that seam
        path, phi, theta, uv, atlas_info = atlas.sphere_atlas(P, T, south, north, frame, graph.edges,
                                                              dis.path_sides)
        labels = _seam_labels(T, south, north, path, graph.adjacency, cap_layers, graph.table)
    m = SurfaceMap(vertices=V_in, triangles=T, sphere=center + radius * P, center=center,
                   radius=radius, phi=phi, theta=theta, uv=uv,
                   labels=np.asarray(labels, dtype=np.int64), south=int(south), north=int(north),
                   path=np.asarray(path, dtype=np.int64), frame=frame)
    return m, aw, atlas_info


def _report(m, aw, info, start, found, relax_info, atlas_info):
    """report: the mesh repairs (info), the returned map's quality, and how it was made (aw: the
    input's triangle areas; relax_info None: not relaxed)."""
    relaxed = relax_info is not None
    relax_info = relax_info if relaxed else dict(steps=0, stopped="relax=False")
    T, V_in, chart = m.triangles, m.vertices, found.chart
    rep = dict(info)
    rest = quality.rest_measures(V_in, T, aw)
    q = quality.sphere_quality(V_in, T, m.sphere, m.center, m.radius, rest)
    rep.update(q)
    # 'paper' (the paper's chart), 'paper+repair' (its few folds repaired locally: _repair),
    # 'paper+untwist' (a tube's twisted chart untwisted) or 'hierarchical' (core.embedding)
    rep["path"] = start.route
    rep["paper_map"] = _paper_report(m, start, found, q, rest)
    rep["relaxed"] = relaxed
    rep["layers"] = tuple(int(k) for k in chart.layers) if chart is not None else (0, 0)
    rep["newton_iterations"] = int(chart.newton_iterations) if chart is not None else 0
    rep["relax_iterations"] = int(relax_info["steps"])
    rep["relax"] = relax_info
    # the caller's relax_time cut the relaxation: the map depends on the machine's speed
    rep["time_limited"] = bool(relax_info.get("time_limited", False))
    # the chart is from the ends of a graph diameter (CRUSH_RETRY): why the first pair was not used
    rep["crush_retry"] = found.why[-1] if found.retried else None
    # a tube's folded chart untwisted (atlas.untwist_theta): its folds per mode tried, else None
    rep["untwisted_folded"] = start.untwisted_folded
    rep["embedding_levels"] = int(start.embedding.get("levels", 0))
    rep["untangled_triangles"] = 0      # kept for readers of older reports: always 0
    rep["subdivided_for_layout"] = 0
    rep["uv_flipped"] = int((atlas.chart_areas(m.uv) <= 0).sum())
    rep["atlas"] = atlas_info
    return rep


def _paper_report(m, start, found, q, rest):
    """report['paper_map']: what the paper's chart gave, honestly (quality keys None if no chart)."""
    if start.paper_P is not None:
        rep = quality.sphere_quality(m.vertices, m.triangles, m.center + m.radius * start.paper_P,
                                     m.center, m.radius, rest)
    else:
        rep = dict.fromkeys(q)
    chart = found.chart
    fail = (f"{start.folded} chart triangles folded or crushed on the sphere (det <= {VALID_DET:g}; "
            f"{start.inverted} of them inverted)")
    if start.untwisted_folded is not None:
        fail += f"; {' then '.join(map(str, start.untwisted_folded))} once untwisted"
    if start.repaired:
        fail += f"; repaired locally by moving {start.repaired} vertices"
    rep.update({
        "dissected": chart is not None or found.crushed > 0,
        "failure": None if start.route == "paper" else (fail if chart is not None else "; ".join(found.why[-2:])),
        "folded_or_crushed": start.folded if chart is not None else found.crushed,
        "repaired_vertices": start.repaired,
        "flipped_before_untangle": start.folded})
    return rep
