"""Bench of the sphere start (issue 8): map_surface on meshes nobody here designed, per stage.

    .venv/bin/python bench/start.py            # creatures (bench/creatures.py), coil, noisy sphere,
                                               # the shared real meshes
    .venv/bin/python bench/start.py --quick    # rows up to 15k triangles
    .venv/bin/python bench/start.py --start-only [--only octopus_fine oblong]
                                               # core.embedding.embed alone, see start_only()

Each row runs in its own subprocess with a timeout (run it on a quiet machine: the times are
wall-clock). Columns: which path made the map
(report['path']: 'paper' = the paper's chart, 'paper+repair' = it with its few folds
repaired locally, 'hierarchical' = core.embedding), how many chart
triangles were folded or crushed, the stage times report['seconds'], the result's flips and
p95 |log area ratio|, and the issue's time rule: the "floor" is one sparse LU factorisation plus
one solve of the mesh's own graph Laplacian (SuperLU, COLAMD), and the rule is
total <= 30 floor + 1 s. Prints one markdown table and writes bench/out/start.md.
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import numpy as np  # noqa: E402

from bench.surface import laplacian_floor  # noqa: E402  (one definition of issue 8's cost unit)

OUT = os.path.join(ROOT, "bench", "out")
TIMEOUT = 600


def rows(quick):
    from bench import creatures
    out = []
    cdir = os.path.join(OUT, "creatures")
    names = [f for f, _, _ in creatures.BENCH_MESHES] + ["coil", "noisy_sphere"]
    if not all(os.path.exists(os.path.join(cdir, f + ".npz")) for f in names):
        subprocess.run([sys.executable, os.path.join(ROOT, "bench", "creatures.py")], check=True,
                       stdout=subprocess.DEVNULL)
    out += [os.path.join(cdir, f + ".npz") for f in names]
    out += sorted(glob.glob(os.path.join(ROOT, "tests", "data", "creatures", "*.npz")))
    good = os.path.join(ROOT, "tests", "data", "meshes", "good")
    out += sorted(glob.glob(os.path.join(good, "*.off")) + glob.glob(os.path.join(good, "*.ply")))
    return out


def load(path):
    if path.endswith(".npz"):
        from bench.creatures import load as ld
        return ld(path)
    from core.io import read_mesh
    return read_mesh(path)


def run_one(path):
    import core
    V, T = load(path)
    t = time.perf_counter()
    m = core.map_surface(V, T)
    wall = time.perf_counter() - t
    r = m.report
    floor = laplacian_floor(m.vertices, m.triangles)
    return {"mesh": os.path.basename(path), "triangles": int(len(m.triangles)), "path": r["path"],
            "chart_folded": r["paper_map"].get("folded_or_crushed"),
            "dissected": r["paper_map"].get("dissected"), "seconds": r["seconds"], "wall": wall,
            "flipped": r["flipped"], "degenerate": r["degenerate"], "coverage": r["coverage"],
            "p95": r["area_distortion_p95"], "angle": r["angle_distortion_mean_deg"],
            "relax_iterations": r["relax_iterations"], "levels": r.get("embedding_levels", 0),
            "uv_flipped": r["uv_flipped"],
            "floor": floor}


def start_only(path, repeats):
    """The fold-free start alone, on the mesh map_surface would map (checked, normalised as it
    does): embed's wall and CPU seconds (best of `repeats`), its relaxation energy at hand-off
    (membrane._sphere_terms with the mesh's rest shapes scaled to the unit sphere, as the
    relaxation sees it), then the relaxation from it as map_surface runs it (newton_sphere with
    its defaults): steps, seconds, why it stopped, energy and p95 |log area ratio|."""
    from core import embedding, membrane, quality
    from core.mesh import check_closed_genus0
    V, T = load(path)
    V, T, _ = check_closed_genus0(V, T)
    V = (V - V.mean(axis=0)) / float(np.linalg.norm(np.ptp(V, axis=0)))
    wall = cpu = np.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        P, info = embedding.embed(T, len(V), V)
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    B, Ar, _ = membrane.rest_shapes(V, T, np.sqrt(4 * np.pi / area.sum()))
    e0 = membrane._sphere_terms(P, T, B, Ar, 1.0, 0.1, grad=False)[0]
    t = time.perf_counter()
    Q, ri, _ = membrane.newton_sphere(P, T, B, Ar, (1.0, 0.1))
    relax = time.perf_counter() - t
    q = quality.sphere_quality(V, T, Q, np.zeros(3), 1.0, quality.rest_measures(V, T))
    return {"mesh": os.path.basename(path), "triangles": int(len(T)), "start": wall, "start_cpu": cpu,
            "levels": info["levels"], "relaxed_levels": info["relaxed_levels"], "folded": info["folded"],
            "energy": e0, "relax": relax, "relax_steps": ri["steps"], "stopped": ri["stopped"],
            "energy_relaxed": ri["energy"], "p95": q["area_distortion_p95"],
            "floor": laplacian_floor(V, T)}


def main_start_only(a, env):
    hdr = ("| mesh | F | start s | start CPU s | levels | relaxed levels (triangles) | folded | "
           "energy at hand-off | relax s | relax steps | stopped | energy relaxed | p95 area | floor s |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    print(lines[0]); print(lines[1])
    for p in rows(False):
        if a.only and not any(k in os.path.basename(p) for k in a.only):
            continue
        out = subprocess.run([sys.executable, __file__, "--one-start", p], capture_output=True, text=True,
                             timeout=TIMEOUT, env=env, cwd=ROOT)
        try:
            r = json.loads(out.stdout.strip().splitlines()[-1])
            line = (f"| {r['mesh']} | {r['triangles']} | {r['start']:.3f} | {r['start_cpu']:.3f} | {r['levels']} | "
                    f"{r['relaxed_levels']} | {r['folded']} | {r['energy']:.2f} | {r['relax']:.2f} | "
                    f"{r['relax_steps']} | {r['stopped']} | {r['energy_relaxed']:.2f} | {r['p95']:.3f} | "
                    f"{r['floor']:.3f} |")
        except Exception:
            line = f"| {os.path.basename(p)} | | error: {out.stderr.strip()[-160:]} |" + " |" * (hdr.count("|") - 4)
        lines.append(line)
        print(line, flush=True)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "start_only.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", help="rows whose file name contains one of these")
    ap.add_argument("--start-only", action="store_true", help="time core.embedding.embed alone")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--one-start", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one_start:
        print(json.dumps(start_only(a.one_start, a.repeats)))
        return
    if a.one:
        try:
            print(json.dumps(run_one(a.one)))
        except Exception as e:  # shown in the row
            print(json.dumps({"mesh": os.path.basename(a.one), "error": f"{type(e).__name__}: {e}"[:200]}))
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if a.start_only:
        return main_start_only(a, env)
    hdr = ("| mesh | F | path | chart folded/crushed | check | dissection+shell | sphere | relax | total "
           "| floor (LU+solve) | total / (30 floor + 1 s) | flips | degenerate | coverage | p95 area | "
           "mean angle | relax it | levels | uv flipped |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    print(lines[0]); print(lines[1])
    for p in rows(a.quick):
        if a.only and not any(k in os.path.basename(p) for k in a.only):
            continue
        if a.quick:
            try:
                if len(load(p)[1]) > 15000:
                    continue
            except Exception:
                pass
        try:
            out = subprocess.run([sys.executable, __file__, "--one", p], capture_output=True, text=True,
                                 timeout=TIMEOUT, env=env, cwd=ROOT)
            r = json.loads(out.stdout.strip().splitlines()[-1])
        except subprocess.TimeoutExpired:
            r = {"mesh": os.path.basename(p), "error": f"not finished in {TIMEOUT} s"}
        except Exception as e:
            r = {"mesh": os.path.basename(p), "error": f"{type(e).__name__}: {out.stderr[-200:]}"}
        if "error" in r:
            line = f"| {r['mesh']} | | {r['error']} |" + " |" * (hdr.count("|") - 4)
        else:
            s = r["seconds"]
            rule = s["total"] / (30 * r["floor"] + 1.0)
            line = (f"| {r['mesh']} | {r['triangles']} | {r['path']} | "
                    f"{r['chart_folded'] if r['dissected'] else 'no dissection'} | {s.get('check', 0):.2f} | "
                    f"{s.get('dissection+shell', 0):.2f} | {s.get('sphere', 0):.2f} | {s.get('relax', 0):.2f} | "
                    f"{s['total']:.2f} | {r['floor']:.3f} | {rule:.2f}{'' if rule <= 1 else ' (missed)'} | "
                    f"{r['flipped']} | {r['degenerate']} | {r['coverage']:.6f} | {r['p95']:.2f} | "
                    f"{r['angle']:.1f} | {r['relax_iterations']} | {r['levels']} | {r['uv_flipped']} |")
        lines.append(line)
        print(line, flush=True)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "start.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
