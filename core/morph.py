"""Morphing between two objects through their common sphere.

The paper (Patro, Voruganti, Dasgupta, Basu, "Domain Mapping using Nonlinear Finite Element
Formulation") names morphing as the first use of a domain map: a dog face turns into a cat face
once both are mapped onto the same sphere.  This module implements that recipe:

1. Both sphere images are normalised to unit spheres about their own centres.
2. They are aligned by a rotation: by default the one taking the source's south pole, north pole
   and theta = 0 meridian onto the target's (``align='poles'``); optionally the rotation that best
   brings landmark vertex pairs together (least-squares Kabsch fit, then a Gauss-Newton refinement
   on the geodesic angles).
3. Every rotated source direction is located in the target's spherical triangulation by casting a
   ray from the centre.  The surface map is a bijection, so the ray meets exactly one (chord)
   triangle; its barycentric coordinates applied to the target's *original* vertex positions give
   a point on the target's surface.

The result is one point on the target surface per source vertex: a shape key on A that sits on B,
even when A and B have different vertex counts and connectivity.

Frames.  ``points`` (and ``morph_targets``) are in the *target's* coordinates: they lie exactly on
the target surface as given, i.e. B as B is modelled, and that is what the add-on's last shape key
uses (the alignment rotation decides the correspondence and shows in the in-between frames,
never in the end shape).  ``to_source_frame`` (and ``MorphResult.source_points``) is the
rigid map  x -> c_A + R^T (x - c_B)  into A's sphere frame (the alignment undone about c_B, c_B
moved onto c_A), for callers that want B posed like A's sphere; it is not the end shape.

``morph_targets`` returns the points only (the API external checks call); ``morph`` returns a
``MorphResult`` with the rotation and a report (landmark residuals, coverage gap, ray-location
statistics).
"""
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from .volume import inv3, det3

__all__ = ["morph_targets", "morph", "MorphResult", "alignment", "pole_frame", "locate_on_sphere", "to_source_frame",
           "closest_point_on_triangles", "point_mesh_distance", "coverage_gap", "unit", "directions",
           "axis_angle"]

_EPS_COEF = 1e-12     # ray/triangle inclusion slack on the vertex-basis coefficients
_DEG = 180.0 / np.pi


@dataclass
class MorphResult:
    points: np.ndarray          # (n_source,3) positions on the target surface
    rotation: np.ndarray        # (3,3) maps source unit directions onto target unit directions
    triangle: np.ndarray        # (n_source,) target triangle hit by each ray
    barycentric: np.ndarray     # (n_source,3) weights on the corners of that triangle
    sphere_points: np.ndarray   # (n_source,3) rotated source image on target's sphere (TARGET frame)
    report: dict = field(default_factory=dict)
    # points in the SOURCE's frame (c_A + R^T (points - c_B)): the final key of a shape-key morph
    # on A whose intermediate key is A's own sphere ``source.sphere`` (see module docstring).
    source_points: np.ndarray = None


# ----------------------------------------------------------------------------------------------
# small geometry functions

def unit(x, axis=-1):
    """x scaled to unit length along `axis` (zero vectors stay zero)."""
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def directions(sm):
    """Unit-sphere image of a SurfaceMap, about its own centre."""
    return unit(np.asarray(sm.sphere, float) - np.asarray(sm.center, float))


def _bbox_diag(V):
    V = np.asarray(V, float)
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def _angles(a, b):
    # atan2 form stays accurate for tiny and near-antipodal angles, unlike arccos of the dot.
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("ij,ij->i", a, b))


def axis_angle(axis, angle):
    """The rotation matrix of `angle` radians about `axis` (Rodrigues)."""
    k = unit(np.asarray(axis, float))
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _expm_so3(w):
    t = float(np.linalg.norm(w))
    if t < 1e-300:
        return np.eye(3)
    return axis_angle(w / t, t)


# ----------------------------------------------------------------------------------------------
# alignment

def pole_frame(sm):
    """Orthonormal frame (rows x, y, z) of a map's unit sphere image: z from S to N, x towards the
    theta = 0 meridian.

    Built from the sphere image itself rather than ``sm.frame`` (a world-space frame of the input
    mesh), so it is independent of how the surface pipeline orients its sphere and of its theta
    handedness: z and x alone fix the rotation between two such frames.
    """
    U = directions(sm)
    uS, uN = U[int(sm.south)], U[int(sm.north)]
    z = uN - uS
    if np.linalg.norm(z) < 1e-9:    # coincident poles cannot define an axis; use the S direction
        z = -uS
    z = unit(z)
    path = np.asarray(sm.path, int)
    inner = path[(path != int(sm.south)) & (path != int(sm.north))]
    x = None
    if len(inner):
        # Mean over the whole meridian, not one middle vertex: robust to a path that bunches
        # near one pole.
        p = U[inner] - np.outer(U[inner] @ z, z)
        p = p[np.linalg.norm(p, axis=1) > 1e-9]
        if len(p):
            x = unit(p).sum(axis=0)
            x = x - (x @ z) * z
            if np.linalg.norm(x) < 1e-9:
                x = None
    if x is None:
        x = _meridian_from_theta(U, z, np.asarray(sm.theta, float))
    x = unit(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _meridian_from_theta(U, z, theta):
    """theta = 0 direction from all vertices when the path has no interior vertex: least squares
    fit of e_i = cos(theta_i) x + sin(theta_i) y over the equatorial projections e_i (either theta
    handedness fits, only x is kept)."""
    p = U - np.outer(U @ z, z)
    s = np.linalg.norm(p, axis=1)
    ok = s > 1e-6
    e = p[ok] / s[ok, None]
    A = np.stack([np.cos(theta[ok]), np.sin(theta[ok])], axis=1)
    coef, *_ = np.linalg.lstsq(A * s[ok, None], e * s[ok, None], rcond=None)
    x = coef[0] - (coef[0] @ z) * z
    if np.linalg.norm(x) < 1e-12:   # no usable theta: any direction orthogonal to z
        x = np.cross(z, np.eye(3)[np.argmin(np.abs(z))])
    return x


def _poles_rotation(source, target):
    Fs, Ft = pole_frame(source), pole_frame(target)
    # Rows are axes: Fs maps world -> frame coordinates, Ft^T maps them back into target's world.
    return Ft.T @ Fs


def _kabsch(A, B, w=None):
    """Rotation R minimising sum w |R a - b|^2 (proper rotation: reflection guarded)."""
    w = np.ones(len(A)) if w is None else np.asarray(w, float)
    H = (A * w[:, None]).T @ B
    Uh, s, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ Uh.T)) or 1.0
    D = np.diag([1.0, 1.0, d])
    return Vt.T @ D @ Uh.T, s


def _refine_geodesic(R, A, B, iters=30):
    """Levenberg-Marquardt on sum of squared geodesic angles |angle(R a_i, b_i)|^2.

    Kabsch is optimal for chordal distance; the geodesic optimum weights large residuals a bit more
    (angle grows faster than the chord), so a few steps polish the fit on the measure users see.
    """
    def cost(Rc):
        t = _angles(A @ Rc.T, B)
        return float(t @ t), t

    c, t = cost(R)
    lam = 1e-6
    for _ in range(iters):
        a = A @ R.T
        cr = np.cross(a, B)
        sn = np.linalg.norm(cr, axis=1)
        ok = sn > 1e-12           # already coincident pairs contribute neither residual nor slope
        if not ok.any():
            break
        J = -cr[ok] / sn[ok, None]
        r = t[ok]
        H = J.T @ J
        g = J.T @ r
        improved = False
        for _ in range(8):
            w = -np.linalg.solve(H + lam * (np.trace(H) / 3 + 1e-12) * np.eye(3), g)
            Rn = _expm_so3(w) @ R
            cn, tn = cost(Rn)
            if cn < c:
                R, c, t, improved = Rn, cn, tn, True
                lam = max(lam * 0.3, 1e-9)
                break
            lam *= 10
        if not improved or np.linalg.norm(w) < 1e-14:
            break
    return R


def _residuals(R, A, B):
    a = A @ R.T
    chord = np.linalg.norm(a - B, axis=1)
    deg = _angles(a, B) * _DEG
    return {"chord": chord, "deg": deg,
            "chord_rms": float(np.sqrt(np.mean(chord ** 2))) if len(chord) else 0.0,
            "chord_max": float(chord.max()) if len(chord) else 0.0,
            "deg_rms": float(np.sqrt(np.mean(deg ** 2))) if len(deg) else 0.0,
            "deg_max": float(deg.max()) if len(deg) else 0.0}


def _landmark_rotation(source, target, Us, Ut, landmarks, R_poles):
    L = np.asarray(landmarks, int).reshape(-1, 2)
    ns, nt = len(Us), len(Ut)
    if (L[:, 0] < 0).any() or (L[:, 0] >= ns).any() or (L[:, 1] < 0).any() or (L[:, 1] >= nt).any():
        raise ValueError("landmark vertex index out of range")
    A, B = Us[L[:, 0]], Ut[L[:, 1]]
    info = {"pairs": L, "before": _residuals(R_poles, A, B)}
    R_fit, s = (None, np.zeros(3))
    if len(L) >= 2:
        R_fit, s = _kabsch(A, B)
    if len(L) == 1 or s[1] <= 1e-9 * max(s[0], 1e-300):
        # One pair (or all pairs on one line through the centre) leaves a free spin. Keep the
        # poles alignment and use the landmark in place of the theta = 0 meridian: spin about the
        # target's pole axis until the landmark's longitude matches.
        z = pole_frame(target)[2]
        a = R_poles @ A[0]
        pa, pb = a - (a @ z) * z, B[0] - (B[0] @ z) * z
        if np.linalg.norm(pa) > 1e-9 and np.linalg.norm(pb) > 1e-9:
            ang = np.arctan2(np.cross(pa, pb) @ z, pa @ pb)
            R = axis_angle(z, ang) @ R_poles
        else:
            R = R_poles
        info["method"] = "poles+landmark spin"
        info["kabsch"] = _residuals(R, A, B)
    else:
        info["method"] = "kabsch+geodesic"
        info["kabsch"] = _residuals(R_fit, A, B)
        R = _refine_geodesic(R_fit, A, B)
    info["after"] = _residuals(R, A, B)
    return R, info


# ----------------------------------------------------------------------------------------------
# ray location in a spherical triangulation

def _coefficients(Minv, cand, Q):
    """Coefficients of each query direction in the vertex basis of each candidate triangle."""
    return np.einsum("nkij,nj->nki", Minv[cand], Q)


def locate_on_sphere(directions, sphere_dirs, triangles, k=8):
    """Triangle hit by the ray from the centre along each direction, with barycentric weights.

    The ray along d meets chord triangle (p1,p2,p3) iff d = a p1 + b p2 + c p3 with a,b,c >= 0;
    the weights a,b,c normalised to sum 1 are the barycentrics of the hit point.  Candidates come
    from a KD-tree over normalised centroid directions; the neighbourhood is widened for the rays
    not yet located, so the cost stays near O(n log m).  Among several containing triangles (folds
    or edge hits) the one whose smallest coefficient is largest wins; exact ties go to the
    candidate met first in the (deterministic) KD order.

    Parameters
    ----------
    directions : (n, 3) array
        Ray directions from the centre (normalised here).
    sphere_dirs : (m_v, 3) array
        Unit directions of the triangulation's vertices.
    triangles : (m, 3) int array
    k : int
        Centroid neighbours tried first per ray.

    Returns
    -------
    tri : (n,) int array
        The triangle each ray hits.
    bary : (n, 3) array
        Barycentric weights of the hit point in it.
    stats : dict
        rounds, k_final, missed, min_coefficient.
    """
    Q = unit(np.asarray(directions, float))
    P = np.asarray(sphere_dirs, float)
    T = np.asarray(triangles, int)
    m = len(T)
    M = np.stack([P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]], axis=2)     # columns = corner directions
    det = det3(M)
    scale = np.linalg.norm(M, axis=(1, 2)) ** 3 + 1e-300
    good = np.abs(det) > 1e-14 * scale
    Minv = np.zeros_like(M)
    Minv[good] = inv3(M[good])   # closed form: batched LAPACK inv's time was erratic
    cen = P[T].sum(axis=1)
    cen = unit(cen)
    tree = cKDTree(cen)

    n = len(Q)
    tri = np.full(n, -1, int)
    coef = np.zeros((n, 3))
    score = np.full(n, -np.inf)
    todo = np.arange(n)
    kk = min(k, m)
    rounds = 0
    k_used = kk
    while len(todo):
        rounds += 1
        k_used = kk
        # Chunks bound the (rays x k x 3 x 3) gather to a few tens of MB on 100k-vertex meshes.
        step = max(1, int(4e6 // (9 * kk)))
        for c0 in range(0, len(todo), step):
            rows = todo[c0:c0 + step]
            _, cand = tree.query(Q[rows], k=kk)
            cand = cand.reshape(len(rows), kk)
            C = _coefficients(Minv, cand, Q[rows])
            s = np.where(good[cand], C.min(axis=2), -np.inf)
            best = np.argmax(s, axis=1)                   # first maximum: stable tie-breaking
            ar = np.arange(len(rows))
            sb = s[ar, best]
            upd = sb > score[rows]
            idx = rows[upd]
            tri[idx] = cand[upd, best[upd]]
            coef[idx] = C[upd, best[upd]]
            score[idx] = sb[upd]
        todo = todo[score[todo] < -_EPS_COEF]
        if kk >= m:
            break
        kk = min(kk * 4, m)
    missed = len(todo)
    if (tri < 0).any():
        raise ValueError("target sphere triangulation has no usable (non-degenerate) triangle")
    # Anything still outside every triangle is a numerical sliver between chord triangles (or a
    # map that is not a bijection); clamp onto the best triangle so the point stays on the surface.
    w = np.clip(coef, 0.0, None)
    sw = w.sum(axis=1, keepdims=True)
    bad = sw[:, 0] <= 0
    w[bad] = 1.0 / 3.0
    sw[bad] = 1.0
    bary = w / sw
    stats = {"rounds": rounds, "k_final": int(k_used), "missed": int(missed),
             "min_coefficient": float(score.min()) if n else 0.0,
             "degenerate_sphere_triangles": int((~good).sum()),
             # Chord triangles facing inwards are folds of the map: rays there meet >1 triangle.
             "flipped_sphere_triangles": int((good & (det < 0)).sum())}
    return tri, bary, stats


# ----------------------------------------------------------------------------------------------
# exact point-to-triangle distances

def _closest_on_segments(X, A, B):
    d = B - A
    dd = np.einsum("ij,ij->i", d, d)
    t = np.einsum("ij,ij->i", X - A, d) / np.where(dd > 0, dd, 1.0)
    t = np.clip(np.where(dd > 0, t, 0.0), 0.0, 1.0)
    return A + t[:, None] * d


def closest_point_on_triangles(X, A, B, C):
    """Closest point of triangle (A[i],B[i],C[i]) to X[i], rowwise (all (n,3)).

    Inside the face: the orthogonal projection.  Otherwise the closest point lies on the boundary,
    so the best of the three edge projections.  Degenerate (zero-area) triangles fall through to
    the edges, which keeps slivers of the morphed mesh exact instead of dividing by ~0.
    """
    X, A, B, C = (np.asarray(v, float) for v in (X, A, B, C))
    e0, e1 = B - A, C - A
    nrm = np.cross(e0, e1)
    nn = np.einsum("ij,ij->i", nrm, nrm)
    w = X - A
    # Barycentrics of the projection from the normal form; only trusted for non-degenerate faces.
    safe = np.where(nn > 0, nn, 1.0)
    beta = np.einsum("ij,ij->i", np.cross(w, e1), nrm) / safe
    gamma = np.einsum("ij,ij->i", np.cross(e0, w), nrm) / safe
    scale = np.maximum(np.einsum("ij,ij->i", e0, e0), np.einsum("ij,ij->i", e1, e1))
    inside = (nn > 1e-24 * scale * scale) & (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
    out = np.empty_like(X)
    if inside.any():
        out[inside] = A[inside] + beta[inside, None] * e0[inside] + gamma[inside, None] * e1[inside]
    o = ~inside
    if o.any():
        Xo = X[o]
        cands = [_closest_on_segments(Xo, A[o], B[o]), _closest_on_segments(Xo, B[o], C[o]),
                 _closest_on_segments(Xo, C[o], A[o])]
        d = np.stack([np.einsum("ij,ij->i", Xo - c, Xo - c) for c in cands], axis=1)
        j = np.argmin(d, axis=1)
        out[o] = np.stack(cands, axis=1)[np.arange(len(Xo)), j]
    return out


def point_mesh_distance(X, V, T, k=8, chunk=200000):
    """Exact unsigned distance from each point X[i] to the triangle mesh (V,T).

    A triangle with centroid c and corner radius r can only be closer than the current bound d if
    |x - c| <= d + r.  One global r would make the search quadratic on morphed meshes (a few
    stretched triangles are huge), so triangles are bucketed by radius (powers of two) and each
    bucket is searched with its own radius; the bound d starts from the k nearest centroids and
    tightens bucket by bucket, sparse (large) buckets first.

    Parameters
    ----------
    X : (n, 3) array
        Points.
    V, T : (n_v, 3) array, (m, 3) int array
        The mesh.
    k, chunk : int
        Nearest centroids for the first bound; points per batch.

    Returns
    -------
    (n,) array
        The distances.
    """
    X = np.asarray(X, float)
    V = np.asarray(V, float)
    T = np.asarray(T, int)
    tri = V[T]
    cen = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cen[:, None, :], axis=2).max(axis=1)

    def exact(rows, tris, d):
        for s in range(0, len(rows), chunk):
            r, t = rows[s:s + chunk], tris[s:s + chunk]
            cp = closest_point_on_triangles(X[r], tri[t, 0], tri[t, 1], tri[t, 2])
            np.minimum.at(d, r, np.linalg.norm(X[r] - cp, axis=1))

    d = np.full(len(X), np.inf)
    kk = min(k, len(T))
    _, cand = cKDTree(cen).query(X, k=kk)
    cand = cand.reshape(len(X), kk)
    exact(np.repeat(np.arange(len(X)), kk), cand.ravel(), d)

    r0 = max(float(np.median(rad)), 1e-300)
    bucket = np.maximum(np.ceil(np.log2(np.maximum(rad, r0) / r0)), 0).astype(int)
    for b in np.unique(bucket)[::-1]:
        ids = np.flatnonzero(bucket == b)
        rb = float(rad[ids].max())
        balls = cKDTree(cen[ids]).query_ball_point(X, d + rb + 1e-12 * (1 + d))
        lens = np.fromiter(map(len, balls), int, len(X))
        tot = int(lens.sum())
        if tot:
            flat = ids[np.concatenate([np.asarray(q, int) for q in balls if q])]
            exact(np.repeat(np.arange(len(X)), lens), flat, d)
    return d


def coverage_gap(points, source_triangles, target_vertices):
    """Distance from every target vertex to the morphed source mesh (points, source_triangles):
    a large maximum means part of the target is only spanned by long triangles, or missed."""
    return point_mesh_distance(target_vertices, points, source_triangles)


# ----------------------------------------------------------------------------------------------
# public API

def alignment(source, target, *, align="poles", landmarks=None):
    """The rotation of ``morph`` (shared with ``core.overlay``).

    Parameters
    ----------
    source, target : SurfaceMap
    align, landmarks
        As ``morph``.

    Returns
    -------
    R : (3, 3) array
        Source unit directions -> target unit directions.
    report : dict
        align, landmarks (with landmarks), rotation_angle_deg.
    """
    Us, Ut = directions(source), directions(target)
    rep = {}
    R_poles = _poles_rotation(source, target)
    if landmarks is not None and len(landmarks):
        R, linfo = _landmark_rotation(source, target, Us, Ut, landmarks, R_poles)
        rep["align"] = "landmarks"
        rep["landmarks"] = linfo
    elif align == "poles":
        R = R_poles
        rep["align"] = "poles"
    elif align == "none":
        # For maps already expressed in one common frame (e.g. both built with the same axis).
        R = np.eye(3)
        rep["align"] = "none"
    elif align == "landmarks":
        raise ValueError("align='landmarks' needs landmarks=[(source vertex, target vertex), ...]")
    else:
        raise ValueError(f"unknown align {align!r}: use 'poles', 'none' or pass landmarks")
    rep["rotation_angle_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return R, rep


def to_source_frame(X, rotation, source, target):
    """Target-frame positions X (n,3) in the source's sphere frame: c_A + R^T (X - c_B), with
    R = ``MorphResult.rotation`` and c_A, c_B the sphere centres (rigid: the target keeps its
    size, and its alignment frame lands on the source's)."""
    X = np.asarray(X, float)
    R = np.asarray(rotation, float)
    return np.asarray(source.center, float) + (X - np.asarray(target.center, float)) @ R

def morph(source, target, *, align="poles", landmarks=None, report=True):
    """Morph ``source`` onto ``target`` through the common sphere.

    Parameters
    ----------
    source, target : SurfaceMap
    align : str
        'poles' (S->S, N->N, theta = 0 meridian onto theta = 0) or 'none' (as they are).
    landmarks : sequence of (source vertex, target vertex), optional
        Fit the rotation to these pairs instead (weighted Kabsch, then geodesic refinement; one
        pair keeps the poles axis and spins about it).
    report : bool
        Also measure how well the morph covers the target.

    Returns
    -------
    MorphResult
        Its report: align; landmarks (method, pairs, residuals 'before', 'kabsch', 'after' in
        chord and degrees, surface_distance over the target's diagonal); rotation_angle_deg;
        location (ray-location stats); on_surface_max, coverage_gap_max and _mean (over the
        target's diagonal); target_diagonal; n_source, n_target.
    """
    Us, Ut = directions(source), directions(target)
    Vt = np.asarray(target.vertices, float)
    Tt = np.asarray(target.triangles, int)
    rep = {"n_source": len(Us), "n_target": len(Ut)}
    R, arep = alignment(source, target, align=align, landmarks=landmarks)
    rep.update(arep)

    D = Us @ R.T
    tri, bary, stats = locate_on_sphere(D, Ut, Tt)
    rep["location"] = stats
    corners = Vt[Tt[tri]]                                    # (n,3,3)
    points = np.einsum("ni,nij->nj", bary, corners)
    sphere_points = np.asarray(target.center, float) + float(target.radius) * D

    diag = _bbox_diag(Vt)
    rep["target_diagonal"] = diag
    if report:
        cp = closest_point_on_triangles(points, corners[:, 0], corners[:, 1], corners[:, 2])
        rep["on_surface_max"] = float(np.linalg.norm(points - cp, axis=1).max()) / diag
        gap = coverage_gap(points, np.asarray(source.triangles, int), Vt)
        rep["coverage_gap_max"] = float(gap.max()) / diag
        rep["coverage_gap_mean"] = float(gap.mean()) / diag
        rep["coverage_gap_argmax"] = int(np.argmax(gap))
    if "landmarks" in rep:
        L = rep["landmarks"]["pairs"]
        rep["landmarks"]["surface_distance"] = np.linalg.norm(points[L[:, 0]] - Vt[L[:, 1]], axis=1) / diag
    return MorphResult(points=points, rotation=R, triangle=tri, barycentric=bary,
                       sphere_points=sphere_points, report=rep,
                       source_points=to_source_frame(points, R, source, target))


def morph_targets(source, target, *, align="poles", landmarks=None):
    """(n_source,3) points on the target's surface, one per source vertex: ``morph``'s points
    (the same parameters), without its report."""
    return morph(source, target, align=align, landmarks=landmarks, report=False).points
