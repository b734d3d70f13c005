"""The hierarchical route's UV atlas (core.atlas.sphere_atlas, docs/method.md step 8) on
the creature rows: its time and quality on each creature's own fold-free sphere map.

    .venv/bin/python bench/atlas.py [--skip-fine]

Needs bench/out/creatures/*.npz (bench/creatures.py) and also takes tests/data/creatures. Each
mesh is mapped once with core.map_surface; the atlas is then timed alone (best of 3) on that
sphere map. Columns: UV flips; the widest UV triangle (u-extent, a fraction of the atlas); how
much wider a UV triangle is than the wrapped longitude span of its own corners (what the seam and
the Floater repair add to lat-long); triangles wider than a quarter of the atlas; the share of
triangles the repair left within 1e-3 of lat-long; the largest longitude step between consecutive
seam vertices. The table is saved with bench/results.py (bench/out/atlas.json).
"""
import glob
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import core  # noqa: E402
from core import atlas, dissection  # noqa: E402
from results import write  # noqa: E402

COLUMNS = ["creature", "triangles", "route", "atlas s", "UV flips", "widest", "lat-long widest",
           "excess", "> 1/4", "lat-long share", "seam step rad"]


def quality(P, T, south, north, frame, edges):
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        path, phi, theta, uv, info = atlas.sphere_atlas(P, T, south, north, frame, edges, dissection.path_sides)
        best = min(best, time.perf_counter() - t0)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    _, th0 = atlas.pole_lat_long(P, south, north, frame)
    t = th0[T]
    span = atlas._wrap(t - t[:, [0]])
    span[np.isin(T, [south, north])] = 0.0
    lat_long = np.ptp(span, axis=1) / (2 * np.pi)
    width = np.ptp(uv[:, :, 0], axis=1)
    step = np.abs(atlas._wrap(np.diff(th0[path[1:-1]]))).max() if path.size > 3 else 0.0
    return dict(seconds=best, flips=int((area <= 0).sum()), width=float(width.max()),
                excess=float((width - lat_long).max()), lat_long_width=float(lat_long.max()),
                wide=int((width > 0.25).sum()), share=info["lat_long_share"], step=float(step),
                seam=info["seam_edges"])


def main():
    files = sorted(glob.glob(os.path.join(ROOT, "tests", "data", "creatures", "*.npz")))
    files += sorted(glob.glob(os.path.join(ROOT, "bench", "out", "creatures", "*.npz")), key=os.path.getsize)
    if "--skip-fine" in sys.argv:
        files = [f for f in files if "_fine" not in f]
    if not files:
        sys.exit("no creatures: run bench/creatures.py (and bench/creatures.py --tests)")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|---|--:|:--|--:|--:|--:|--:|--:|--:|--:|--:|")
    cells = []
    for f in files:
        with np.load(f) as z:
            V, T = np.asarray(z["vertices"], float), np.asarray(z["triangles"], np.int64)
        name = os.path.basename(f)[:-4]
        m = core.map_surface(V, T)
        route = m.report["path"]
        if route != "hierarchical":     # the paper route's atlas is the paper's chart, not this one
            cells.append([name, len(T), route, "-", m.report["uv_flipped"]] + ["-"] * 6)
            print("| " + " | ".join(map(str, cells[-1])) + " |", flush=True)
            continue
        P = (m.sphere - m.center) / m.radius
        Tm = np.asarray(m.triangles, np.int64)
        q = quality(P, Tm, m.south, m.north, m.frame, dissection.adjacency(len(P), Tm, P)[1])
        cells.append([name, len(Tm), route, f"{q['seconds']:.3f}", q["flips"], f"{q['width']:.3f}",
                      f"{q['lat_long_width']:.3f}", f"{q['excess']:+.3f}", q["wide"],
                      f"{q['share']:.3f}", f"{q['step']:.2f}"])
        print("| " + " | ".join(map(str, cells[-1])) + " |", flush=True)
    if "--skip-fine" not in sys.argv or "--save" in sys.argv:
        write("atlas", cells, COLUMNS, title="UV atlas of the hierarchical route (`bench/atlas.py`)",
              text=[__doc__.split("\n\n")[2].replace("\n", " ")])


if __name__ == "__main__":
    main()
