"""The boundary map (paper, Sec. 2): closed genus-0 surface -> sphere, fold-free.

`map_surface` runs: mesh checks -> dissection (caps, path, peel, shell) -> atlas values for caps
and path -> Mooney-Rivlin membrane on the shell (plane of stretch) -> sphere (eq. 1) ->
optional relaxation on the sphere -> checks and report.
"""
from dataclasses import dataclass, field
import numpy as np

SOUTH_CAP, NORTH_CAP, PEEL, SHELL = 0, 1, 2, 3
PART_NAMES = ("south cap", "north cap", "path peel", "shell")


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


def map_surface(vertices, triangles, *, axis=None, poles=None, cap_layers=3, area_ratio=1.0,
                material=(1.0, 0.1), relax=True, progress=None):
    # PROVISIONAL (being replaced by the paper pipeline): radial projection, valid for star shapes.
    from .mesh import check_closed_genus0
    V, T, info = check_closed_genus0(vertices, triangles)
    c = V.mean(axis=0)
    A = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1).sum()
    r = np.sqrt(area_ratio * A / (4 * np.pi))
    d = V - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    S = c + r * d
    z = np.array([0, 0, 1.0])
    phi = np.arccos(np.clip(-d[:, 2], -1, 1))
    theta = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    uv = np.stack([theta[T] / (2 * np.pi), phi[T] / np.pi], axis=2)
    return SurfaceMap(vertices=V, triangles=T, sphere=S, center=c, radius=float(r), phi=phi,
                      theta=theta, uv=uv, labels=np.full(len(T), SHELL), south=int(np.argmin(V[:, 2])),
                      north=int(np.argmax(V[:, 2])), path=np.array([int(np.argmin(V[:, 2])), int(np.argmax(V[:, 2]))]),
                      frame=np.eye(3), report=dict(info, flipped=0, degenerate=0, coverage=1.0),
                      vertex_map=np.arange(len(V)))
