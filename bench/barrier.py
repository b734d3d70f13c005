"""Benchmark of the interior solve's building blocks, per call and per tet.

On TetGen tets of real surfaces (tests/data/meshes, the surface's vertices fixed at their sphere
map, tetrahedra.split_fixed, the springs' start): the barrier energy's set-up (the Hessian's
sparse pattern), one gradient + projected Hessian (grad_hess, with the untangling's eps and at a
valid configuration), the energy and F (the line search's calls), the sparse assembly, and
split_fixed, truss_stiffness, signed_volumes; then the tet mesher's worker: wall seconds of the
first call (the worker starts) and of the next ones (it is kept), against TetGen run in this
process. CPU times (process_time, best of --repeat) on one BLAS thread; the mesher's are wall.

    python bench/barrier.py                    # fandisk, spot, bunny
    python bench/barrier.py --only fandisk --repeat 7
"""
import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import core  # noqa: E402
from core import interior, tetrahedra as tt, truss, volume  # noqa: E402
from core.io import read_mesh  # noqa: E402

MESHES = os.path.join(ROOT, "tests", "data", "meshes", "good")
SHAPES = ("fandisk.off", "spot.ply", "bunny.off")


def best(f, repeat):
    t = float("inf")
    for _ in range(repeat):
        c = time.process_time()
        out = f()
        t = min(t, time.process_time() - c)
    return t, out


def tets_of(name):
    V, T = read_mesh(os.path.join(MESHES, name))
    S = core.map_surface(V, T)
    from core.prefetch import max_volume
    opts = dict(max_volume=max_volume(S.vertices, 0.05))     # map_domain's default tet size
    X, tets = tt.conforming_tets(S.vertices, S.triangles, **opts)
    b = np.zeros(len(X), bool)
    b[:len(S.vertices)] = True
    return S, X, tets, b, opts


def row(name, repeat):
    S, X, tets, b, opts = tets_of(name)
    out = {}
    out["split_fixed"], s = best(lambda: tt.split_fixed(X, tets, b), repeat)
    E = tt.edges_of(s.tets)
    out["truss_stiffness"], _ = best(lambda: truss.truss_stiffness(s.X, E), repeat)
    Y = interior.spring_map(s.X, s.tets, s.boundary, S.sphere)
    out["signed_volumes"], _ = best(lambda: tt.signed_volumes(Y, s.tets), repeat)
    out["init"], En = best(lambda: interior.regular_energy(s.tets, ~s.boundary, Y), repeat)
    En.eps = 0.1
    out["grad_hess eps"], (_, H) = best(lambda: En.grad_hess(Y), repeat)
    out["assemble"], _ = best(lambda: En.assemble_free(H), repeat)
    En.eps = None
    out["grad_hess valid"], _ = best(lambda: En.grad_hess(s.X), repeat)
    out["energy"], _ = best(lambda: En.energy(s.X), repeat)
    out["F"], _ = best(lambda: En.F(s.X), repeat)
    nt = len(s.tets)
    print(f"{name}: {len(S.triangles)} triangles, {nt} tets after split_fixed")
    for k, v in out.items():
        print(f"  {k:16s} {v:8.4f} s CPU  {v / nt * 1e6:6.2f} us/tet")
    mesher(S, opts, repeat)


def mesher(S, opts, repeat):
    import tetgen
    tt._stop_idle()
    sw = f"pq1.5/10Ya{opts['max_volume']:.17g}Q"
    walls = []
    for _ in range(repeat + 1):
        w = time.perf_counter()
        tt.run_mesher("tetgen", S.vertices, S.triangles, {"switches": sw})
        walls.append(time.perf_counter() - w)
    w = time.perf_counter()
    tetgen.TetGen(S.vertices, S.triangles.astype(np.int32)).tetrahedralize(switches=sw)
    inproc = time.perf_counter() - w
    print(f"  run_mesher wall: first {walls[0]:.3f} s (worker starts), then "
          f"{min(walls[1:]):.3f}-{max(walls[1:]):.3f} s; TetGen in process {inproc:.3f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="mesh names (without extension)")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    for name in SHAPES:
        if a.only and os.path.splitext(name)[0] not in a.only:
            continue
        row(name, a.repeat)


if __name__ == "__main__":
    main()
