"""Everyday meshes through core.map_parts (every part on its own sphere, holes capped): Suzanne
as Blender ships it and subdivided, the 26 bones, an open cylinder, and the open elephant scan.

    .venv/bin/python bench/parts.py [--quick]

Suzanne comes from Blender (bpy, as a module); its subdivided rows are Catmull-Clark levels 2 and
3 with every quad cut into four triangles round its centre. --quick leaves out the largest row.
Columns: input triangles, parts, holes capped, CPU seconds of map_parts (time.process_time, one
run), triangles flipped on their sphere, the worst part's area distortion p95, and the result
(a refusal quotes the start of its message). The table is saved with bench/results.py
(bench/out/parts.json).
"""
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import core  # noqa: E402
from core.io import read_mesh  # noqa: E402
from results import _cell, write  # noqa: E402

COLUMNS = ["mesh", "triangles", "parts", "holes", "CPU s", "flipped", "area p95", "result"]
DATA = os.path.join(ROOT, "tests", "data", "meshes")


def suzanne(levels=0):
    """Blender's Suzanne, Catmull-Clark `levels` times; with levels, quads fanned into four."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    if levels:
        m = obj.modifiers.new("subdivision", 'SUBSURF')
        m.levels = levels
    me = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    V = np.array([v.co[:] for v in me.vertices], dtype=np.float64)
    faces = [list(p.vertices) for p in me.polygons]
    if not levels:
        me.calc_loop_triangles()
        return V, np.array([t.vertices[:] for t in me.loop_triangles], dtype=np.int64)
    quads = np.array([f for f in faces if len(f) == 4], dtype=np.int64)
    assert len(quads) == len(faces), "Catmull-Clark gives quads only"
    centre = len(V) + np.arange(len(quads))
    V = np.vstack([V, V[quads].mean(axis=1)])
    T = np.concatenate([np.stack([quads[:, k], quads[:, (k + 1) % 4], centre], axis=1)
                        for k in range(4)])
    return V, T


def open_cylinder(n=64, rings=32, height=4.0):
    """A tube of radius 1 with both ends open (two holes)."""
    a = 2 * np.pi * np.arange(n) / n
    z = np.linspace(0, height, rings + 1)
    V = np.stack([np.tile(np.cos(a), rings + 1), np.tile(np.sin(a), rings + 1),
                  np.repeat(z, n)], axis=1)
    i, j = np.meshgrid(np.arange(rings), np.arange(n), indexing="ij")
    p, q = i * n + j, i * n + (j + 1) % n
    T = np.concatenate([np.stack([p, q, q + n], -1), np.stack([p, q + n, p + n], -1)]).reshape(-1, 3)
    return V, T


def row(name, V, T):
    t0 = time.process_time()
    try:
        m = core.map_parts(V, T)
    except core.MeshError as e:
        msg = str(e)
        return dict(mesh=name, triangles=len(T), **{"CPU s": time.process_time() - t0},
                    result="refused: " + (msg[:90] + "..." if len(msg) > 90 else msg))
    r = m.report
    return {"mesh": name, "triangles": len(T), "parts": r["parts"], "holes": r["holes_closed"],
            "CPU s": time.process_time() - t0, "flipped": r["flipped"],
            "area p95": r["area_distortion_p95"], "result": "mapped"}


def meshes(quick):
    yield "suzanne", lambda: suzanne()
    yield "suzanne_31k", lambda: suzanne(2)
    if not quick:
        yield "suzanne_126k", lambda: suzanne(3)
    yield "bones_26_parts", lambda: read_mesh(os.path.join(DATA, "bad", "bones_26_components.off"))
    yield "open_cylinder", lambda: open_cylinder()
    yield "elephant_open", lambda: read_mesh(os.path.join(DATA, "bad", "elephant_with_holes_open.off"))


def main():
    quick = "--quick" in sys.argv
    print("| " + " | ".join(COLUMNS) + " |")
    print("|:--|--:|--:|--:|--:|--:|--:|:--|")
    rows = []
    for name, make in meshes(quick):
        V, T = make()
        rows.append(row(name, np.asarray(V, np.float64), np.asarray(T, np.int64)))
        print("| " + " | ".join(_cell(rows[-1].get(c)) for c in COLUMNS) + " |", flush=True)
    if not quick or "--save" in sys.argv:
        write("parts", rows, COLUMNS, title="Everyday meshes, every part on its own sphere "
              "(`bench/parts.py`)", text=[__doc__.split("\n\n")[2].replace("\n", " ")])


if __name__ == "__main__":
    main()
