"""The demo domains are exact closed genus-0 meshes (demo_scenes/domains.py)."""
import numpy as np
import pytest

from core.mesh import check_closed_genus0
from demo_scenes import domains as dm

NAMES = list(dm.DOMAINS)


def _check(V, T):
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3
    assert T.dtype == np.int64 and T.ndim == 2 and T.shape[1] == 3
    n, m = V.shape[0], T.shape[0]
    assert T.min() >= 0 and T.max() < n
    assert np.bincount(T.ravel(), minlength=n).min() > 0, "loose vertices"
    # closed 2-manifold: every undirected edge in exactly two triangles, once each direction
    he = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    assert np.unique(he, axis=0).shape[0] == he.shape[0], "a directed edge occurs twice"
    und, cnt = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    assert (cnt == 2).all(), f"edge multiplicities {np.unique(cnt)}"
    assert n - und.shape[0] + m == 2, "Euler characteristic"
    # one component
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    A = sp.coo_matrix((np.ones(und.shape[0]), (und[:, 0], und[:, 1])), shape=(n, n))
    assert connected_components(A, directed=False)[0] == 1
    # outward, non-degenerate, no duplicate positions
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 > 0
    diag2 = float(np.sum(np.ptp(V, axis=0) ** 2))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    assert area.min() > 1e-8 * diag2
    assert np.unique(V, axis=0).shape[0] == n, "duplicate vertex positions"
    _, _, info = check_closed_genus0(V, T)
    assert info["reoriented_triangles"] == 0 and info["welded_vertices"] == 0
    assert info["degenerate_input_triangles"] == 0


@pytest.mark.parametrize("name", NAMES)
def test_coarse_domain_is_closed_genus0(name):
    V, T = dm.domain(name)
    assert 500 <= T.shape[0] <= 4000
    _check(V, T)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_icosphere_levels(k):
    V, T = dm.icosphere(k, radius=2.0)
    assert T.shape[0] == 20 * 4 ** k and V.shape[0] == 10 * 4 ** k + 2
    assert np.allclose(np.linalg.norm(V, axis=1), 2.0)
    _check(V, T)


@pytest.mark.parametrize("f", [1, 2, 5])
def test_geodesic_sphere(f):
    V, T = dm.geodesic_sphere(f)
    assert T.shape[0] == 20 * f * f and V.shape[0] == 10 * f * f + 2
    _check(V, T)


def test_icosphere_with_faces():
    assert [dm.icosphere_with_faces(n)[1].shape[0] for n in (1000, 10000)] == [1280, 20480]
    assert dm.icosphere_with_faces(1000, exact=True)[1].shape[0] == 1280
    assert dm.icosphere_with_faces(10000, exact=True)[1].shape[0] == 10580


def test_other_sizes_stay_valid():
    _check(*dm.maze(24))
    _check(*dm.star(2))
    _check(*dm.star(4))
    _check(*dm.revolution(7, 5))
    _check(*dm.c_tube(5, 3))
    _check(*dm.dumbbell(9, 12))
    _check(*dm.helix(6, 40))


def test_star_vertices_on_union_and_creases_snapped():
    V, T = dm.star(3)
    D = V / np.linalg.norm(V, axis=1, keepdims=True)
    r = dm._ellipsoid_r(D, dm._STAR_AXES).max(1)
    assert np.allclose(np.linalg.norm(V, axis=1), r)
    R = dm._ellipsoid_r(D, dm._STAR_AXES)
    on2 = (R >= R.max(1, keepdims=True) * (1 - 1e-9)).sum(1) >= 2
    assert on2.sum() > 50                      # a line of vertices follows each crease


def test_paper_domains_and_fine_sizes(capsys):
    assert set(dm.PAPER_DOMAINS) == {"revolution", "maze", "star"}
    with pytest.raises(KeyError):
        dm.domain("nope")
    lines = []
    for name in NAMES:
        (Vc, Tc), (Vf, Tf) = dm.domain(name), dm.domain(name, fine=True)
        assert 20000 <= Tf.shape[0] <= 105000, name
        lines.append(f"{name}: coarse {Vc.shape[0]} V / {Tc.shape[0]} F, "
                     f"fine {Vf.shape[0]} V / {Tf.shape[0]} F")
    with capsys.disabled():
        print("\n" + "\n".join(lines))
