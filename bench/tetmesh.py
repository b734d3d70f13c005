"""Benchmark of core.map_tet_mesh: a user's own tet mesh onto the ball.

Tet meshes of real shapes (tests/data/meshes, tests/data/creatures) made by TetGen (the `tetgen`
wheel, boundary kept: -Y) and by gmsh (its discrete-surface volume mesher, if the `gmsh` wheel
is installed), saved as .msh and .vtu, read back with core.io and mapped. Per row: tets, the
time per stage (read, checks + sharing test, surface map, interior, write of the ball mesh),
the interior's inverted tets and minimum volume ratio, the largest distance of a boundary node
from its sphere-map position (over the radius), whether the user's nodes are the result's first
nodes, and the split tets. Times are wall clock (perf_counter) and, for the whole map, CPU
(process_time) on a shared machine.

    python bench/tetmesh.py            # the 100k-tet rows and the held-out shapes
    python bench/tetmesh.py --quick    # the 100k-tet TetGen row only (saved with --save)

The table is saved as bench/out/tetmesh.json for docs/results.md (bench/results.py).
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from core import MeshError, map_tet_mesh                                    # noqa: E402
from core.io import read_mesh, read_tet_mesh, write_ball, write_tet_mesh   # noqa: E402
from core.mesh import check_closed_genus0, signed_volume                   # noqa: E402
from core.tetrahedra import signed_volumes                                  # noqa: E402

MESHES = os.path.join(ROOT, "tests", "data", "meshes", "good")
CREATURES = os.path.join(ROOT, "tests", "data", "creatures")
TARGET_SECONDS = 5.0        # the target: at most 5 s for 100k tets
BIG = ("spot", 100_000)     # the 100k-tet row: Spot the cow
# (quadruped_small intersects itself: TetGen and gmsh refuse it)
HELD_OUT = [("hand", 20_000), ("fandisk", 40_000), ("oblong", 10_000), ("octopus_small", 30_000),
            ("blobby_shuffled_orientation", 20_000)]


def surface(name):
    if name in ("octopus_small", "quadruped_small"):
        with np.load(os.path.join(CREATURES, name + ".npz")) as z:
            V, T = z["vertices"], z["triangles"]
    else:
        fn = next(f for f in os.listdir(MESHES) if os.path.splitext(f)[0] == name)
        V, T = read_mesh(os.path.join(MESHES, fn))
    V, T, _ = check_closed_genus0(V, T)       # welded and outward, as a mesher wants it
    return np.asarray(V, np.float64), np.asarray(T, np.int64)


def tetgen_mesh(V, T, tets):
    """TetGen with the boundary kept (-Y), quality (-q1.4/15) and a volume bound for ~tets."""
    import tetgen
    vol = abs(signed_volume(V, T))
    # TetGen's Steiner points push the count above vol / a: 0.6 of the target measured
    a = vol / (0.6 * tets)
    nodes, elem = tetgen.TetGen(V, T.astype(np.int32)).tetrahedralize(
        switches=f"pq1.4/15a{a:.6g}YQ")[:2]
    return np.asarray(nodes, np.float64), np.asarray(elem, np.int64)


def gmsh_file(V, T, tets, path):
    """gmsh's volume mesh of the discrete surface (kept as it is), written by gmsh itself."""
    import gmsh
    import meshio
    stl = path + ".stl"
    meshio.write(stl, meshio.Mesh(V, [("triangle", T)]), binary=True)
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.merge(stl)
        loop = gmsh.model.geo.addSurfaceLoop([s for _, s in gmsh.model.getEntities(2)])
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        # the edge of a regular tet of the mean volume; gmsh's tets come out about half as
        # many as that volume gives (its sizes grade up from the boundary), hence the 2
        h = (6 * np.sqrt(2) * abs(signed_volume(V, T)) / (2 * tets)) ** (1 / 3)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.model.mesh.generate(3)
        gmsh.write(path)
    finally:
        gmsh.finalize()
    os.remove(stl)


def run(name, mesher, ext, tets, tmp):
    row = {"shape": name, "mesher": mesher, "file": ext}
    try:
        V, T = surface(name)
        path = os.path.join(tmp, f"{name}_{mesher}{ext}")
        if mesher == "gmsh" and ext == ".msh":
            gmsh_file(V, T, tets, path)
        else:
            src = tetgen_mesh(V, T, tets) if mesher == "tetgen" else _gmsh_arrays(V, T, tets, tmp)
            write_tet_mesh(path, *src)
        t0 = time.perf_counter()
        src = read_tet_mesh(path)
        row["read"] = time.perf_counter() - t0
        c0, t0 = time.process_time(), time.perf_counter()
        d = map_tet_mesh(src.nodes, src.tets, time_budget=300)
        row["map"], row["cpu"] = time.perf_counter() - t0, time.process_time() - c0
        t0 = time.perf_counter()
        write_ball(os.path.join(tmp, "ball_" + os.path.basename(path)), d, src)
        row["write"] = time.perf_counter() - t0
    except (MeshError, RuntimeError, ImportError, ValueError) as e:
        row["error"] = f"{type(e).__name__}: {e}"[:200]
        return row
    r, n = d.report, len(src.nodes)
    row.update(tets=len(src.tets), nodes=n, sec=r["seconds"], inverted=r["inverted_final"],
               ratio=r["min_volume_ratio"], dev=r["boundary_deviation"],
               first=bool(np.array_equal(d.tet_vertices[:n], src.nodes)),
               positive=int((signed_volumes(d.ball, d.tets) <= 0).sum()) == 0,
               split=r["split_tets"], new_nodes=r["new_nodes"], faces=r["boundary_faces"])
    return row


def _gmsh_arrays(V, T, tets, tmp):
    path = os.path.join(tmp, "gmsh_tmp.msh")
    gmsh_file(V, T, tets, path)
    m = read_tet_mesh(path)
    return m.nodes, m.tets


def table(rows):
    """The markdown lines of the table."""
    out = ["| shape | mesher | file | tets | boundary faces | read s | checks s | surface s | "
           "interior s | map s (CPU) | write s | inverted | min vol ratio | boundary dev | "
           "user nodes first | split tets (new nodes) |",
           "|---|---|---|" + "--:|" * 13]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['shape']} | {r['mesher']} | {r['file']} | ERROR: {r['error']} |")
            continue
        s = r["sec"]
        out.append(f"| {r['shape']} | {r['mesher']} | {r['file']} | {r['tets']} | {r['faces']} | "
              f"{r['read']:.2f} | {s['check']:.2f} | {s['surface']:.2f} | {s['interior']:.2f} | "
              f"{r['map']:.2f} ({r['cpu']:.2f}) | {r['write']:.2f} | {r['inverted']} | "
              f"{r['ratio']:.2e} | {r['dev']:.1e} | {'yes' if r['first'] else 'NO'} | "
              f"{r['split']} ({r['new_nodes']}) |")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--save", action="store_true", help="save a --quick run's table too")
    a = ap.parse_args()
    try:
        import gmsh  # noqa: F401
        meshers = ["tetgen", "gmsh"]
    except ImportError:
        meshers = ["tetgen"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)                 # TetGen leaves its files of a failed run in the cwd
        cases = [(BIG[0], "tetgen", ".msh", BIG[1])]
        if not a.quick:
            cases += [(BIG[0], m, e, BIG[1]) for m in meshers for e in (".msh", ".vtu")
                      if (m, e) != ("tetgen", ".msh")]
            cases += [(s, m, e, n) for s, n in HELD_OUT for m in meshers for e in (".msh", ".vtu")]
        for case in cases:
            rows.append(run(*case, tmp))
            print(f"  {case[0]} {case[1]} {case[2]}: done", file=sys.stderr, flush=True)
    print("Tet mesh input (map_tet_mesh): the user's tets mapped onto the ball, the boundary "
          "fixed at the sphere map")
    lines = table(rows)
    print("\n".join(lines))
    notes = []
    for r in rows:
        if r["shape"] == BIG[0] and "error" not in r:
            per100k = r["map"] * 100_000 / r["tets"]
            notes.append(f"{r['shape']} {r['mesher']} {r['file']}: {per100k:.2f} s per 100k tets "
                         f"(target {TARGET_SECONDS:.0f} s: "
                         f"{'met' if per100k <= TARGET_SECONDS else 'MISSED'})")
            print("  " + notes[-1])
    if not a.quick or a.save:
        _save(rows, lines, notes)


def _save(rows, lines, notes):
    """bench/out/tetmesh.json for docs/results.md (bench/results.py)."""
    from results import write
    columns = [c.strip() for c in lines[0].strip("|").split("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
    cells = [c + ["-"] * (len(columns) - len(c)) for c in cells]
    ok = [r for r in rows if r["shape"] == BIG[0] and "error" not in r]
    summary = [{"map": "tet mesh -> ball", "input": f"{r['shape']}, {r['mesher']} {r['file']}",
                "size": f"{r['tets']} tets", "seconds": r["map"], "folds": r["inverted"],
                "distortion": f"min vol ratio {r['ratio']:.2g}",
                "targets": f"<= {TARGET_SECONDS:.0f} s per 100k tets"} for r in ok[:1]]
    write("tetmesh", cells, columns, title="Tet mesh input (map_tet_mesh)",
          text=["Times in seconds, wall clock; map s in brackets: CPU. boundary dev: the largest "
                "distance of a boundary node from its sphere-map position over the radius."]
          + notes, summary=summary)


if __name__ == "__main__":
    main()
