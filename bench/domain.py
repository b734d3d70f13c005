"""Benchmark of the inside mapping (solid -> ball).

1. The main table: real meshes made by other people (tests/data/meshes: hand, spot, fandisk,
   bunny; bench/out/real: the bunny decimated to 30k triangles, fandisk split to 52k), the
   paper-style maze (7 blind holes), the quadruped and octopus creatures of bench/creatures.py
   and an ico-sphere with 60 % radial noise, each by the default route (conforming TetGen tets,
   fTetWild where the surface intersects itself) beside the fTetWild route: time per stage,
   tets, the start's inverted count (the springs), the final one, the minimum volume ratio, the
   input vertices outside the ball map and the largest |to_ball(v) - sphere(v)| / R over the
   input vertices (the sphere-map error).
2. fTetWild's knobs (stop_energy, num_opt_iter, coarsen, edge_length) against tet count,
   fTetWild time, the start's inverted tets and the repair time they cause.
3. Reproducibility: fTetWild with all threads vs one thread (time, and whether two runs give
   the same tets).
4. A twisted grid of ~105k tets (no tet mesher): the repair at 100k tets.
5. A path through the maze: raw vs smooth curvature and the Fig. 4(d) plot (matplotlib).
6. Fresh fTetWild draws of maze7 at coarse densities (tet_edge_length 0.15 and 0.16, ~5k tets),
   where the repair is tightest: how many end valid (0 inverted), and what the last resorts did.

Each case runs in its own subprocess (ru_maxrss is that case's peak). The tables are saved with
bench/results.py (bench/out/domain.json, domain_knobs.json) for docs/results.md.

    python bench/domain.py            # everything
    python bench/domain.py --quick    # the main table and the path only
    python bench/domain.py --shape spot [--shape maze7 ...]   # only these rows of the table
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

from results import markdown_table, write  # noqa: E402
CREATURE_DIR = os.path.join(ROOT, "bench", "out", "creatures")
MESHES = os.path.join(ROOT, "tests", "data", "meshes", "good")
REAL = ["hand", "spot", "fandisk", "bunny"]         # tests/data/meshes: made by other people
SCANS = ["bunny_30k", "fandisk_52k"]    # bench/out/real: a decimated scan, a 52k-triangle model
SHAPES = REAL + SCANS + ["maze7", "quadruped", "octopus", "noisy_sphere"]
ROUTES = ("auto", "fTetWild")                        # 'auto': conforming unless it cannot be
LARGE = ["bunny"] + SCANS      # the default route only: fTetWild takes minutes on these
SUMMARY = ["spot", "fandisk_52k", "bunny_30k", "octopus"]      # the rows that go to the README's summary
TARGETS = ("targets: map_domain with the surface given <= 1 s at 10k triangles, <= 5 s on a 52k "
           "scan; min volume ratio >= 1e-3; 0 inverted; conforming: 0 vertices outside, "
           "sphere-map error <= 1e-12")


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load_shape(name):
    import numpy as np
    if name == "maze7":
        from demo_scenes.domains import maze7
        return maze7(12)
    if name == "revolution":
        from demo_scenes.domains import domain
        return domain("revolution")
    if name in REAL:
        from core.io import read_mesh
        ext = ".ply" if name == "spot" else ".off"
        return read_mesh(os.path.join(MESHES, name + ext))
    if name == "noisy_sphere":
        from demo_scenes.domains import icosphere
        V, T = icosphere(4)
        return V * (1 + 0.6 * np.random.default_rng(0).random(len(V)))[:, None], T
    path = os.path.join(os.path.dirname(CREATURE_DIR), "real" if name in SCANS else "creatures",
                        name + ".npz")
    if not os.path.exists(path):
        subprocess.run([sys.executable, os.path.join(ROOT, "bench", "creatures.py")], cwd=ROOT,
                       capture_output=True, timeout=600)
    with np.load(path) as z:
        return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)


def case_map(shape, options=None, repeat=1):
    import numpy as np
    import core
    V, T = load_shape(shape)
    options = dict(options or {})
    t0 = time.perf_counter()
    surface = core.map_surface(V, T)
    t_surface = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            dm = core.map_domain(V, T, surface=surface, **options)
        except core.TimeBudgetExceeded as e:
            return {"shape": shape, "options": options, "error": str(e)}
        runs.append((time.perf_counter() - t0, dm))
    total, dm = runs[0]
    r = dm.report
    s = r["seconds"]
    h = r.get("hyperelastic", {})
    Q = dm.to_ball(surface.vertices)                       # every input vertex, not a sample
    inside = np.all(np.isfinite(Q), axis=1)
    err = np.linalg.norm(Q[inside] - surface.sphere[inside], axis=1) / surface.radius
    out = {"shape": shape, "options": options, "triangles": int(len(T)), "tets": r["tets"],
           "route": r["route"], "reason": r.get("conforming_reason", ""), "surface": t_surface,
           "tetrahedralize": s["tetrahedralize"], "repair": s.get("repair", s.get("hyperelastic", 0.0)),
           "start": s.get("start", s.get("truss", 0.0)), "map_domain": total, "total": t_surface + total,
           "inverted_start": r["inverted_start"], "inverted_final": r["inverted_final"],
           "min_vr": r["min_volume_ratio"], "min_vr_start": r["min_volume_ratio_start"],
           "valid": r["valid"], "outside": int((~inside).sum()), "vertices": int(len(Q)),
           "sphere_error": float(err.max()) if err.size else float("nan"),
           "attempts": r.get("conforming_attempts", 1),
           "newton_steps": h.get("newton_steps", 0),
           "polish_steps": h.get("polish_steps", h.get("polish_iterations", 0)),
           "rss_mb": _rss_mb()}
    if repeat > 1:
        a, b = runs[0][1], runs[1][1]
        out["identical"] = bool(a.tets.shape == b.tets.shape and np.array_equal(a.tets, b.tets)
                                and np.array_equal(a.ball, b.ball))
        out["tets_second_run"] = int(b.tets.shape[0])
        out["tetrahedralize_second_run"] = b.report["seconds"]["tetrahedralize"]
    return out


def case_ftw_repeat(shape, num_threads):
    """fTetWild alone, twice on the same input (its cache cleared): time and sameness."""
    import numpy as np
    import core
    from core import tetrahedra as tt
    V, T = load_shape(shape)
    S = core.map_surface(V, T)
    out = []
    for _ in range(2):
        tt._MEMO.clear()
        t0 = time.perf_counter()
        X, tets, _ = tt.tetrahedralize(S.vertices, S.triangles, edge_length=0.05, simplify=False,
                                       epsilon=3e-3, num_threads=num_threads)
        out.append((time.perf_counter() - t0, X, tets))
    (t1, X1, k1), (t2, X2, k2) = out
    same = bool(k1.shape == k2.shape and np.array_equal(k1, k2) and np.array_equal(X1, X2))
    return {"shape": shape, "num_threads": num_threads, "seconds": [t1, t2],
            "tets": [int(len(k1)), int(len(k2))], "identical": same}


def case_draws(shape, edges, n):
    """n fresh fTetWild draws (no tet cache) per tet_edge_length in edges, one surface map."""
    import warnings
    import core
    from core import tetrahedra
    V, T = load_shape(shape)
    surface = core.map_surface(V, T)
    out = []
    for e in edges:
        for _ in range(n):
            tetrahedra._MEMO.clear()
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")        # an invalid draw warns; it is counted here
                r = core.map_domain(V, T, surface=surface, tet_edge_length=e, route="fTetWild").report
            h = r.get("hyperelastic", {})
            out.append({"edge": e, "tets": r["tets"], "valid": bool(r["valid"]),
                        "inverted": r["inverted_final"], "min_vr": r["min_volume_ratio"],
                        "seconds": time.perf_counter() - t0,
                        "rescaled": h.get("rescaled_untangles", 0), "flips": h.get("edge_removals", 0)})
    return {"shape": shape, "draws": out}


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


def case_grid(n):
    """Twisted box (the truss provably inverts it): truss + repair without fTetWild."""
    from core.domain import map_interior
    X, tets, b, targets = _twisted_grid(n)
    t0 = time.perf_counter()
    X, tets, b, Y, r = map_interior(X, tets, b, targets, interior="auto")
    return {"shape": f"twisted grid n={n}", "tets": int(tets.shape[0]), "repair": r["seconds"]["hyperelastic"],
            "start": r["seconds"]["start"], "total": time.perf_counter() - t0,
            "inverted_start": r["inverted_start"], "inverted_final": r["inverted_final"],
            "min_vr": r["min_volume_ratio"], "rss_mb": _rss_mb()}


def case_path():
    import numpy as np
    import core
    V, T = load_shape("maze7")
    dm = core.map_domain(V, T)
    C = dm.tet_vertices[dm.tets[::5]].mean(axis=1)
    clr = dm.clearance(C)
    lo, hi = np.percentile(C[:, 0], [15, 85])
    a = np.flatnonzero(C[:, 0] <= lo); b = np.flatnonzero(C[:, 0] >= hi)
    t0 = time.perf_counter()
    p = dm.plan_path(C[a[np.argmax(clr[a])]], C[b[np.argmax(clr[b])]], samples=200)
    t_path = time.perf_counter() - t0
    fig = None
    try:
        from demo_scenes.figures import path_profile
        fig = path_profile(p, os.path.join(ROOT, "bench", "out", "domain_path.png"),
                           title=f"maze7 ({dm.report['tets']} tets): clearance and curvature along the path")
    except ImportError as e:
        fig = f"no plot ({e})"
    return {"tets": dm.report["tets"], "seconds": t_path, "length": p.length, "raw_length": p.raw_length,
            "bend": p.bend, "smooth": p.smooth, "fallback": p.smooth_fallback,
            "max_curv": p.max_curvature, "raw_max_curv": p.raw_max_curvature,
            "min_clr": float(p.clearance.min()), "raw_min_clr": float(p.raw_clearance.min()),
            "clearance": p.clearance.tolist(), "curvature": p.curvature.tolist(),
            "raw_curvature": p.raw_curvature.tolist(), "plot": fig}


def _run(args):
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--case", json.dumps(args)],
                         capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")})
    if out.returncode != 0:
        return {"shape": str(args), "error": " ".join(out.stderr.strip().splitlines()[-1:])}
    return json.loads(out.stdout.strip().splitlines()[-1])


COLUMNS = ["route", "tets", "surface s", "tets s", "repair s", "map_domain s", "inv start",
           "inv final", "min vol ratio", "vertices outside", "sphere-map error"]


def _table(rows, knobs=False):
    """Print the markdown table of `rows` and return (header, rows of cells)."""
    head = ["shape"] + (["options"] if knobs else []) + COLUMNS
    cells = []
    for r in rows:
        lead = [r["shape"]] + ([json.dumps(r.get("options", {})).replace('"', "")] if knobs else [])
        if "error" in r:
            cells.append(lead + [f"ERROR: {r['error']}"] + [""] * (len(COLUMNS) - 1))
            continue
        cells.append(lead + [r["route"], str(r["tets"]), f"{r.get('surface', float('nan')):.1f}",
                             f"{r.get('tetrahedralize', float('nan')):.1f}", f"{r['repair']:.1f}",
                             f"{r['map_domain']:.1f}", str(r["inverted_start"]),
                             str(r["inverted_final"]), f"{r['min_vr']:.3g}",
                             f"{r['outside']} of {r['vertices']}", f"{r['sphere_error']:.2g}"])
    print("\n".join(markdown_table(head, cells)))
    return head, cells


def _summary(rows):
    """The README's summary rows (SUMMARY's shapes) against the targets."""
    out = []
    for r in rows:
        if r["shape"] not in SUMMARY or "error" in r or r["options"].get("route") != "auto":
            continue
        ok = r["inverted_final"] == 0 and r["min_vr"] >= 1e-3
        out.append({"map": "ball", "input": r["shape"], "size": f"{r['tets']} tets",
                    "seconds": f"{r['total']:.1f}", "folds": f"{r['inverted_final']} inverted",
                    "coverage": "-", "distortion": f"min volume ratio {r['min_vr']:.3g}",
                    "targets": "PASS" if ok else "FAIL"})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--shape", action="append", choices=SHAPES + ["revolution"],
                    help="only the main table's row for this shape (repeatable)")
    ap.add_argument("--save", action="store_true", help="save a --quick or --shape run's tables too")
    a = ap.parse_args()
    if a.case:
        c = json.loads(a.case)
        kind = c.pop("kind")
        res = {"map": case_map, "grid": case_grid, "path": case_path,
               "ftw_repeat": case_ftw_repeat, "draws": case_draws}[kind](**c)
        print(json.dumps(res))
        return
    text = []               # the paragraphs under the main table

    def say(line):
        print(line)
        text.append(line.strip())

    print("Inside mapping benchmark, default options of map_domain "
          f"({os.cpu_count()} cores, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '1')})\n")
    rows = [_run({"kind": "map", "shape": s, "options": {"route": rt, "time_budget": 600.0}})
            for s in (a.shape or SHAPES) for rt in (("auto",) if s in LARGE else ROUTES)]
    head, cells = _table(rows, knobs=True)
    for r in rows:
        if "error" not in r:
            say(f"{r['shape']} ({r['route']}): {r['triangles']} triangles, start min volume ratio "
                f"{r['min_vr_start']:.3g}, valid {r['valid']}, peak RSS {r['rss_mb']:.0f} MB; "
                f"repair: {r['newton_steps']} untangling + {r['polish_steps']} polish Newton "
                f"steps; tet sizes tried {r['attempts']}" + (f"; {r['reason']}" if r['reason'] else ""))
    say(TARGETS + f"; the fTetWild route is not run on {', '.join(LARGE)} (minutes each)")
    knobs, more = _more(a) if not a.shape else (None, [])
    if not (a.shape or a.quick) or a.save:
        write("domain", cells, head, title="Inside map (`bench/domain.py`)", text=text,
              summary=_summary(rows))
        if knobs:
            write("domain_knobs", knobs[1], knobs[0], title="Inside map: fTetWild's options "
                  "(`bench/domain.py`)", text=["\n".join("    " + x for x in more)])


def _more(a):
    """The knobs table, reproducibility, fresh draws, the grid and the path: ((header, cells) of
    the knobs table or None, the lines printed)."""
    more, knobs = [], None

    def say(*parts):
        line = " ".join(str(x) for x in parts)
        print(line)
        more.append(line.strip("\n"))
    if not a.quick:
        say("\nfTetWild's knobs (maze7 and the paper's surface of revolution): tets, fTetWild "
              "time, and the repair they cause (defaults: stop_energy 10, num_opt_iter 80, no "
              "coarsen, no simplify, envelope 3e-3, edge 0.05)")
        knob_sets = [{}, {"stop_energy": 20.0}, {"stop_energy": 50.0}, {"num_opt_iter": 20},
                     {"num_opt_iter": 5}, {"coarsen": True}, {"simplify": True},
                     {"tet_envelope": 1e-3}, {"tet_edge_length": 0.08},
                     {"tet_edge_length": 0.035}]
        krows = [_run({"kind": "map", "shape": s, "options": dict(k, route="fTetWild")})
                 for s in ("maze7", "revolution") for k in knob_sets]
        knobs = _table(krows, knobs=True)
        say("\nReproducibility: fTetWild alone, twice on the same input, all cores "
              "(num_threads=0) vs one thread (the default)")
        for s in ("maze7", "revolution"):
            for nt in (0, 1):
                r = _run({"kind": "ftw_repeat", "shape": s, "num_threads": nt})
                if "error" in r:
                    say(f"  {s} num_threads={nt}: ERROR {r['error']}"); continue
                say(f"  {s:10s} num_threads={nt}: {r['seconds'][0]:.1f} s / {r['seconds'][1]:.1f} s, "
                      f"tets {r['tets'][0]} / {r['tets'][1]}, identical: {r['identical']}")
        say("  map_domain keeps fTetWild's tets by input and options (memory, tet_cache_dir), "
              "so a second map of the same input is identical by construction (tests check it)")
        d = _run({"kind": "draws", "shape": "maze7", "edges": [0.15, 0.16], "n": 6})
        say("\nFresh fTetWild draws of maze7 at coarse densities (no tet cache, one surface map):")
        if "error" in d:
            say("  ERROR", d["error"])
        else:
            ds = d["draws"]
            for e in sorted({x["edge"] for x in ds}):
                x = [y for y in ds if y["edge"] == e]
                say(f"  tet_edge_length {e}: {sum(y['valid'] for y in x)} of {len(x)} valid, "
                      f"{min(y['tets'] for y in x)}-{max(y['tets'] for y in x)} tets, "
                      f"{min(y['seconds'] for y in x):.1f}-{max(y['seconds'] for y in x):.1f} s, "
                      f"min volume ratio {min(y['min_vr'] for y in x):.2g}; last resorts used: "
                      f"{sum(y['rescaled'] > 0 for y in x)} rescaled untangles, "
                      f"{sum(y['flips'] > 0 for y in x)} edge removals")
        g = _run({"kind": "grid", "n": 26})
        say("\nRepair without fTetWild (twisted grid, the truss inverts its core):")
        if "error" in g:
            say("  ERROR", g["error"])
        else:
            say(f"  {g['shape']}: {g['tets']} tets, start {g['start']:.1f} s, repair {g['repair']:.1f} s, "
                  f"inverted {g['inverted_start']} -> {g['inverted_final']}, min volume ratio "
                  f"{g['min_vr']:.3g}, peak RSS {g['rss_mb']:.0f} MB")
    p = _run({"kind": "path"})
    if "error" in p:
        say("path: ERROR", p["error"])
        return knobs, more
    say(f"\nPath through maze7 ({p['tets']} tets), paper Fig. 4(d): planned in {p['seconds']:.2f} s, "
          f"inward bend {p['bend']}")
    say(f"  raw path (PL image of the ball segment): length {p['raw_length']:.4f}, max curvature "
          f"{p['raw_max_curv']:.3g}, min clearance {p['raw_min_clr']:.4f}")
    say(f"  smooth path (default): length {p['length']:.4f}, max curvature {p['max_curv']:.3g}, "
          f"min clearance {p['min_clr']:.4f}, blended back to raw on {100 * p['fallback']:.0f}% of it")
    print(f"{'sample':>6s} {'clearance':>10s} {'curv smooth':>12s} {'curv raw':>10s}")
    for i in range(0, len(p["clearance"]), 20):
        print(f"{i:6d} {p['clearance'][i]:10.5f} {p['curvature'][i]:12.3f} {p['raw_curvature'][i]:10.3f}")
    print("plot:", p["plot"])
    return knobs, more


if __name__ == "__main__":
    main()
