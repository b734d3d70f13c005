"""Surface benchmark: our sphere map against FLASH (lapy) and radial projection.

    .venv/bin/python bench/surface.py            # every row (a few minutes on 2 cores)
    .venv/bin/python bench/surface.py --quick    # only the small rows

Prints one markdown table and saves it with bench/results.py (bench/out/surface.json), from which
`make bench` writes docs/results.md and the README's summary.

Every mesh runs in a fresh subprocess (memory isolation, no warm caches shared between rows, and a
timeout). In that subprocess, on the same mesh:
  * ours:   core.map_surface(V, T) with its defaults (relax=True). The stage times are
            report['seconds']; the "paper" columns are report['paper_map'] (the map of the paper's
            pipeline before relaxation) and the "relaxed" columns are the top-level report.
  * FLASH:  lapy.conformal.spherical_conformal_map (Choi, Lam & Lui), timed including building
            the lapy.TriaMesh. Any exception is shown in the row as "error: <Type>".
  * radial: P = c + r (V - c)/|V - c| from the vertex centroid c (Blender's Cast / To Sphere).
  * floor:  one scipy `splu` factorisation + one solve of the mesh's own graph Laplacian (uniform
            weights, diagonal shifted by 1e-3 so it is non-singular), best of 3, in the same
            subprocess; the time rule is total <= 30 x floor + 1 s (FLASH costs about 2 floors).
Rows: ico-spheres, the paper's domains (coarse and ~100k-triangle fine versions), the shared real
meshes in tests/data/meshes/good, the creatures/coil/noisy sphere of bench/creatures.py and its real
meshes at 20k-60k triangles (read from bench/out/creatures/ and bench/out/real/; generated first if
missing, which needs bpy).
Peers are judged by our own core.quality.sphere_quality on the mesh that map_surface actually
mapped (SurfaceMap.vertices / .triangles: welded and consistently outward wound), so all three are
measured on identical triangles with identical metric code.
"""
import argparse
import datetime
import glob
import json
import logging
import os
import platform
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from bench.floor import laplacian_floor  # noqa: E402
from results import markdown_table, write  # noqa: E402

MESH_DIR = os.path.join(ROOT, "tests", "data", "meshes", "good")
CREATURE_DIR = os.path.join(ROOT, "bench", "out", "creatures")
REAL_DIR = os.path.join(ROOT, "bench", "out", "real")      # real meshes at 20k-60k triangles
STAGES = ["check", "dissection+shell", "sphere", "relax", "atlas+report", "total"]
QUICK_MAX = 15000          # --quick keeps rows with at most this many triangles
ROW_TIMEOUT = 900          # seconds per row subprocess
# a row whose first map takes less than REPEAT_BELOW seconds is timed as the median of REPEATS
# runs, ours and FLASH alike, each followed by its floor (best of 3; the row's floor is their
# median), so that both sides sample the same stretch of a noisy machine's time
REPEAT_BELOW, REPEATS = 3.0, 5
# the rows that go to the README's summary
SUMMARY = ["ico-sphere 100k", "spot.ply", "bunny.off", "thin_coil", "octopus_fine", "spider_fine"]

# targets
T_SECONDS_PER_100K = 10.0
T_FLASH_RATIO = 10.0
T_FLOOR_RATIO, T_FLOOR_PLUS = 30.0, 1.0   # total <= 30 x (LU + solve of the graph Laplacian) + 1 s
T_AREA_P95 = 1.5
# angles are reported, not a target: the map keeps area first, and long limbs and coils cost
# 30-50 degrees of angle (README, Limits)


def rows():
    """(label, kind, arg, approximate triangle count) for every benchmark row."""
    out = [("ico-sphere 1k", "ico", 1000, 1280), ("ico-sphere 10k", "ico", 10000, 10580),
           ("ico-sphere 100k", "ico", 100000, 100820)]
    from demo_scenes.domains import PAPER_DOMAINS
    approx = {("revolution", False): 3840, ("maze", False): 2328, ("star", False): 1280,
              ("revolution", True): 100352, ("maze", True): 83808, ("star", True): 81920}
    for fine in (False, True):
        for name in PAPER_DOMAINS:
            m = approx.get((name, fine), 100000 if fine else 1000)
            out.append((f"{name}{' (fine)' if fine else ''}", "domain", [name, fine], m))
    from core.io import read_mesh
    for p in sorted(glob.glob(os.path.join(MESH_DIR, "*.off")) + glob.glob(os.path.join(MESH_DIR, "*.ply"))):
        try:
            m = int(read_mesh(p)[1].shape[0])
        except Exception:
            m = 0
        out.append((os.path.basename(p), "file", os.path.relpath(p, ROOT), m))
    for p in _creatures():
        with np.load(p) as z:
            m = int(z["triangles"].shape[0])
        out.append((os.path.basename(p)[:-4], "npz", os.path.relpath(p, ROOT), m))
    return out


def _creatures():
    """bench/creatures.py's meshes (Skin-modifier creatures, a coil, a noisy sphere, and the real
    meshes at 20k-60k triangles: bunny decimated, fandisk split)."""
    gen = os.path.join(ROOT, "bench", "creatures.py")
    found = lambda: (sorted(glob.glob(os.path.join(CREATURE_DIR, "*.npz")))
                     + sorted(glob.glob(os.path.join(REAL_DIR, "*.npz"))))
    if not (glob.glob(os.path.join(CREATURE_DIR, "*.npz")) and glob.glob(os.path.join(REAL_DIR, "*.npz"))) \
            and os.path.exists(gen):
        print("[bench] generating bench/out/creatures and bench/out/real with bench/creatures.py ...",
              file=sys.stderr, flush=True)
        r = subprocess.run([sys.executable, gen], capture_output=True, text=True, cwd=ROOT, timeout=600)
        if r.returncode != 0:
            print(f"[bench] bench/creatures.py failed: {(r.stderr.strip().splitlines() or [''])[-1]}",
                  file=sys.stderr, flush=True)
    return found()


def load(kind, arg):
    if kind == "ico":
        from demo_scenes.domains import icosphere_with_faces
        return icosphere_with_faces(arg, exact=True)
    if kind == "domain":
        from demo_scenes.domains import domain
        return domain(arg[0], fine=bool(arg[1]))
    if kind == "npz":
        with np.load(os.path.join(ROOT, arg)) as z:
            return z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)
    from core.io import read_mesh
    return read_mesh(os.path.join(ROOT, arg))


def _err(e):
    return {"error": f"error: {type(e).__name__}", "message": str(e)[:200]}


def _peer_quality(V, T, P, center, radius):
    """sphere_quality, plus counting flips against the majority orientation.

    'flipped_as_is' is core.quality's count (chord triangle against outward). When most triangles
    face inward the map is a mirror image (still a bijection if every triangle agrees); then
    'flipped' is the count relative to the majority, i.e. quality of the re-wound triangles, and
    'mirrored' is set.
    """
    from core import quality
    with np.errstate(all="ignore"):
        o = quality.chord_orientation(P, T, center)
        mirrored = bool((o < 0).sum() > (o > 0).sum())
        q = quality.sphere_quality(V, T, P, center, radius)
        q["flipped_as_is"] = q["flipped"]
        q["coverage_as_is"] = q["coverage"]
        if mirrored:
            q2 = quality.sphere_quality(V, T[:, ::-1], P, center, radius)
            q.update({k: q2[k] for k in ("flipped", "degenerate", "coverage")})
    q["mirrored"] = mirrored
    q["finite"] = bool(np.isfinite(P).all())
    return q


class _LogCatcher(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.msgs = []

    def emit(self, record):
        self.msgs.append(record.getMessage()[:160])


def _flash_once(V, T):
    """(seconds, sphere positions) of one FLASH map, timed with building lapy.TriaMesh; or the
    exception it raised."""
    try:
        import lapy
        from lapy.conformal import spherical_conformal_map
        t0 = time.perf_counter()
        P = np.asarray(spherical_conformal_map(lapy.TriaMesh(np.asarray(V, float), np.asarray(T, np.int64))),
                       dtype=float)
        return time.perf_counter() - t0, P
    except Exception as e:
        return e


def run_row(kind, arg):
    import core
    V, T = load(kind, arg)
    V = np.asarray(V, dtype=float)
    T = np.asarray(T, dtype=np.int64)
    res = {"triangles": int(T.shape[0]), "vertices": int(V.shape[0])}
    flash = []          # FLASH runs interleaved with ours on the short rows: (seconds, P) or an error
    floors = []         # the floor after each of our runs (REPEAT_BELOW)
    try:
        runs = []       # (total, wall, SurfaceMap): more than one on the short rows (REPEAT_BELOW)
        while True:
            t0 = time.perf_counter()
            sm = core.map_surface(V, T)
            runs.append((float(sm.report["seconds"]["total"]), time.perf_counter() - t0, sm))
            floors.append(laplacian_floor(np.asarray(sm.triangles), len(sm.vertices), repeats=3))
            if runs[0][0] >= REPEAT_BELOW:
                break
            # alternate with FLASH: the machine's speed drifts by ~30% over tens of seconds here
            if not (flash and isinstance(flash[-1], Exception)):
                flash.append(_flash_once(sm.vertices, sm.triangles))
            if len(runs) >= REPEATS:
                break
        # the median run's stages and map (the quality is the same in every run unless the
        # relaxation stopped on its wall-clock budget)
        _, wall, sm = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
        res["runs"] = len(runs)
        rep = sm.report
        relax = rep.get("relax", {})
        res["ours"] = {"seconds": {k: float(rep["seconds"].get(k, 0.0)) for k in STAGES},
                       "wall": wall, "route": rep.get("path", "paper"),
                       "uv_flipped": int(rep.get("uv_flipped", -1)),
                       "relax": {"steps": int(relax.get("steps", 0)), "stopped": str(relax.get("stopped", "-"))},
                       "paper": {k: rep["paper_map"][k] for k in (
                           "flipped", "degenerate", "coverage", "angle_distortion_mean_deg",
                           "area_distortion_p95")},
                       "relaxed": {k: rep[k] for k in (
                           "flipped", "degenerate", "coverage", "angle_distortion_mean_deg",
                           "area_distortion_p95")}}
        Vc, Tc, radius = np.asarray(sm.vertices, float), np.asarray(sm.triangles, np.int64), sm.radius
    except Exception as e:  # shown in the row, never hidden
        res["ours"] = _err(e)
        from core.mesh import check_closed_genus0
        try:
            Vc, Tc, _ = check_closed_genus0(V, T)
        except Exception:
            Vc, Tc = V, T
        A = 0.5 * np.linalg.norm(np.cross(Vc[Tc[:, 1]] - Vc[Tc[:, 0]], Vc[Tc[:, 2]] - Vc[Tc[:, 0]]), axis=1)
        radius = float(np.sqrt(A.sum() / (4 * np.pi)))

    res["floor"] = (float(np.median(floors)) if floors   # each best of 3
                    else laplacian_floor(np.asarray(Tc), len(Vc), repeats=3))

    # FLASH (lapy)
    catcher = _LogCatcher()
    lg = logging.getLogger("lapy")
    lg.addHandler(catcher)
    lg.setLevel(logging.WARNING)
    try:
        if not flash:
            flash.append(_flash_once(Vc, Tc))
        if isinstance(flash[-1], Exception):
            raise flash[-1]
        P = flash[-1][1]
        res["flash"] = {"seconds": float(np.median([t for t, _ in flash])),
                        **_peer_quality(Vc, Tc, P, np.zeros(3), 1.0)}
    except Exception as e:
        res["flash"] = _err(e)
    res["flash"]["warnings"] = catcher.msgs
    lg.removeHandler(catcher)

    # radial projection from the centroid
    try:
        c = Vc.mean(axis=0)
        with np.errstate(all="ignore"):
            D = Vc - c
            P = c + radius * D / np.linalg.norm(D, axis=1, keepdims=True)
        res["radial"] = _peer_quality(Vc, Tc, P, c, radius)
    except Exception as e:
        res["radial"] = _err(e)
    return res


# ----------------------------------------------------------------------------- formatting

def _f(x, nd=2):
    if x is None:
        return "-"
    if isinstance(x, float) and not np.isfinite(x):
        return "nan"
    return f"{x:.{nd}f}"


def _metrics(q, mark=""):
    """flip/deg, coverage, angle mean, area p95 cells."""
    if q is None or "error" in q:
        e = "-" if q is None else q["error"]
        return [e, "", "", ""]
    if q.get("flipped") is None:     # no such map (e.g. the paper's chart did not dissect)
        return ["-", "-", "-", "-"]
    fd = f"{q['flipped']}{mark}/{q['degenerate']}"
    return [fd, _f(q["coverage"], 3), _f(q["angle_distortion_mean_deg"], 1), _f(q["area_distortion_p95"], 2)]


def verdict(res):
    """(cell, list of failed targets) of our returned map against the targets."""
    o = res.get("ours", {})
    if "error" in o:
        return "FAIL (" + o["error"] + ")", ["error"]
    fails = []
    r = o["relaxed"]
    if r["flipped"] or r["degenerate"] or abs(r["coverage"] - 1) > 1e-6:
        fails.append("folds")
    total = o["seconds"]["total"]
    budget = T_SECONDS_PER_100K * max(1.0, res["triangles"] / 1e5)
    if total > budget:
        fails.append(f"time>{budget:.0f}s")
    if res.get("floor") and total > T_FLOOR_RATIO * res["floor"] + T_FLOOR_PLUS:
        fails.append(f">{T_FLOOR_RATIO:.0f}xfloor+1s")
    fl = res.get("flash", {})
    if "error" not in fl and fl.get("seconds"):
        if total > T_FLASH_RATIO * fl["seconds"]:
            fails.append(">10xFLASH")
    if o.get("uv_flipped", 0):
        fails.append("UV folds")
    if r["area_distortion_p95"] > T_AREA_P95:
        fails.append("area p95")
    return ("PASS" if not fails else "FAIL: " + ", ".join(fails)), fails


HEAD = (["mesh", "tris"] + [f"t {s} (s)" for s in STAGES]
        + ["floor (s)", "total / floor", "route", "relax steps (stop)", "UV flipped", "paper flip/deg", "paper cov", "paper ang°", "paper area p95",
           "relaxed flip/deg", "relaxed cov", "relaxed ang°", "relaxed area p95",
           "FLASH t (s)", "FLASH flip/deg", "FLASH cov", "FLASH ang°", "FLASH area p95",
           "radial flip/deg", "radial cov", "radial ang°", "radial area p95",
           "ours / FLASH time", "targets"])


def table(results):
    """(rows of cells in HEAD's order, notes) of the results."""
    lines = []
    notes = []
    for label, res in results:
        if "crash" in res:
            cells = [label, str(res.get("triangles", "?")), res["crash"]] + [""] * (len(HEAD) - 3)
            lines.append(cells)
            notes.append(f"{label}: row subprocess failed: {res.get('message', '')}")
            continue
        o, fl, ra = res["ours"], res["flash"], res["radial"]
        cells = [label, str(res["triangles"])]
        fl_s = _f(res.get("floor"), 3)
        if "error" in o:
            cells += [o["error"]] + [""] * (len(STAGES) - 1) + [fl_s, "-", "-", "-", "-"] + _metrics(o) + _metrics(o)
            notes.append(f"{label}: ours raised {o['error'][7:]}: {o['message']}")
        else:
            cells += [_f(o["seconds"][s], 2) for s in STAGES]
            ratio = o["seconds"]["total"] / res["floor"] if res.get("floor") else None
            cells += [fl_s, "-" if ratio is None else f"{ratio:.0f}×", o.get("route", "-"),
                      f"{o['relax']['steps']} ({o['relax']['stopped']})" if "relax" in o else "-",
                      str(o.get("uv_flipped", "-"))]
            cells += _metrics(o["paper"]) + _metrics(o["relaxed"])
        if "error" in fl:
            cells += [fl["error"], "-", "-", "-", "-"]
            notes.append(f"{label}: FLASH raised {fl['error'][7:]}: {fl['message']}")
        else:
            cells += [_f(fl["seconds"], 2)] + _metrics(fl, "†" if fl["mirrored"] else "")
            if fl["mirrored"]:
                notes.append(f"{label}: FLASH map is mirrored (inward); {fl['flipped_as_is']} of "
                             f"{res['triangles']} triangles flipped as-is, coverage as-is "
                             f"{fl['coverage_as_is']:.3f}")
        for w in fl.get("warnings", []):
            notes.append(f"{label}: lapy warned: {w}")
        cells += _metrics(ra, "†" if ra.get("mirrored") else "")
        if "error" not in o and "error" not in fl and fl["seconds"] > 0:
            cells.append(f"{o['seconds']['total'] / fl['seconds']:.1f}×")
        else:
            cells.append("-")
        cells.append(verdict(res)[0])
        lines.append(cells)
    return lines, notes


def summary(results):
    """The README's summary rows: SUMMARY's meshes, in its order."""
    out = []
    for label, res in sorted(results, key=lambda lr: SUMMARY.index(lr[0]) if lr[0] in SUMMARY else 0):
        o = res.get("ours", {})
        if label not in SUMMARY or "relaxed" not in o:
            continue
        r = o["relaxed"]
        out.append({"map": "sphere", "input": label, "size": f"{res['triangles']} triangles",
                    "seconds": _f(o["seconds"]["total"]), "folds": r["flipped"],
                    "coverage": _f(r["coverage"], 3),
                    "distortion": f"area p95 {_f(r['area_distortion_p95'])}, "
                                  f"angle {_f(r['angle_distortion_mean_deg'], 1)}°",
                    "targets": verdict(res)[0]})
    return out


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def footnote(quick):
    import lapy
    import scipy
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    return [
        "",
        f"Machine: {cpu_name()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}; "
        f"Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"lapy {lapy.__version__}; {now}{' (--quick)' if quick else ''}. Other processes share "
        "the machine, so timings are noisy. Each row ran in a fresh subprocess; a row whose first map "
        f"took under {REPEAT_BELOW:g} s shows the median of {REPEATS} runs, ours and FLASH alike, "
        "alternating in the same process (all but our first run warm), and the median of the floors "
        "timed (best of 3) after each of our runs.",
        "",
        "Columns: stage times are `report['seconds']` of `core.map_surface(V, T)` (defaults, "
        "relax=True); *paper* = `report['paper_map']` (the paper's pipeline before relaxation), "
        "*relaxed* = the same call's top-level report (the returned map). flip/deg = flipped / degenerate triangles, "
        "cov = coverage (summed signed solid angle / 4π), ang° = mean |Δangle| in degrees, "
        "area p95 = 95th percentile of |log area ratio|. FLASH = `lapy.conformal."
        "spherical_conformal_map` (Choi, Lam & Lui), time includes building `lapy.TriaMesh`; "
        "radial = projection from the vertex centroid (Blender Cast / To Sphere). Peers are scored "
        "by our `core.quality.sphere_quality` on the exact triangles our map used (welded, "
        "outward wound). † = the map is mirrored (most triangles face inward): flips, degenerate "
        "and coverage are then counted relative to the majority orientation (as-is counts in the "
        "notes). A peer error is shown as `error: <Type>` in its row.",
        "",
        f"Targets (judged for ours, column *targets*): 0 flipped and 0 degenerate triangles "
        f"(the returned map) on every genus-0 input; 100k triangles in <= "
        f"{T_SECONDS_PER_100K:.0f} s end to end (budget scaled by triangles/100k above 100k); "
        f"time <= {T_FLOOR_RATIO:.0f}× floor + {T_FLOOR_PLUS:.0f} s (floor = one scipy splu + solve of "
        f"the mesh's graph Laplacian, column *floor*); "
        f"time <= {T_FLASH_RATIO:.0f}× FLASH (aim 3×); relaxed area p95 <= {T_AREA_P95} "
        "(angles are reported, not judged). Only the returned map is judged: *paper* shows the "
        "paper's chart (it may fold; then *route* says what made the map: paper+repair = the "
        "chart with its few folds repaired locally (vertices moved into their 1-ring kernels, or an "
        "inverted patch untangled by a Floater map in its gnomonic chart), paper+untwist = a tube's "
        "chart whose twisted rings fold, untwisted (atlas.untwist_theta) and relaxed, hierarchical "
        "= the fold-free start of core.embedding). *relax steps (stop)*: steps of the relaxation on the sphere and why it "
        "stopped (converged: energy decrease per step below its tolerance; soft budget: past the step "
        "budget counted from the mesh, the first step within the area target; time budget: only "
        "with the caller's relax_time).",
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only rows with <= {QUICK_MAX} triangles")
    ap.add_argument("--row", help=argparse.SUPPRESS)       # worker mode: JSON [kind, arg]
    ap.add_argument("--only", help="only rows whose label contains this text")
    ap.add_argument("--save", action="store_true", help="save a --quick or --only run's table too")
    args = ap.parse_args()
    if args.row:
        kind, arg = json.loads(args.row)
        print("@@RESULT@@" + json.dumps(run_row(kind, arg)))
        return 0

    selected = [r for r in rows() if (not args.quick or r[3] <= QUICK_MAX)
                and (not args.only or args.only in r[0])]
    results = []
    for label, kind, arg, m in selected:
        print(f"[bench] {label} (~{m} triangles) ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            cp = subprocess.run([sys.executable, os.path.abspath(__file__), "--row", json.dumps([kind, arg])],
                                capture_output=True, text=True, timeout=ROW_TIMEOUT, cwd=ROOT)
            line = [ln for ln in cp.stdout.splitlines() if ln.startswith("@@RESULT@@")]
            if line:
                res = json.loads(line[-1][len("@@RESULT@@"):])
            else:
                res = {"crash": f"error: exit {cp.returncode}", "triangles": m,
                       "message": (cp.stderr.strip().splitlines() or [""])[-1][:200]}
        except subprocess.TimeoutExpired:
            res = {"crash": f"error: timeout {ROW_TIMEOUT}s", "triangles": m, "message": "timed out"}
        print(f"[bench]   done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        results.append((label, res))

    cells, notes = table(results)
    n_fail = sum(1 for _, r in results if "crash" in r or verdict(r)[1])
    text = [p for p in footnote(args.quick) if p]
    text += ["Notes:\n\n" + "\n".join(f"- {n}" for n in notes)] if notes else []
    text += [f"Ours meets every target on {len(results) - n_fail} of {len(results)} rows."]
    print("\n".join(markdown_table(HEAD, cells) + [""] + text))
    if (args.quick or args.only) and not args.save:
        return 0        # a partial run does not replace the saved table
    write("surface", cells, HEAD, title="Surface map (`bench/surface.py`)", text=text,
          summary=summary(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
