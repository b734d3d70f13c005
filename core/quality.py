"""Quality of a sphere map: is the boundary map of the paper's Sec. 2
a bijection onto the sphere of eq. (1), and how much does it distort?

Flipped triangles (chord triangle against the outward normal), degenerate triangles, coverage
(summed signed solid angle / 4 pi, i.e. the degree of the map: 1 means every point of the sphere is
covered once), angle distortion (|delta angle| in degrees) and area distortion (|log area ratio|).
"""
import numpy as np

from .linalg import cross, row_norm, triangle_areas
from .mesh import zero_area


def chord_orientation(P, T, center=None):
    """det[p0-c, p1-c, p2-c] per triangle: > 0 when the chord triangle faces outward."""
    c = np.zeros(3) if center is None else center
    a, b, d = P[T[:, 0]] - c, P[T[:, 1]] - c, P[T[:, 2]] - c
    return np.einsum("ij,ij->i", a, cross(b, d))


def solid_angles(P, T, center=None):
    """Signed solid angle of every triangle seen from the centre (Van Oosterom & Strackee 1983)."""
    c = np.zeros(3) if center is None else center
    a, b, d = (P[T[:, i]] - c for i in range(3))
    # linalg.cross and row_norm: np.cross's and np.linalg.norm's numbers in less time
    a = a / row_norm(a)[:, None]
    b = b / row_norm(b)[:, None]
    d = d / row_norm(d)[:, None]
    return unit_solid_angles(a, b, d)


def unit_solid_angles(a, b, c):
    """Signed solid angles of the triangles of unit vectors (a, b, c), arrays of any shape (..., 3)."""
    num = np.einsum("...j,...j->...", a, cross(b, c))
    den = (1 + np.einsum("...j,...j->...", a, b) + np.einsum("...j,...j->...", b, c)
           + np.einsum("...j,...j->...", c, a))
    return 2 * np.arctan2(num, den)


def _angles(P, T):
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    out = []
    for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
        e1, e2 = v - u, w - u
        cr = row_norm(cross(e1, e2))
        out.append(np.arctan2(cr, np.einsum("ij,ij->i", e1, e2)))
    return np.stack(out, axis=1)


def rest_measures(V, T, area=None):
    """(corner angles, areas) of the input triangles, the reference of sphere_quality. A
    zero-area triangle (mesh.zero_area) gets rest area 0: no area ratio, no angle change.
    `area`: triangle_areas(V, T), if known."""
    area = triangle_areas(V, T) if area is None else area.copy()
    area[zero_area(V, T, float(np.ptp(V, axis=0).max()), area)] = 0.0
    return _angles(V, T), area


def log_area_ratios(area, rest_area):
    """|log area ratio| per triangle with a positive rest area, both area sets normalised to
    their sums (the area distortion of sphere_quality); non-finite ones (zero image area) dropped."""
    ok = rest_area > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        lr = np.abs(np.log((area / area.sum()) / (rest_area / rest_area.sum())))[ok]
    return lr[np.isfinite(lr)]


def area_p95(P, T, rest_area):
    """95th percentile of |log area ratio| of the chord triangles of P against rest_area."""
    lr = log_area_ratios(triangle_areas(P, T), rest_area)
    return float(np.percentile(lr, 95)) if lr.size else 0.0


def sphere_quality(V, T, P, center, radius, rest=None):
    """How the sphere image P of the mesh (V, T) folds and distorts.

    Parameters
    ----------
    V, T : (n, 3) array, (m, 3) int array
        The mesh.
    P : (n, 3) array
        Its image on the sphere (center, radius).
    rest : (angles, areas), optional
        rest_measures(V, T), if known.

    Returns
    -------
    dict
        flipped, degenerate, coverage (summed solid angle / 4 pi), angle_distortion_mean_deg
        and _max_deg (|delta angle|), area_distortion_mean and _p95 (|log area ratio|).
    """
    # a chord plane through the centre (det ~ 0) is as bad as a flip: its solid angle is undefined
    o = chord_orientation(P, T, center) / radius ** 3
    area = triangle_areas(P, T)
    scale = radius * radius
    deg = area <= 1e-12 * scale
    degenerate = int(deg.sum())
    flipped = int(((o <= 1e-12) & ~deg).sum())
    cov = float(solid_angles(P, T, center).sum() / (4 * np.pi))
    a0, A0 = rest_measures(V, T) if rest is None else rest
    a1 = _angles(P, T)
    ok = A0 > 0
    dang = np.degrees(np.abs(a1 - a0))[ok]
    lr = log_area_ratios(area, A0)
    return {
        "flipped": flipped,
        "degenerate": degenerate,
        "coverage": cov,
        "angle_distortion_mean_deg": float(dang.mean()) if dang.size else 0.0,
        "angle_distortion_max_deg": float(dang.max()) if dang.size else 0.0,
        "area_distortion_mean": float(lr.mean()) if lr.size else 0.0,
        "area_distortion_p95": float(np.percentile(lr, 95)) if lr.size else 0.0,
    }
