"""Large sculpts: map_surface on a real mesh flat-subdivided (midpoint 1-to-4 splits).

    .venv/bin/python bench/sculpt.py                 # bunny_30k split 2 and 3 times (483k, 1.93M)
    .venv/bin/python bench/sculpt.py --splits 2      # only the 483k row
    .venv/bin/python bench/sculpt.py --profile 2     # cProfile of the 483k map (top 25 by CPU)

Each row runs in a fresh subprocess: CPU seconds (time.process_time) and wall seconds of the
map, its peak memory (ru_maxrss of that subprocess, which also holds the input), the route, the
relaxation's steps and stop, flips and area p95, and how far progress was reported. The
targets: 442k triangles <= 20 s and <= 1.5 GB, 1.77M <= 60 s and <= 4 GB, 0 flips.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

SOURCE = os.path.join(ROOT, "bench", "out", "real", "bunny_30k.npz")
TARGETS = {2: (20.0, 1.5), 3: (60.0, 4.0)}      # splits: (seconds, GB) at 442k and 1.77M


def subdivide(V, T):
    """Midpoint 1-to-4 split of every triangle (flat: the new vertices on the old edges)."""
    from core.linalg import unique_edges
    e = unique_edges(T)
    n = len(V)
    # the edge id of each triangle side, by a sorted key search
    key = e[:, 0] * n + e[:, 1]
    side = lambda a, b: n + np.searchsorted(key, np.minimum(a, b) * n + np.maximum(a, b))
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    ab, bc, ca = side(a, b), side(b, c), side(c, a)
    T4 = np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.vstack([V, 0.5 * (V[e[:, 0]] + V[e[:, 1]])]), T4


def load(splits):
    with np.load(SOURCE) as z:
        V, T = z["vertices"].astype(np.float64), z["triangles"].astype(np.int64)
    for _ in range(splits):
        V, T = subdivide(V, T)
    return V, T


def run_row(splits, profile=False):
    import resource
    import time
    import core
    V, T = load(splits)
    seen, rss = [], {}

    def prog(stage, f):
        seen.append((stage, f))
        rss[stage] = max(rss.get(stage, 0.0), _rss_gb())
    if profile:
        import cProfile
        import pstats
        pr = cProfile.Profile(time.process_time)
        pr.enable()
    c0, w0 = time.process_time(), time.perf_counter()
    m = core.map_surface(V, T, progress=prog)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    if profile:
        pr.disable()
        pstats.Stats(pr, stream=sys.stderr).sort_stats("cumulative").print_stats(45)
    r = m.report
    return dict(splits=splits, triangles=int(len(T)), cpu=cpu, wall=wall,
                peak_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
                route=r["path"], steps=r["relax"]["steps"], stopped=r["relax"]["stopped"],
                soft_budget=r["relax"].get("soft_budget"), area_term_from=r["relax"].get("area_term_from"),
                flipped=r["flipped"], area_p95=r["area_distortion_p95"],
                angle=r["angle_distortion_mean_deg"], seconds=r["seconds"],
                progress_last=seen[-1] if seen else None, progress_calls=len(seen), rss_by_stage=rss)


def _rss_gb():
    """The resident set size now, in GB (Linux /proc)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 2 ** 20
    except OSError:
        pass
    return float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--splits", type=int, nargs="*", default=[2, 3])
    ap.add_argument("--profile", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--row", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--save", action="store_true", help="save the table of a partial run")
    a = ap.parse_args()
    if a.row is not None or a.profile is not None:
        print("@@" + json.dumps(run_row(a.row if a.row is not None else a.profile, a.profile is not None)))
        return
    columns = ["mesh", "triangles", "CPU s", "wall s", "peak GB", "route", "relax steps (stop)",
               "flipped", "area p95", "targets"]
    rows = []
    print("| " + " | ".join(columns) + " |\n|" + "---|" * len(columns), flush=True)
    for k in a.splits:
        if not os.path.exists(SOURCE):
            subprocess.run([sys.executable, os.path.join(ROOT, "bench", "creatures.py")], cwd=ROOT,
                           capture_output=True, timeout=600)
        cp = subprocess.run([sys.executable, __file__, "--row", str(k)], capture_output=True, text=True)
        line = [x for x in cp.stdout.splitlines() if x.startswith("@@")]
        label = f"bunny_30k split {k}x"
        if not line:
            row = dict(zip(columns, [label, "-", "-", "-", "-", "-", "-", "-", "-",
                                     "FAIL: " + ((cp.stderr.strip().splitlines() or [""])[-1][:100])]))
        else:
            r = json.loads(line[0][2:])
            t_s, t_gb = TARGETS.get(k, (None, None))
            fails = [] if r["flipped"] == 0 else ["flips"]
            if t_s is not None and r["cpu"] > t_s:
                fails.append(f"CPU > {t_s:.0f} s")
            if t_gb is not None and r["peak_gb"] > t_gb:
                fails.append(f"peak > {t_gb:.1f} GB")
            row = dict(zip(columns, [label, r["triangles"], round(r["cpu"], 1), round(r["wall"], 1),
                                     round(r["peak_gb"], 2), r["route"], f"{r['steps']} ({r['stopped']})",
                                     r["flipped"], round(r["area_p95"], 2),
                                     "PASS" if not fails else "FAIL: " + ", ".join(fails)]))
        rows.append(row)
        print("| " + " | ".join(str(row[c]) for c in columns) + " |", flush=True)
    if a.save or a.splits == [2, 3]:
        sys.path.insert(0, os.path.join(ROOT, "bench"))
        from results import write
        write("sculpt", rows, columns, title="Large sculpts (map_surface, bunny_30k flat-subdivided)",
              text=["CPU seconds (process time) and peak memory (ru_maxrss) of one map_surface call "
                    "in a fresh subprocess. Targets: 442k triangles <= 20 s and <= 1.5 GB, 1.77M <= 60 s "
                    "and <= 4 GB, 0 flips (the rows are 9% larger: 483k and 1.93M)."])

if __name__ == "__main__":
    main()
