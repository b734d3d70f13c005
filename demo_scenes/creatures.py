"""Creature-like domains that nobody here shaped vertex by vertex: unions of capsules (Blender
metaballs, polygonized by Blender) for a quadruped (body, neck, head, four legs, a tail) and an
octopus (a head and eight curling arms). Thin limbs joined to a bulky body are what make the
interior map hard (issue 10).

Needs the bpy module (a project requirement). The small versions used by the tests are stored
as OFF files in tests/data/creatures/ (``python -m demo_scenes.creatures`` rewrites them), so
the core tests do not start Blender.

    V, T = octopus(resolution=0.05)     # float64 (n,3), int64 (m,3), closed genus 0
"""
import os
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data", "creatures")
TEST_RESOLUTION = 0.08


def _metaball_mesh(balls, capsules, resolution, threshold=0.6):
    """Polygonize a metaball union. balls: (centre, radius); capsules: (a, b, radius)."""
    import bpy
    from mathutils import Vector
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mb = bpy.data.metaballs.new("creature")
    mb.resolution = mb.render_resolution = float(resolution)
    mb.threshold = threshold
    obj = bpy.data.objects.new("creature", mb)
    bpy.context.scene.collection.objects.link(obj)
    for c, r in balls:
        el = mb.elements.new(type='BALL')
        el.co, el.radius = c, r
    for a, b, r in capsules:
        a, b = Vector(a), Vector(b)
        el = mb.elements.new(type='CAPSULE')
        el.co, el.radius, el.size_x = (a + b) / 2, r, (b - a).length / 2
        el.rotation = Vector((1, 0, 0)).rotation_difference((b - a).normalized())
    m = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    V = np.array([v.co[:] for v in m.vertices], np.float64)
    T = []
    for p in m.polygons:                       # triangles and quads
        f = p.vertices[:]
        T.extend([f[0], f[k], f[k + 1]] for k in range(1, len(f) - 1))
    return V, np.array(T, np.int64)


def _limb(points, r0, r1):
    """Capsules along a polyline, radius tapering from r0 to r1."""
    k = len(points) - 1
    return [(points[i], points[i + 1], r0 + (r1 - r0) * i / max(k - 1, 1)) for i in range(k)]


def quadruped(resolution=0.05):
    """Body along X, neck and head at +X, four legs down (-Z), a thin tail at -X."""
    caps = [((-0.6, 0, 0.8), (0.6, 0, 0.85), 0.32)]                                # body
    caps += _limb([(0.6, 0, 0.85), (0.95, 0, 1.15), (1.15, 0, 1.35)], 0.17, 0.15)  # neck
    balls = [((1.3, 0, 1.35), 0.24)]                                               # head
    for x in (0.5, -0.5):
        for y in (-0.2, 0.2):
            caps += _limb([(x, y, 0.7), (x + 0.03, y, 0.35), (x + 0.08, y, 0.02)], 0.2, 0.17)
    caps += _limb([(-0.6, 0, 0.85), (-1.0, 0, 1.0), (-1.3, 0, 1.3)], 0.16, 0.13)   # tail
    return _metaball_mesh(balls, caps, resolution)


def octopus(resolution=0.05, arms=8):
    """A head over a mantle and eight arms, each going down and out, curling up at the tip."""
    balls = [((0, 0, 0.7), 0.6)]
    caps = []
    for a in range(arms):
        th = 2 * np.pi * a / arms
        p = [(0.3 * np.cos(th), 0.3 * np.sin(th), 0.25)]
        for s in range(1, 5):
            t = s / 4
            rad, z, tw = 0.3 + 1.2 * t, 0.15 - 0.45 * t + 0.55 * t ** 3, th + 0.4 * t * t
            p.append((rad * np.cos(tw), rad * np.sin(tw), z))
        caps += _limb(p, 0.25, 0.16)
    return _metaball_mesh(balls, caps, resolution)


CREATURES = {"quadruped": quadruped, "octopus": octopus}


def load(name):
    """The stored small version (tests/data/creatures/<name>.off) without Blender."""
    from core.io import read_mesh
    return read_mesh(os.path.join(DATA, name + ".off"))


if __name__ == "__main__":
    import sys
    sys.path.insert(0, ROOT)
    from core.mesh import check_closed_genus0
    os.makedirs(DATA, exist_ok=True)
    for nm, fn in CREATURES.items():
        V, T, _ = check_closed_genus0(*fn(resolution=TEST_RESOLUTION))
        with open(os.path.join(DATA, nm + ".off"), "w") as f:
            f.write(f"OFF\n{len(V)} {len(T)} 0\n")
            f.writelines(f"{x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V)
            f.writelines(f"3 {a} {b} {c}\n" for a, b, c in T)
        Vf, Tf, _ = check_closed_genus0(*fn())
        print(f"{nm}: test {len(V)} V / {len(T)} F, default {len(Vf)} V / {len(Tf)} F")
