"""Benchmark of the inside mapping (solid -> ball): time and peak memory per stage at about 10k,
50k and 200k tets (fTetWild on the paper's surface of revolution), truss vs final inverted
counts, a synthetic tet-subdivided grid (no fTetWild) for the 100k targets and the 1M-tet memory
estimate, and a clearance/curvature table along a planned path (paper Fig. 4(d)).

Each case runs in its own subprocess so ru_maxrss is that case's peak. Per-stage peaks are
tracemalloc peaks (numpy buffers; fTetWild's C++ heap is only in ru_maxrss).

    python bench/domain.py                 # 10k, 50k, 200k + grids + path
    python bench/domain.py --quick         # 10k only + 100k grid + path
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __name__ == "__main__":
    sys.path.insert(0, ROOT)  # bench script, not part of the add-on

# fTetWild's count is dominated by the surface envelope, not the edge length (measured on the
# fine revolution: 0.095 -> 9.9k, 0.055 -> 12.4k, 0.035 -> 26.7k tets); the finer two factors
# below are extrapolations aimed at ~50k / ~200k and were not run in the last measurement.
EDGE_FOR = {"10k": 0.095, "50k": 0.018, "200k": 0.008}


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def case_ftetwild(label):
    import tracemalloc
    import numpy as np
    import core
    from demo_scenes import domains as D
    V, T = D.domain("revolution", fine=True)
    peaks, cur = {}, {"stage": None}
    tracemalloc.start()

    def progress(stage, f):
        if stage != cur["stage"]:
            if cur["stage"] is not None:
                peaks[cur["stage"]] = max(peaks.get(cur["stage"], 0), tracemalloc.get_traced_memory()[1])
            tracemalloc.reset_peak()
            cur["stage"] = stage
    t0 = time.perf_counter()
    dm = core.map_domain(V, T, tet_edge_length=EDGE_FOR[label], progress=progress)
    total = time.perf_counter() - t0
    peaks[cur["stage"]] = tracemalloc.get_traced_memory()[1]
    r = dm.report
    return {"case": f"revolution l={EDGE_FOR[label]} (~{label})", "tets": r["tets"], "seconds": r["seconds"], "total": total,
            "inverted_truss": r["inverted_truss"], "inverted_final": r["inverted_final"],
            "min_vr": r["min_volume_ratio"], "peak_mb": {k: v / 2 ** 20 for k, v in peaks.items()},
            "rss_mb": _rss_mb(), "method": r.get("hyperelastic", {}).get("method", "-")}


def _twisted_grid(n, degrees=150.0):
    import numpy as np
    from core.tetrahedra import grid_tets, boundary_faces
    X, tets = grid_tets(n, n, n, lo=(-0.5, -0.5, 0.0), hi=(0.5, 0.5, 1.0))
    bF = boundary_faces(tets)
    b = np.zeros(len(X), bool); b[bF.ravel()] = True
    th = np.radians(degrees) * X[:, 2]
    Xt = np.stack([np.cos(th) * X[:, 0] - np.sin(th) * X[:, 1],
                   np.sin(th) * X[:, 0] + np.cos(th) * X[:, 1], X[:, 2]], axis=1)
    return X, tets, b, Xt[b]


def case_grid(n, max_iter):
    """Twisted box (the truss provably inverts it): truss + hyperelastic without fTetWild."""
    from core.domain import map_interior
    X, tets, b, targets = _twisted_grid(n)
    t0 = time.perf_counter()
    opts = {"max_iter": max_iter} if max_iter else None
    Y, r = map_interior(X, tets, b, targets, interior="hyperelastic" if max_iter else "auto",
                        hyperelastic_options=opts)
    total = time.perf_counter() - t0
    return {"case": f"twisted grid n={n}" + (f" ({max_iter} Newton it.)" if max_iter else ""),
            "tets": int(tets.shape[0]), "seconds": r["seconds"], "total": total,
            "inverted_truss": r["inverted_truss"], "inverted_final": r["inverted_final"],
            "min_vr": r["min_volume_ratio"], "peak_mb": {}, "rss_mb": _rss_mb(),
            "method": r.get("hyperelastic", {}).get("method", "-")}


def case_path():
    import numpy as np
    import core
    from demo_scenes import domains as D
    V, T = D.domain("maze")
    dm = core.map_domain(V, T, tet_edge_length=0.08)
    C = dm.tet_vertices[dm.tets[::5]].mean(axis=1)
    clr = dm.clearance(C)
    lo, hi = np.percentile(C[:, 0], [15, 85])
    a = np.flatnonzero(C[:, 0] <= lo); b = np.flatnonzero(C[:, 0] >= hi)
    p = dm.plan_path(C[a[np.argmax(clr[a])]], C[b[np.argmax(clr[b])]], samples=200)
    return {"case": "path", "length": p.length, "bend": p.bend, "clearance": p.clearance.tolist(),
            "curvature": p.curvature.tolist(), "tets": dm.report["tets"],
            "inverted_final": dm.report["inverted_final"]}


def _run(args):
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--case", json.dumps(args)],
                         capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        return {"case": str(args), "error": out.stderr.strip().splitlines()[-1:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-1m", action="store_true")
    a = ap.parse_args()
    if a.case:
        c = json.loads(a.case)
        kind = c.pop("kind")
        res = {"ftetwild": case_ftetwild, "grid": case_grid, "path": case_path}[kind](**c)
        print(json.dumps(res))
        return
    cases = [{"kind": "ftetwild", "label": "10k"}]
    if not a.quick:
        cases += [{"kind": "ftetwild", "label": "50k"}, {"kind": "ftetwild", "label": "200k"}]
    cases += [{"kind": "grid", "n": 26, "max_iter": 0}]          # ~105k tets, full solve
    if not (a.quick or a.no_1m):
        cases += [{"kind": "grid", "n": 55, "max_iter": 2}]      # ~1M tets, memory estimate
    rows = [_run(c) for c in cases]
    stages = ["tetrahedralize", "boundary_transfer", "truss", "hyperelastic", "queries"]
    hdr = (f"{'case':34s} {'tets':>8s} " + " ".join(f"{s[:10]:>10s}" for s in stages)
           + f" {'total s':>8s} {'inv truss':>9s} {'inv final':>9s} {'min vr':>8s} {'peak MB':>8s} {'rss MB':>8s}")
    print("Inside mapping benchmark (seconds per stage; peak MB = max tracemalloc peak over stages)")
    print(hdr); print("-" * len(hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['case']:34s} ERROR {r['error']}"); continue
        sec = r["seconds"]
        pk = max(r["peak_mb"].values()) if r["peak_mb"] else float("nan")
        print(f"{r['case']:34s} {r['tets']:8d} " + " ".join(f"{sec.get(s, float('nan')):10.2f}" for s in stages)
              + f" {r['total']:8.1f} {r['inverted_truss']:9d} {r['inverted_final']:9d} {r['min_vr']:8.3f}"
              + f" {pk:8.0f} {r['rss_mb']:8.0f}")
    print("targets: truss+transfer for 100k tets <= 5 s; hyperelastic repair of 100k <= 60 s; "
          "peak memory for 1M tets <= 8 GB (1M row: synthetic grid, no fTetWild; rss after truss + 2 "
          "Newton iterations, which allocate the same per-iteration buffers as a full run)")
    p = _run({"kind": "path"})
    if "error" in p:
        print("path: ERROR", p["error"]); return
    print(f"\nPath through the maze ({p['tets']} tets, inverted {p['inverted_final']}): "
          f"length {p['length']:.4f}, inward bend {p['bend']}")
    print(f"{'sample':>6s} {'clearance':>10s} {'curvature':>10s}")
    for i in range(0, len(p["clearance"]), 10):
        print(f"{i:6d} {p['clearance'][i]:10.5f} {p['curvature'][i]:10.3f}")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        ax[0].plot(p["clearance"]); ax[0].set_ylabel("clearance")
        ax[1].plot(p["curvature"]); ax[1].set_ylabel("curvature"); ax[1].set_xlabel("sample")
        fig.tight_layout()
        fn = os.path.join(ROOT, "bench", "domain_path.png")
        fig.savefig(fn, dpi=100)
        print("plot:", fn)
    except ImportError:
        print("(matplotlib not installed: no plot)")


if __name__ == "__main__":
    main()
