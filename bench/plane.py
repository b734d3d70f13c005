"""CPU time (time.process_time) of the paper route end to end (map_surface, defaults) against
another checkout of the code, one fresh process per (mesh, checkout), alternating, so both see the
same machine load. Prints per row: CPU s of 'dissection+shell', relaxation steps, total CPU s, and
the returned map's quality (area p95, mean angle, flips, coverage, UV flips).

    OMP_NUM_THREADS=1 .venv/bin/python bench/plane.py --ref /work/main [--only bunny.off] [--repeat 2]
"""
import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESHES = ["bunny.off", "hand.off", "spot.ply", "fandisk.off", "bunny_30k", "fandisk_52k",
          "maze (fine)", "star (fine)", "ico-sphere 100k"]


def _load(root, label):
    sys.path.insert(0, root)
    if label == "ico-sphere 100k":
        from demo_scenes.domains import icosphere_with_faces
        return icosphere_with_faces(100000, exact=True)
    if label.endswith(" (fine)"):
        from demo_scenes.domains import domain
        return domain(label[:-7], fine=True)
    if label in ("bunny_30k", "fandisk_52k"):
        import numpy as np
        with np.load(os.path.join(HERE, "bench", "out", "real", label + ".npz")) as z:
            return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)
    from core.io import read_mesh
    return read_mesh(os.path.join(HERE, "tests", "data", "meshes", "good", label))


def _one(root, label):
    V, T = _load(root, label)
    import core
    from core import surface, membrane
    cpu_in = {}

    def clocked(name, f):
        def g(*a, **k):
            c = time.process_time()
            try:
                return f(*a, **k)
            finally:
                cpu_in[name] = cpu_in.get(name, 0.0) + time.process_time() - c
        return g
    surface._find_chart = clocked("shell", surface._find_chart)
    membrane.newton_sphere = clocked("relax", membrane.newton_sphere)
    membrane.solve_plane = clocked("plane", membrane.solve_plane)
    c0, w0 = time.process_time(), time.perf_counter()
    m = core.map_surface(V, T)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    r = m.report
    pm = r["paper_map"] or {}
    print(json.dumps(dict(cpu=cpu, wall=wall, shell=cpu_in.get("shell", 0.0),
                          relax_s=cpu_in.get("relax", 0.0), plane_s=cpu_in.get("plane", 0.0), steps=r["relax_iterations"],
                          plane=r["newton_iterations"], route=r["path"],
                          p95=r.get("area_distortion_p95"), ang=r.get("angle_distortion_mean_deg"),
                          flip=r.get("flipped"), cov=r.get("coverage"), uvf=r["uv_flipped"],
                          paper_p95=pm.get("area_distortion_p95"))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", default="/work/main")
    ap.add_argument("--only", action="append")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        return _one(*a.one)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    for label in a.only or MESHES:
        for rep in range(a.repeat):
            for name, root in (("ref", os.path.abspath(a.ref)), ("this", HERE)):
                out = subprocess.run([sys.executable, __file__, "--one", root, label], env=env,
                                     capture_output=True, text=True, cwd=root)
                if out.returncode:
                    print(label, name, "failed:", out.stderr.strip().splitlines()[-1:], flush=True)
                    continue
                d = json.loads(out.stdout.strip().splitlines()[-1])
                print(f"{label:16s} {name:4s} cpu {d['cpu']:6.2f} s  shell {d['shell']:5.2f}  plane {d['plane_s']:5.2f} ({d['plane']:2d})"
                      f"  relax {d['relax_s']:5.2f} ({d['steps']:2d})  {d['route']:12s} p95 {d['p95']:.3f}"
                      f"  ang {d['ang']:.2f}  flip {d['flip']}  cov {d['cov']:.4f}  uvf {d['uvf']}"
                      f"  paper p95 {d['paper_p95']}", flush=True)


if __name__ == "__main__":
    main()
