"""Awkward closed genus-0 test meshes nobody here designed by hand.

"Creatures" are Blender's Skin modifier on branching skeletons (legs, horns, fingers, tentacles),
smoothed by a Subdivision Surface modifier and triangulated; plus two thin coils and a noisy sphere.
Also real meshes at sizes the shared set lacks (20k-60k triangles): the Stanford bunny scan decimated by Blender's Decimate modifier to ~30k triangles,
and the fandisk CAD model with every triangle split in four (~52k, the same surface).
Long thin limbs are what crush the paper's Tutte-started chart (area ratios of 1e-14..1e-19).

    .venv/bin/python bench/creatures.py                 # writes bench/out/creatures/*.npz
    .venv/bin/python bench/creatures.py --tests         # the small ones into tests/data/

`creature(name, subdiv)` returns (V, T); the skeletons are deterministic (seeded jitter).
"""
import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _limb(start, direction, length, segments, radius0, radius1, bend=(0, 0, 0), rng=None):
    """Points and radii of a limb from `start` along `direction`, bending a little per segment."""
    d = np.asarray(direction, float); d /= np.linalg.norm(d)
    pts, rad = [], []
    p = np.asarray(start, float)
    for i in range(1, segments + 1):
        d = d + np.asarray(bend, float) / segments
        if rng is not None:
            d = d + 0.08 * rng.standard_normal(3)
        d /= np.linalg.norm(d)
        p = p + d * length / segments
        pts.append(p.copy())
        rad.append(radius0 + (radius1 - radius0) * i / segments)
    return pts, rad


class _Skeleton:
    def __init__(self):
        self.V, self.R, self.E = [], [], []

    def add(self, p, r, parent=None):
        self.V.append(np.asarray(p, float)); self.R.append(float(r))
        if parent is not None:
            self.E.append((parent, len(self.V) - 1))
        return len(self.V) - 1

    def chain(self, parent, pts, rad):
        for p, r in zip(pts, rad):
            parent = self.add(p, r, parent)
        return parent


def skeleton(name, seed=0):
    rng = np.random.default_rng(seed)
    s = _Skeleton()
    if name == "quadruped":          # body, four legs, neck, head with two horns, tail
        spine = [s.add((-1.0, 0, 0), 0.35)]
        for x in np.linspace(-0.6, 1.0, 5):
            spine.append(s.add((x, 0, 0.05 * np.sin(3 * x)), 0.4, spine[-1]))
        for hip, y in ((spine[1], 0.3), (spine[1], -0.3), (spine[-2], 0.3), (spine[-2], -0.3)):
            pts, rad = _limb(s.V[hip] + (0, y, 0), (0, 0.2 * np.sign(y), -1), 1.4, 6, 0.15, 0.07, rng=rng)
            s.chain(hip, pts, rad)
        pts, rad = _limb(s.V[spine[-1]], (0.6, 0, 1), 0.8, 4, 0.22, 0.18, rng=rng)
        head = s.chain(spine[-1], pts, rad)
        for y in (0.15, -0.15):
            pts, rad = _limb(s.V[head] + (0, y, 0.1), (0.3, 2 * y, 1), 0.9, 6, 0.07, 0.02,
                             bend=(-1.0, 0, 0), rng=rng)
            s.chain(head, pts, rad)
        pts, rad = _limb(s.V[spine[0]], (-1, 0, 0.3), 1.5, 8, 0.1, 0.03, bend=(0, 0.8, -0.5), rng=rng)
        s.chain(spine[0], pts, rad)
    elif name == "octopus":          # a head and eight curling tentacles
        c = s.add((0, 0, 0.5), 0.6)
        b = s.add((0, 0, 0), 0.55, c)
        for k in range(8):
            a = 2 * np.pi * k / 8
            dr = (np.cos(a), np.sin(a), -0.5)
            pts, rad = _limb(np.array(s.V[b]) + 0.3 * np.array(dr), dr, 2.5, 12, 0.14, 0.025,
                             bend=(-np.sin(a) * 2, np.cos(a) * 2, 1.0), rng=rng)
            s.chain(b, pts, rad)
    elif name == "hand":             # a palm with five long jointed fingers and a wrist
        w = s.add((0, -0.6, 0), 0.25)
        p = s.add((0, 0, 0), 0.35, w)
        for k, x in enumerate(np.linspace(-0.4, 0.4, 4)):
            pts, rad = _limb((x, 0.3, 0), (0.05 * x, 1, 0), 1.2 + 0.2 * (k in (1, 2)), 6, 0.09, 0.06,
                             bend=(0, 0, -0.4), rng=rng)
            s.chain(p, pts, rad)
        pts, rad = _limb((0.45, -0.1, 0), (1, 0.6, 0), 0.9, 5, 0.1, 0.07, rng=rng)
        s.chain(p, pts, rad)
    elif name == "spider":           # a body with eight long legs, each with a knee
        c = s.add((0, 0, 0), 0.4)
        a2 = s.add((0.7, 0, 0), 0.3, c)
        for k in range(8):
            a = np.pi * (0.2 + 0.6 * (k % 4) / 3) * (1 if k < 4 else -1)
            base = np.array(s.V[c]) + 0.3 * np.array([np.cos(a), np.sin(a), 0])
            pts, rad = _limb(base, (np.cos(a), np.sin(a), 0.8), 1.2, 5, 0.07, 0.05, rng=rng)
            knee = s.chain(c, pts, rad)
            pts, rad = _limb(s.V[knee], (np.cos(a), np.sin(a), -1.5), 1.6, 7, 0.05, 0.02, rng=rng)
            s.chain(knee, pts, rad)
        pts, rad = _limb(s.V[a2], (1, 0, 0.2), 0.4, 2, 0.25, 0.2, rng=rng)
        s.chain(a2, pts, rad)
    elif name == "centipede":        # a thin body with 38 thin legs
        sp = [s.add((0, 0, 0), 0.15)]
        for x in np.linspace(0.25, 5, 20):
            sp.append(s.add((x, 0, 0), 0.15, sp[-1]))
        for j in sp[1:-1]:
            for y in (1, -1):
                pts, rad = _limb(np.array(s.V[j]) + (0, 0.1 * y, 0), (0, y, -0.6), 1.2, 5, 0.04, 0.015,
                                 rng=rng)
                s.chain(j, pts, rad)
    else:
        raise ValueError(f"unknown creature {name!r}")
    return np.array(s.V), np.array(s.R), np.array(s.E)


def creature(name, subdiv=1, seed=0):
    """Skin + Subdivision Surface modifiers in Blender (bpy), triangulated. Returns (V, T)."""
    import bpy
    import bmesh
    P, R, E = skeleton(name, seed)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new(name)
    me.from_pydata(P.tolist(), E.tolist(), [])
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    sk = ob.modifiers.new("skin", "SKIN")
    sk.use_smooth_shade = True
    for sv, r in zip(me.skin_vertices[0].data, R):
        sv.radius = (r, r)
    me.skin_vertices[0].data[0].use_root = True
    if subdiv:
        sd = ob.modifiers.new("subsurf", "SUBSURF")
        sd.levels = subdiv
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    bm = bmesh.new()
    bm.from_mesh(ev.to_mesh())
    # the Skin modifier's hull at a many-branch node can leave a hole or a loose vertex: close it
    bmesh.ops.delete(bm, geom=[v for v in bm.verts if not v.link_faces], context="VERTS")
    bmesh.ops.holes_fill(bm, edges=bm.edges[:], sides=0)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    bm.verts.index_update()
    V = np.array([v.co[:] for v in bm.verts])
    T = np.array([[v.index for v in f.verts] for f in bm.faces], dtype=np.int64)
    bm.free()
    return split_pinched(V, T)


def decimated(V, T, ratio):
    """Blender's Decimate modifier (edge collapse) on a mesh, triangulated. Returns (V, T)."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new("real")
    me.from_pydata(V.tolist(), [], T.tolist())
    ob = bpy.data.objects.new("real", me)
    bpy.context.scene.collection.objects.link(ob)
    dec = ob.modifiers.new("decimate", "DECIMATE")
    dec.decimate_type, dec.ratio, dec.use_collapse_triangulate = "COLLAPSE", float(ratio), True
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    Vd = np.array([v.co[:] for v in ev.vertices])
    Td = np.array([p.vertices[:] for p in ev.polygons], dtype=np.int64)
    return Vd, Td


def split_in_four(V, T):
    """Every triangle split in four at its edge midpoints (the same surface, 4x the triangles)."""
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    u, inv = np.unique(e, axis=0, return_inverse=True)
    mid = len(V) + inv.reshape(3, -1).T                      # midpoints of (01, 12, 20)
    Vn = np.vstack([V, 0.5 * (V[u[:, 0]] + V[u[:, 1]])])
    a, b, c = T.T
    m01, m12, m20 = mid.T
    Tn = np.concatenate([np.stack(x, 1) for x in
                         ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])
    return Vn, Tn


def real_variants():
    """(file name, V, T) of the real meshes at bench sizes (see the module docstring)."""
    sys.path.insert(0, ROOT)
    from core.io import read_mesh
    good = os.path.join(ROOT, "tests", "data", "meshes", "good")
    V, T = read_mesh(os.path.join(good, "bunny.off"))
    yield ("bunny_30k", *decimated(V, T, 0.4))
    V, T = read_mesh(os.path.join(good, "fandisk.off"))
    yield ("fandisk_52k", *split_in_four(V, T))
    V, T = read_mesh(os.path.join(good, "hand.off"))
    yield ("hand_slivers", *slivers(V, T))


def slivers(V, T, fraction=0.05, eps=1e-9, seed=3):
    """A random `fraction` of the triangles split in three at a point `eps` (relative) off one edge's
    midpoint towards the centroid: one near-zero-area sliver each (relative area ~1e-10 at
    eps=1e-9), above the zero-area thresholds of core.mesh and membrane.rest_shapes. Saved in float64: float32 would move the
    sliver's apex by more than its height."""
    pick = np.random.default_rng(seed).random(len(T)) < fraction
    a, b, c = T[pick].T
    m = 0.5 * (V[a] + V[b])
    apex = m + eps * ((V[a] + V[b] + V[c]) / 3 - m)
    k = len(V) + np.arange(int(pick.sum()))
    Tn = np.concatenate([T[~pick], np.stack([a, b, k], 1), np.stack([b, c, k], 1), np.stack([c, a, k], 1)])
    return np.vstack([V, apex]), Tn


def split_pinched(V, T):
    """A vertex where separate sheets of triangles touch (the Skin hull of crossing limbs) becomes
    one vertex per sheet, all at the same position: a closed manifold that touches itself at a
    point."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    m = len(T)
    # corners of one vertex are linked across every edge at it that two triangles share (either
    # winding: the Skin hull's filled holes may be wound either way)
    seen, src, dst = {}, [], []
    for t, tri in enumerate(T.tolist()):
        for i in range(3):
            a, b = tri[i], tri[(i + 1) % 3]
            ca, cb = 3 * t + i, 3 * t + (i + 1) % 3
            k, c = ((a, b), (ca, cb)) if a < b else ((b, a), (cb, ca))   # corners of (lo, hi)
            if k in seen:
                o = seen.pop(k)
                src += [c[0], c[1]]; dst += [o[0], o[1]]
            else:
                seen[k] = c
    G = sp.coo_matrix((np.ones(len(src)), (src, dst)), shape=(3 * m, 3 * m))
    _, lab = connected_components(G, directed=False)
    pair = np.stack([T.ravel(), lab], axis=1)
    uniq, inv = np.unique(pair, axis=0, return_inverse=True)
    return V[uniq[:, 0]], inv.reshape(m, 3)


def coil(turns=6, n_around=16, n_along=600, R=1.0, r=0.08, pitch=0.35, transport=False):
    """A closed thin helical tube (capped ends), a long limb that winds round. Its rings' frames
    keep Z up (Blender's curve twist mode "Z-Up"), or with `transport` are carried along by
    parallel transport (its "Minimum" twist mode): then the rings' columns turn round the tube
    against its shortest path, and the paper's chart twists and folds (atlas.untwist_theta)."""
    t = np.linspace(0, 2 * np.pi * turns, n_along)
    C = np.stack([R * np.cos(t), R * np.sin(t), pitch * t / (2 * np.pi)], 1)
    Tg = np.gradient(C, axis=0); Tg /= np.linalg.norm(Tg, axis=1, keepdims=True)
    Nn = np.cross(Tg, [0, 0, 1.0]); Nn /= np.linalg.norm(Nn, axis=1, keepdims=True)
    if transport:
        for k in range(1, n_along):      # carry the first frame along: no twist round the tangent
            v = Nn[k - 1] - (Nn[k - 1] @ Tg[k]) * Tg[k]
            Nn[k] = v / np.linalg.norm(v)
    Bn = np.cross(Tg, Nn)
    a = 2 * np.pi * np.arange(n_around) / n_around
    ring = C[:, None] + r * (np.cos(a)[None, :, None] * Nn[:, None] + np.sin(a)[None, :, None] * Bn[:, None])
    V = np.vstack([ring.reshape(-1, 3), C[0] - r * Tg[0], C[-1] + r * Tg[-1]])
    i = np.arange(n_along - 1)[:, None] * n_around
    j = np.arange(n_around)[None, :]
    a0, a1 = i + j, i + (j + 1) % n_around
    b0, b1 = a0 + n_around, a1 + n_around
    T = np.vstack([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    s, e = len(V) - 2, len(V) - 1
    last = (n_along - 1) * n_around
    T = np.vstack([T, np.stack([np.full(n_around, s), (j[0] + 1) % n_around, j[0]], 1),
                   np.stack([np.full(n_around, e), last + j[0], last + (j[0] + 1) % n_around], 1)])
    return V, T


def noisy_sphere(level=4, amplitude=0.6, seed=0):
    """An ico-sphere with strong radial noise per vertex (spiky, far from star-convex locally)."""
    sys.path.insert(0, ROOT)
    from demo_scenes.domains import icosphere
    V, T = icosphere(level)
    rng = np.random.default_rng(seed)
    return V * (1 + amplitude * rng.random(len(V)))[:, None], T


def save(path, V, T, dtype=np.float32):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez_compressed(path, vertices=V.astype(dtype), triangles=T.astype(np.int32))


def load(path):
    with np.load(path) as z:
        return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)


# (file name, builder, args): small ones for the tests, bigger ones for the bench
TEST_MESHES = [("quadruped_small", "quadruped", 1), ("octopus_small", "octopus", 1)]
BENCH_MESHES = [("quadruped", "quadruped", 2), ("octopus", "octopus", 2), ("hand_creature", "hand", 2),
                ("spider", "spider", 2), ("octopus_fine", "octopus", 3), ("spider_fine", "spider", 3),
                ("centipede", "centipede", 1)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tests", action="store_true", help="write the small test meshes to tests/data/")
    a = ap.parse_args()
    if a.tests:
        for fname, name, sub in TEST_MESHES:
            V, T = creature(name, sub)
            save(os.path.join(ROOT, "tests", "data", "creatures", fname + ".npz"), V, T)
            print(fname, len(V), len(T))
        return
    out = os.path.join(ROOT, "bench", "out", "creatures")
    for fname, name, sub in BENCH_MESHES:
        V, T = creature(name, sub)
        save(os.path.join(out, fname + ".npz"), V, T)
        print(fname, len(V), len(T))
    V, T = coil()
    save(os.path.join(out, "coil.npz"), V, T); print("coil", len(V), len(T))
    # a thin coil: 12 around, tube radius 0.05, parallel-transported rings
    V, T = coil(n_around=12, r=0.05, transport=True)
    save(os.path.join(out, "thin_coil.npz"), V, T); print("thin_coil", len(V), len(T))
    V, T = noisy_sphere()
    save(os.path.join(out, "noisy_sphere.npz"), V, T); print("noisy_sphere", len(V), len(T))
    for fname, V, T in real_variants():
        save(os.path.join(ROOT, "bench", "out", "real", fname + ".npz"), V, T,
             np.float64 if fname == "hand_slivers" else np.float32)
        print(fname, len(V), len(T))


if __name__ == "__main__":
    main()
