"""The hierarchical route's lat-long atlas (core.atlas.sphere_atlas) on a sphere map whose pole
sits on a crushed limb tip: the seam must not wind round the pole, and no UV triangle may be
stretched across the atlas (README method step 8)."""
from pathlib import Path

import numpy as np

from core import atlas, dissection

DATA = Path(__file__).parent / "data" / "atlas"


def _case(name):
    d = np.load(DATA / f"{name}.npz")
    P, T = d["P"], d["T"].astype(np.int64)
    return P, T, int(d["south"]), int(d["north"]), d["frame"], dissection.adjacency(len(P), T, P)[1]


def test_seam_near_a_crushed_pole_keeps_the_atlas_narrow():
    """octopus_small's fold-free sphere map from a stricter relaxation stop (commit b628d7f): the
    north pole is a tentacle tip crushed into a cap 0.03 rad wide. A steepest-ascent seam turned
    2.4 rad in longitude on its last step into that cap, and the shear by the seam's longitude put
    the seam's neighbours at u ~ 0.62: 10 UV triangles wider than half the atlas (0.619 at most)."""
    P, T, south, north, frame, edges = _case("octopus_small_crushed_tip")
    path, phi, theta, uv, info = atlas.sphere_atlas(P, T, south, north, frame, edges, dissection.path_sides)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert (area > 0).all(), f"{int((area <= 0).sum())} UV triangles with non-positive area"
    # the seam's longitude (on the sphere) changes in small steps between its inner vertices
    _, th0 = atlas.pole_lat_long(P, south, north, frame)
    step = np.abs(atlas._wrap(np.diff(th0[path[1:-1]])))
    assert step.max() < 0.6, f"the seam turns {step.max():.2f} rad in longitude in one step"
    # the layout is lat-long up to a shear: a triangle is at most a little wider than the
    # wrapped longitude span of its own corners (measured 0.08 more; 0.38 with the old seam)
    t = th0[T]
    span = atlas._wrap(t - t[:, [0]])
    span[np.isin(T, [south, north])] = 0.0       # a pole has every longitude
    lat_long = np.ptp(span, axis=1) / (2 * np.pi)
    width = np.ptp(uv[:, :, 0], axis=1)
    assert (width - lat_long).max() < 0.15, f"{int((width - lat_long > 0.15).sum())} UV triangles widened by the seam"
    assert width.max() < 0.45, f"{int((width >= 0.45).sum())} UV triangles wider than 0.45 of the atlas"
    # the seam sits on the rectangle's sides
    side = dissection.path_sides(T, path)
    assert np.allclose(uv[:, :, 0][side > 0], 1) and np.allclose(uv[:, :, 0][side < 0], 0)
    assert info["seam_phi_monotone"] and 0 <= info["lat_long_share"] <= 1
