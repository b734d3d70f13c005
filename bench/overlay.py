"""Overlay benchmark: size, time and peak memory of core.overlay at ~10k+10k and ~50k+50k
triangles, next to the sampling morph core.morph.morph_targets on the same pair.

    .venv/bin/python bench/overlay.py            # both rows
    .venv/bin/python bench/overlay.py --quick    # only the 10k row

Pairs: the paper's revolution (bottle) and maze domains (demo_scenes/domains.py) at two
resolutions.  The sphere maps are built first (core.map_surface, not timed here: bench/surface.py
times them) and pickled; the overlay then runs in a fresh subprocess that only loads the maps, so
its peak RSS is the overlay's (the maps alone are the 'base' column).  Prints one markdown table
and saves it with bench/results.py (bench/out/overlay.json) for docs/results.md.
"""
import argparse
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from results import markdown_table, write  # noqa: E402

COLUMNS = ["pair", "A tris", "B tris", "overlay verts", "overlay tris", "crossings", "overlay s",
           "peak RSS MB (base)", "morph_targets s"]
SUMMARY = "50k+50k"         # the row that goes to the README's summary
TARGET_S, TARGET_MB = 10.0, 2048.0
ROWS = [  # (label, A builder, B builder)
    ("10k+10k", ("revolution", (96, 52)), ("maze", (24,))),
    ("50k+50k", ("revolution", (160, 160)), ("maze", (60,))),
]


def _rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def _child(path):
    import numpy as np
    import core
    from core.overlay import overlay
    with open(path, "rb") as f:
        A, B = pickle.load(f)
    base = _rss_mb()
    t = time.perf_counter()
    ov = overlay(A, B)
    dt = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    core.morph_targets(A, B)
    dt_morph = time.perf_counter() - t
    r = ov.report
    print(repr({"t": dt, "peak": peak, "base": base, "morph": dt_morph, "vertices": r["vertices"],
                "triangles": r["triangles"], "crossings": r["crossings"],
                "tries": len(r["perturbation"]), "stages": r["seconds"],
                "ok": bool(r["check"]["ok"]), "nA": len(A.triangles), "nB": len(B.triangles),
                "check_tri": int(len(np.asarray(ov.triangles)))}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child")
    ap.add_argument("--save", action="store_true", help="save a --quick run's table too")
    a = ap.parse_args()
    if a.child:
        _child(a.child)
        return
    import core
    from demo_scenes import domains as D
    rows = ROWS[:1] if a.quick else ROWS
    cells, summary = [], []
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    for label, (na, aa), (nb, ab) in rows:
        t = time.perf_counter()
        A = core.map_surface(*getattr(D, na)(*aa))
        B = core.map_surface(*getattr(D, nb)(*ab))
        tmap = time.perf_counter() - t
        with tempfile.NamedTemporaryFile(suffix=".pkl", delete=False) as f:
            pickle.dump((A, B), f)
        try:
            p = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", f.name],
                               capture_output=True, text=True, env=env, timeout=1200)
        finally:
            os.remove(f.name)
        if p.returncode:
            cells.append([label, "", "", "error: " + p.stderr.strip().splitlines()[-1]] + [""] * 5)
            continue
        r = eval(p.stdout.strip().splitlines()[-1])
        st = ", ".join(f"{k} {v:.2f}" for k, v in r["stages"].items())
        print(f"{label}: {na}{aa} x {nb}{ab}: maps {tmap:.1f} s; overlay stages: {st}; "
              f"tiny rotations tried {r['tries']}; checks ok {r['ok']}", file=sys.stderr)
        cells.append([f"{label} ({na} x {nb})", r["nA"], r["nB"], r["vertices"], r["triangles"],
                      r["crossings"], f"{r['t']:.2f}", f"{r['peak']:.0f} ({r['base']:.0f})",
                      f"{r['morph']:.2f}"])
        if label == SUMMARY:
            ok = r["ok"] and r["t"] <= TARGET_S and r["peak"] <= TARGET_MB
            summary.append({"map": "overlay", "input": f"{na} x {nb}",
                            "size": f"{r['triangles']} triangles", "seconds": f"{r['t']:.2f}",
                            "folds": 0 if r["ok"] else "checks failed", "coverage": "-",
                            "distortion": "-", "targets": "PASS" if ok else "FAIL"})
    print("\n".join(markdown_table(COLUMNS, [[str(x) for x in c] for c in cells])))
    if not a.quick or a.save:
        write("overlay", cells, COLUMNS, title="Exact morph: overlay of two sphere maps "
              "(`bench/overlay.py`)", summary=summary,
              text=["The sphere maps are built first and not timed here; peak RSS of the overlay's "
                    "own process (the two maps alone in brackets). Target: 50k + 50k triangles in "
                    f"<= {TARGET_S:g} s and <= {TARGET_MB / 1024:g} GB."])


if __name__ == "__main__":
    main()
