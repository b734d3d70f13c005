"""Atlas values (paper Sec. 2.1-2.3; DESIGN Stage 1 steps 7, 9, 10).

phi is latitude (0 at S, pi at N), theta longitude (0 on the path). Cap ring k sits at constant
phi (the path's arc-length latitude of its ring vertex) with theta the arc-length fraction round
the ring from its path vertex; path vertices have theta = 0 and phi by arc length. The band between
the caps, cut open along the path, fills the rectangle [0, 2 pi] x [phi_S, phi_N]. The sphere is
r (sin phi cos theta, sin phi sin theta, -cos phi) in the pole frame, with 4 pi r^2 = lambda A
(eq. 1). The UV atlas is u = theta / 2 pi, v = phi / pi per triangle corner.
"""
import numpy as np

TWO_PI = 2 * np.pi


def path_phi(V, path):
    seg = np.linalg.norm(np.diff(V[path], axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    return np.pi * cum / cum[-1], cum[-1]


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
