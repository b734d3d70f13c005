"""The hierarchical route's lat-long atlas (core.atlas.sphere_atlas) on a sphere map whose pole
sits on a crushed limb tip: the seam must not wind round the pole, and no UV triangle may be
stretched across the atlas (docs/method.md, step 8)."""
from pathlib import Path

import numpy as np
import pytest

from core import atlas, dissection

DATA = Path(__file__).parent / "data" / "atlas"


def _case(name):
    d = np.load(DATA / f"{name}.npz")
    P, T = d["P"], d["T"].astype(np.int64)
    return P, T, int(d["south"]), int(d["north"]), d["frame"], dissection.adjacency(len(P), T, P)[1]


def _widths(P, T, south, north, frame, uv):
    """(UV width per triangle, the wrapped longitude span of its own corners / 2 pi)."""
    _, th0 = atlas.pole_lat_long(P, south, north, frame)
    t = th0[T]
    span = atlas._wrap(t - t[:, [0]])
    span[np.isin(T, [south, north])] = 0.0       # a pole has every longitude
    return np.ptp(uv[:, :, 0], axis=1), np.ptp(span, axis=1) / (2 * np.pi)


@pytest.mark.parametrize("name", ["octopus_small_crushed_tip", "octopus_small", "quadruped_small"])
def test_atlas_is_fold_free_and_no_wider_than_lat_long(name):
    """The creatures' fold-free sphere maps (tests/data/creatures, saved from core.map_surface):
    the layout is lat-long up to a shear, so a UV triangle may be only a little wider than the
    longitude span of its own corners, which near a crushed pole is wide already. On a crushed
    tip (a tentacle tip crushed into a cap 0.03 rad wide at the north pole) a steepest-ascent seam
    would turn far in longitude on its last step into it, and the shear by the seam's longitude
    would put UV triangles across half the atlas."""
    P, T, south, north, frame, edges = _case(name)
    path, phi, theta, uv, info = atlas.sphere_atlas(P, T, south, north, frame, edges, dissection.path_sides)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert (area > 0).all(), f"{int((area <= 0).sum())} UV triangles with non-positive area"
    # the seam's longitude (on the sphere) changes in small steps between its inner vertices
    _, th0 = atlas.pole_lat_long(P, south, north, frame)
    step = np.abs(atlas._wrap(np.diff(th0[path[1:-1]])))
    assert step.max() < 0.6, f"the seam turns {step.max():.2f} rad in longitude in one step"
    width, lat_long = _widths(P, T, south, north, frame, uv)
    assert (width - lat_long).max() < 0.15, f"{int((width - lat_long >= 0.15).sum())} UV triangles widened by the seam"
    assert width.max() < 0.5, f"{int((width >= 0.5).sum())} UV triangles wider than half the atlas"
    # the seam sits on the rectangle's sides, and v is the atlas latitude
    side = dissection.path_sides(T, path)
    assert np.allclose(uv[:, :, 0][side > 0], 1) and np.allclose(uv[:, :, 0][side < 0], 0)
    assert np.allclose(uv[:, :, 1], phi[T] / np.pi)
    assert info["seam_phi_monotone"] and 0 <= info["lat_long_share"] <= 1


def _twisted_cylinder(k=10, rings=60, twist=0.04):
    """A straight open cylinder of `rings` k-gon rings (quads split one way), its chart: phi by
    ring, theta = the column's angle plus `twist` rad per ring, as the paper's chart has it when
    its seam winds round a coil. Returns (T, phi, theta, the column angles, ring index)."""
    a = 2 * np.pi * np.arange(k) / k
    z = np.linspace(0.0, 3.0, rings)
    V = np.stack([np.tile(np.cos(a), rings), np.tile(np.sin(a), rings), np.repeat(z, k)], 1)
    i, j = np.arange(rings - 1)[:, None] * k, np.arange(k)[None, :]
    a0, a1 = i + j, i + (j + 1) % k
    T = np.vstack([np.stack([a0, a1, a1 + k], -1).reshape(-1, 3),
                   np.stack([a0, a1 + k, a0 + k], -1).reshape(-1, 3)])
    ring = np.repeat(np.arange(rings), k)
    col = np.tile(a, rings)
    phi = 0.3 + 2.5 * ring / (rings - 1)
    return V, T, phi, np.mod(col + twist * ring, 2 * np.pi), col, ring


@pytest.mark.parametrize("columns", [False, True])
def test_untwist_theta_takes_the_twist_out_of_a_tube_chart(columns):
    """atlas.untwist_theta (thin coils): the chart's rings turned 0.04 rad per ring
    against the mesh's columns come back to their columns,
    the first ring (the south cap's) staying where it was."""
    from core import membrane
    V, T, phi, theta, col, ring = _twisted_cylinder()
    B, area, _ = membrane.rest_shapes(V, T)
    south, north = ring == 0, ring == ring.max()
    th = atlas.untwist_theta(T, phi, theta, south, north, B, area, columns=columns)
    off = np.angle(np.exp(1j * (th - col)))          # each vertex's turn off its column
    assert np.allclose(off[south], 0.0)
    per_ring = np.array([off[ring == r].mean() for r in range(ring.max() + 1)])
    spread = np.array([np.ptp(off[ring == r]) for r in range(ring.max() + 1)])
    assert np.abs(per_ring).max() < 1e-6 and spread.max() < 1e-6, (per_ring, spread)
    # the chart it started from was twisted by 0.04 rad a ring: 2.4 rad at the north end
    assert np.angle(np.exp(1j * (theta - col)))[north].mean() > 2.0
