"""map_parts: open meshes, several parts and touching sheets, each part on its own sphere with
its own triangles fold-free and never overlapping there."""
from pathlib import Path

import numpy as np
import pytest

import core
from core.io import read_mesh
from core.linalg import triangle_areas
from core.quality import chord_orientation, solid_angles
from demo_scenes import domains

BAD = Path(__file__).parent / "data" / "meshes" / "bad"
GOOD = Path(__file__).parent / "data" / "meshes" / "good"


# -- shapes -----------------------------------------------------------------------------------

def grid(n=12):
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel())], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def open_cylinder(n=24, rings=10, h=2.0):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = np.stack([np.tile(np.cos(th), rings), np.tile(np.sin(th), rings),
                  np.repeat(np.linspace(0, h, rings), n)], 1)
    i = np.arange(n * rings).reshape(rings, n)
    j = np.roll(i, -1, axis=1)
    a, b, c, d = i[:-1].ravel(), j[:-1].ravel(), j[1:].ravel(), i[1:].ravel()
    return V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def bowl(level=3, cut=0.5):
    V, T = domains.icosphere(level)
    T = T[(V[T][:, :, 2] < cut).all(axis=1)]
    used, T = np.unique(T, return_inverse=True)
    return V[used], T.reshape(-1, 3)


def cone(up, n=16, rings=6):
    """A closed cone, tip (vertex 0) at the origin, base at z = up."""
    V = [np.zeros(3)]
    for r in range(1, rings + 1):
        th = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.1 * r
        V += list(np.stack([r / rings * np.cos(th), r / rings * np.sin(th), np.full(n, up * r / rings)], 1))
    V.append([0, 0, up])
    V = np.array(V)
    j = np.arange(n)
    T = [np.stack([np.zeros(n, int), 1 + j, 1 + (j + 1) % n], 1)]
    for r in range(rings - 1):
        o, p = 1 + r * n, 1 + (r + 1) * n
        T += [np.stack([o + j, p + j, p + (j + 1) % n], 1), np.stack([o + j, p + (j + 1) % n, o + (j + 1) % n], 1)]
    o = 1 + (rings - 1) * n
    T.append(np.stack([o + j, o + (j + 1) % n, np.full(n, len(V) - 1)], 1))
    return V, np.concatenate(T)


def two_cones_touching_at_their_tips():
    V1, T1 = cone(1.0)
    V2, T2 = cone(-1.0)
    idx = np.r_[0, len(V1) + np.arange(len(V2) - 1)]        # the second cone's tip is vertex 0
    return np.vstack([V1, V2[1:]]), np.vstack([T1, idx[T2]])


def two_spheres():
    V, T = domains.icosphere(2)
    return np.vstack([V, V * 0.5 + [3, 0, 0]]), np.vstack([T, T + len(V)])


def torus(n=20, m=10):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False))
    V = np.stack([(1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)], -1)
    i = np.arange(n * m).reshape(m, n)
    a, b = i.ravel(), np.roll(i, -1, 1).ravel()
    c, d = np.roll(np.roll(i, -1, 1), -1, 0).ravel(), np.roll(i, -1, 0).ravel()
    return V.reshape(-1, 3), np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def suzanne():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    me = bpy.context.active_object.data
    me.calc_loop_triangles()
    V = np.array([v.co for v in me.vertices], dtype=np.float64)
    T = np.array([t.vertices[:] for t in me.loop_triangles], dtype=np.int64)
    return V, T


# -- what every map must satisfy --------------------------------------------------------------

def fibonacci_directions(k=6000):
    i = np.arange(k) + 0.5
    z = 1 - 2 * i / k
    r = np.sqrt(1 - z * z)
    a = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([r * np.cos(a), r * np.sin(a), z], 1)


def cover_counts(P, T, c, D):
    """How many of the spherical triangles (P[T] seen from c) hold each direction of D."""
    U = P - c
    U = U / np.linalg.norm(U, axis=1, keepdims=True)
    a, b, d = U[T[:, 0]], U[T[:, 1]], U[T[:, 2]]
    inside = np.ones((len(D), len(T)), dtype=bool)
    for p, q in ((a, b), (b, d), (d, a)):
        inside &= D @ np.cross(p, q).T > 0
    return inside.sum(axis=1)


def assert_parts_map(m, V, T, area_ratio=1.0):
    n = len(V)
    assert m.sphere.shape == (n, 3) and np.isfinite(m.sphere).all()
    assert m.uv.shape == (len(T), 3, 2) and (m.uv >= 0).all() and (m.uv <= 1).all()
    assert np.array_equal(np.sort(np.concatenate([p.triangle_ids for p in m.parts])), np.arange(len(T)))
    D = fibonacci_directions()
    for i, p in enumerate(m.parts):
        sm, t = p.surface, len(p.triangle_ids)
        own, caps = sm.triangles[:t], sm.triangles[t:]
        # the part's own triangles: no flips, no degenerate ones, each input triangle itself
        o = chord_orientation(sm.sphere, own, p.center) / p.radius ** 3
        assert (o > 1e-12).all(), f"part {i}: {(o <= 1e-12).sum()} flipped"
        assert (triangle_areas(sm.sphere, own) > 1e-12 * p.radius ** 2).all()
        assert p.report["flipped"] == 0 and p.report["degenerate"] == 0
        own_in = np.sort(sm.vertices[own], axis=1)
        assert np.allclose(np.sort(V[T[p.triangle_ids]], axis=1), own_in)
        # own + caps cover the sphere once (4 pi), every triangle positive: so the own triangles
        # never overlap, and the caps are holes of exactly their share
        w_own, w_cap = solid_angles(sm.sphere, own, p.center), solid_angles(sm.sphere, caps, p.center)
        assert (w_own > 0).all() and (w_cap > 0).all()
        assert w_own.sum() + w_cap.sum() == pytest.approx(4 * np.pi, rel=1e-9)
        assert p.report["coverage"] == pytest.approx(1 - p.report["cap_share"], abs=1e-9)
        assert (p.holes_closed > 0) == (len(caps) > 0)
        counts = cover_counts(sm.sphere, own, p.center, D)
        assert counts.max() == 1, f"part {i}: {np.sum(counts > 1)} directions covered twice"
        # every input vertex of the part on the part's sphere, centred at its area centroid
        assert np.allclose(np.linalg.norm(p.sphere - p.center, axis=1), p.radius)
        a = triangle_areas(V, T[p.triangle_ids])
        cen = ((V[T[p.triangle_ids]].mean(axis=1)) * a[:, None]).sum(0) / a.sum()
        assert np.allclose(p.center, cen)
        assert 4 * np.pi * p.radius ** 2 == pytest.approx(area_ratio * triangle_areas(sm.vertices, sm.triangles).sum())
        # the atlas tile holds the part's own triangles, the tiles are disjoint
        uv = m.uv[p.triangle_ids]
        u0, v0, side, _ = p.tile
        assert (uv >= [u0 - 1e-12, v0 - 1e-12]).all() and (uv <= [u0 + side + 1e-12, v0 + side + 1e-12]).all()
    tiles = np.array([p.tile for p in m.parts])
    for i in range(len(tiles)):
        for j in range(i):
            (a0, b0, s0, _), (a1, b1, s1, _) = tiles[i], tiles[j]
            assert a0 + s0 <= a1 + 1e-12 or a1 + s1 <= a0 + 1e-12 or b0 + s0 <= b1 + 1e-12 or b1 + s1 <= b0 + 1e-12
    assert m.report["parts"] == len(m.parts) and m.report["flipped"] == 0


# -- the everyday meshes ----------------------------------------------------------------------

CASES = {"grid": (grid, 1, 1), "open cylinder": (open_cylinder, 1, 2), "bowl": (bowl, 1, 1),
         "two spheres": (two_spheres, 2, 0), "two cones touching at their tips": (two_cones_touching_at_their_tips, 2, 0)}


@pytest.mark.parametrize("name", CASES)
def test_everyday_meshes_map(name):
    make, parts, holes = CASES[name]
    V, T = make()
    m = core.map_parts(V, T)
    assert len(m.parts) == parts and m.report["holes_closed"] == holes
    assert_parts_map(m, V, T)


def test_suzanne_maps_three_parts_four_holes():
    V, T = suzanne()
    m = core.map_parts(V, T)
    assert sorted(len(p.vertex_ids) for p in m.parts) == [33, 33, 441]
    assert m.report["holes_closed"] == 4 and sorted(p.holes_closed for p in m.parts) == [1, 1, 2]
    assert_parts_map(m, V, T)
    # seams: every hole rim and every part's path
    e = {tuple(x) for x in m.seam_edges}
    rims = _boundary_edges(T)
    assert rims <= e and len(e) > len(rims)


def _boundary_edges(T):
    s = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    u, c = np.unique(s, axis=0, return_counts=True)
    return {tuple(x) for x in u[c == 1]}


def test_touching_cones_split_at_the_tip():
    V, T = two_cones_touching_at_their_tips()
    m = core.map_parts(V, T)
    assert m.report["split_vertices"] == 1
    # the tip is in both parts, on each part's own sphere
    for p in m.parts:
        k = int(np.flatnonzero(p.vertex_ids == 0)[0])
        assert np.linalg.norm(p.sphere[k] - p.center) == pytest.approx(p.radius)
    assert np.linalg.norm(m.parts[0].center - m.parts[1].center) > 0.5


@pytest.mark.parametrize("name, parts, holes", [("open_cube.off", 1, 1), ("bones_26_components.off", 26, 0),
                                                ("degenerate_triangles.off", 1, 1)])
def test_shared_bad_meshes_now_map(name, parts, holes):
    V, T = read_mesh(BAD / name)
    m = core.map_parts(V, T)
    assert len(m.parts) == parts and m.report["holes_closed"] == holes
    assert_parts_map(m, V, T)
    if name == "open_cube.off":       # its ninth vertex is loose: it stays where it is
        assert m.report["loose_vertices"] == 1
        loose = np.setdiff1d(np.arange(len(V)), T)
        assert np.array_equal(m.sphere[loose], V[loose])


def test_elephant_is_refused_naming_its_genus():
    V, T = read_mesh(BAD / "elephant_with_holes_open.off")
    with pytest.raises(core.MeshError, match=r"part 0 .* has genus 3 .*106 holes"):
        core.map_parts(V, T)


@pytest.mark.parametrize("make, genus", [(torus, 1), (lambda: read_mesh(BAD / "double_torus_genus2.off"), 2)])
def test_handles_still_refused(make, genus):
    V, T = make()
    with pytest.raises(core.MeshError, match=rf"part 0 \(.*\) has genus {genus} .*Cut each handle open"):
        core.map_parts(V, T)


def test_a_torus_among_spheres_refuses_the_whole_mesh_by_its_part():
    Vs, Ts = domains.icosphere(1)
    Vt, Tt = torus()
    V, T = np.vstack([Vs, Vt + 5]), np.vstack([Ts, Tt + len(Vs)])
    # the part is named by its counts and where it is
    with pytest.raises(core.MeshError, match=r"part 1 \(200 vertices, 400 triangles, around "
                                             r"\(5, 5, 5\)\) has genus 1"):
        core.map_parts(V, T)


def _moebius(n=20):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = []
    for s in (-0.3, 0.3):
        V.append(np.stack([(1 + s * np.cos(t / 2)) * np.cos(t), (1 + s * np.cos(t / 2)) * np.sin(t), s * np.sin(t / 2)], 1))
    V = np.vstack(V)
    i = np.arange(n)
    j = (i + 1) % n
    # the strip's last column joins its first one turned over
    top_j = np.where(j == 0, n + j, j)
    bot_j = np.where(j == 0, j, n + j)
    T = np.concatenate([np.stack([i, top_j, bot_j], 1), np.stack([i, bot_j, n + i], 1)])
    return V, T


@pytest.mark.parametrize("V, T, words", [
    (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]), ["NaN", "1 vert"]),
    (grid()[0], np.vstack([grid()[1], grid()[1][:2]]), ["duplicate faces", "2"]),
    (*_moebius(), ["part 0", "not orientable"]),
    (np.vstack([grid()[0], [[5, 0, 0], [6, 0, 0], [7, 0, 0]]]),
     np.vstack([grid()[1], [[144, 145, 146]]]), ["part 1 (3 vertices, 1 triangles, around (6, 0, 0)) has no area"]),
])
def test_bad_input_refused(V, T, words):
    with pytest.raises(core.MeshError) as ei:
        core.map_parts(V, T)
    for w in words:
        assert w in str(ei.value), str(ei.value)


def test_non_manifold_edge_refused():
    V, T = grid(4)
    # a third triangle on the grid's edge (0, 5)
    V2 = np.vstack([V, [[0.3, 0.3, 1.0]]])
    T2 = np.vstack([T, [[0, 5, len(V)]]])
    with pytest.raises(core.MeshError, match=r"1 edges are shared by more than two triangles"):
        core.map_parts(V2, T2)


@pytest.mark.parametrize("name", ["twenty loose triangles", "bowtie", "holes touching at a corner"])
def test_small_and_touching_pieces_map(name):
    if name == "twenty loose triangles":
        V = np.random.default_rng(0).normal(size=(60, 3))
        T = np.arange(60).reshape(-1, 3)
    elif name == "bowtie":                  # two triangles sharing one vertex
        V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0.0]])
        T = np.array([[0, 1, 2], [0, 3, 4]])
    else:                                    # two holes of a grid that share a corner
        V, T = grid(8)
        T = np.delete(T, [2 * (2 * 7 + 2), 2 * (2 * 7 + 2) + 1, 2 * (3 * 7 + 3), 2 * (3 * 7 + 3) + 1], axis=0)
    m = core.map_parts(V, T)
    expect = {"twenty loose triangles": (20, 20, 0), "bowtie": (2, 2, 1), "holes touching at a corner": (1, 2, 1)}
    assert (len(m.parts), m.report["holes_closed"], m.report["split_vertices"]) == expect[name]
    assert_parts_map(m, V, T)


def test_soup_of_an_open_mesh_is_welded():
    V, T = bowl(2)
    soup = V[T.ravel()]
    m = core.map_parts(soup, np.arange(len(soup)).reshape(-1, 3)[:, ::-1])
    assert len(m.parts) == 1 and m.report["holes_closed"] == 1
    assert m.report["welded_vertices"] == len(soup) - len(V)
    assert_parts_map(m, soup, np.arange(len(soup)).reshape(-1, 3)[:, ::-1])


@pytest.mark.parametrize("make", [lambda: domains.icosphere(2), lambda: read_mesh(GOOD / "hand.off"),
                                  lambda: read_mesh(GOOD / "blobby_shuffled_orientation.off")],
                         ids=["icosphere", "hand", "blobby shuffled"])
def test_closed_mesh_maps_exactly_as_map_surface(make):
    V, T = make()
    a, b = core.map_surface(V, T), core.map_parts(V, T)
    assert len(b.parts) == 1 and b.parts[0].holes_closed == 0
    assert np.array_equal(a.sphere[a.vertex_map], b.sphere)
    assert np.array_equal(a.uv, b.uv) and np.array_equal(a.triangles, b.triangles)
    s = b.as_surface()
    assert np.array_equal(s.sphere, a.sphere) and np.array_equal(s.vertex_map, a.vertex_map)
    assert s.report["parts"] == 1 and set(s.report["seconds"]) == set(a.report["seconds"])


def test_as_surface_gives_writers_the_input_triangles():
    V, T = two_spheres()
    m = core.map_parts(V, T)
    s = m.as_surface()
    assert s.triangles.shape == T.shape and np.array_equal(s.sphere[s.vertex_map], m.sphere)
    assert np.array_equal(np.sort(s.vertex_map[T], axis=1), np.sort(s.triangles, axis=1))
    # one open part: its capped map, own triangles first
    V, T = bowl()
    s = core.map_parts(V, T).as_surface()
    assert len(s.triangles) > len(T)
    assert np.array_equal(np.sort(s.vertex_map[T], axis=1), np.sort(s.triangles[:len(T)], axis=1))


def test_poles_and_progress_reach_the_part_that_holds_them():
    V, T = two_spheres()
    calls = []
    m = core.map_parts(V, T, poles=(len(V) // 2 + 3, len(V) // 2 + 40),
                       progress=lambda s, f: calls.append((s, f)))
    sm = m.parts[1].surface
    assert sm.south == 3 and sm.north == 40
    assert any(s.startswith("part 2/2: ") for s, _ in calls)
    # one bar for the whole map: the second part starts where the first ended
    f = np.array([f for _, f in calls])
    assert f.min() >= 0 and f[-1] == pytest.approx(1.0)
    assert min(f for s, f in calls if s.startswith("part 2/2")) >= max(f for s, f in calls if s.startswith("part 1/2"))
    with pytest.raises(core.MeshError, match="not in one part"):
        core.map_parts(V, T, poles=(0, len(V) - 1))


def test_tiles_are_sized_by_area():
    tiles = core.parts.pack_tiles([4.0, 1.0, 1.0, 0.25])
    assert tiles[0, 2] == pytest.approx(2 * tiles[1, 2]) and tiles[1, 2] == pytest.approx(2 * tiles[3, 2])
    assert (tiles[:, :2] >= 0).all() and (tiles[:, :2] + tiles[:, 2:3] <= 1 + 1e-12).all()


@pytest.mark.parametrize("make, words", [
    (bowl, ["open surface", "core.map_parts"]),
    (two_spheres, ["2 separate components", "core.map_parts"]),
    (two_cones_touching_at_their_tips, ["separate sheets touch", "core.map_parts"]),
])
def test_map_surface_refusals_point_to_map_parts(make, words):
    with pytest.raises(core.MeshError) as ei:
        core.map_surface(*make())
    for w in words:
        assert w in str(ei.value), str(ei.value)


@pytest.mark.parametrize("make", [two_cones_touching_at_their_tips, lambda: bowl()])
def test_surface_corners_and_tiles_name_each_corner_of_the_joined_map(make):
    """as_surface's triangle f has the vertices surface_corners()[f] (also where a vertex was
    split: its vertex_map names one copy only), and each triangle's uv lies in the u range of
    its part's tile."""
    V, T = make()
    m = core.map_parts(V, T)
    s = m.as_surface()
    corners = m.surface_corners()
    assert corners.shape == T.shape
    assert np.array_equal(np.sort(corners, axis=1), np.sort(s.triangles[:len(T)], axis=1))
    tiles = m.triangle_tiles()
    u = m.uv[:, :, 0]
    assert (u >= tiles[:, :1] - 1e-12).all() and (u <= tiles[:, :1] + tiles[:, 1:] + 1e-12).all()
    if m.report["split_vertices"]:
        assert not np.array_equal(np.sort(s.vertex_map[T], axis=1), np.sort(s.triangles[:len(T)], axis=1))
