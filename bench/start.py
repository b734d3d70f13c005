"""Bench of the sphere start: map_surface on meshes nobody here designed, per stage.

    .venv/bin/python bench/start.py            # creatures (bench/creatures.py), coil, noisy sphere,
                                               # the shared real meshes
    .venv/bin/python bench/start.py --quick    # rows up to 15k triangles
    .venv/bin/python bench/start.py --start-only [--only octopus_fine oblong]
                                               # core.embedding.embed alone, see start_only()
    .venv/bin/python bench/start.py --to-energy [--ref bench/out/start_energy.json] [--only ...]
                                               # start + relaxation to a reference energy, on the
                                               # CPU clock, see to_energy()

Each row runs in its own subprocess with a timeout (run it on a quiet machine: the times are
wall-clock). Columns: which path made the map
(report['path']: 'paper' = the paper's chart, 'paper+repair' = it with its few folds
repaired locally, 'hierarchical' = core.embedding), how many chart
triangles were folded or crushed, the stage times report['seconds'], the result's flips and
p95 |log area ratio|, and the time rule: the "floor" is one sparse LU factorisation plus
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

from bench.floor import laplacian_floor  # noqa: E402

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
    floor = laplacian_floor(np.asarray(m.triangles), len(m.vertices), repeats=3)
    return {"mesh": os.path.basename(path), "triangles": int(len(m.triangles)), "path": r["path"],
            "chart_folded": r["paper_map"].get("folded_or_crushed"),
            "dissected": r["paper_map"].get("dissected"), "seconds": r["seconds"], "wall": wall,
            "flipped": r["flipped"], "degenerate": r["degenerate"], "coverage": r["coverage"],
            "p95": r["area_distortion_p95"], "angle": r["angle_distortion_mean_deg"],
            "relax_iterations": r["relax_iterations"], "levels": r.get("embedding_levels", 0),
            "uv_flipped": r["uv_flipped"],
            "floor": floor}


MATERIAL = (1.0, 0.1)       # map_surface's default


def _unit_mesh(path):
    """The mesh map_surface would map (checked, normalised as it does) and its rest shapes scaled
    to the unit sphere, as the relaxation sees them."""
    from core import membrane
    from core.mesh import check_closed_genus0
    V, T = load(path)
    V, T, _ = check_closed_genus0(V, T)
    V = (V - V.mean(axis=0)) / float(np.linalg.norm(np.ptp(V, axis=0)))
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    B, Ar, _ = membrane.rest_shapes(V, T, np.sqrt(4 * np.pi / area.sum()))
    return V, T, B, Ar


def _relax_options(**over):
    """newton_sphere's options as map_surface uses them on the hierarchical route."""
    from core import surface
    from core import membrane
    opts = dict(reweight=surface.RELAX_REWEIGHT, window=surface.HIER_WINDOW,
                area=surface.RELAX_AREA * MATERIAL[0])
    opts.update(over)
    return membrane.RelaxOptions(**opts)


def _embed_kappa():
    from core import surface
    return surface.RELAX_AREA * MATERIAL[0]


def start_only(path, repeats):
    """The fold-free start alone, on the mesh map_surface would map: embed's wall and CPU seconds
    (best of `repeats`, with map_surface's area weight), its relaxation energy at hand-off
    (membrane._sphere_terms, with the area term), then the relaxation from it as map_surface
    runs it: steps, seconds, why it stopped, energy and p95 |log area ratio|."""
    from core import embedding, membrane, quality
    V, T, B, Ar = _unit_mesh(path)
    wall = cpu = np.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        P, info = embedding.embed(T, len(V), V, MATERIAL, kappa=_embed_kappa())
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    opts = _relax_options()
    e0 = membrane._sphere_terms(P, T, B, Ar, *MATERIAL, grad=False, kappa=opts.area)[0]
    t = time.perf_counter()
    Q, ri, _ = membrane.newton_sphere(P, T, B, Ar, MATERIAL, opts)
    relax = time.perf_counter() - t
    q = quality.sphere_quality(V, T, Q, np.zeros(3), 1.0, quality.rest_measures(V, T))
    return {"mesh": os.path.basename(path), "triangles": int(len(T)), "start": wall, "start_cpu": cpu,
            "levels": info["levels"], "relaxed_levels": info["relaxed_levels"], "folded": info["folded"],
            "energy": e0, "relax": relax, "relax_steps": ri["steps"], "stopped": ri["stopped"],
            "energy_relaxed": ri["energy"], "p95": q["area_distortion_p95"],
            "floor": laplacian_floor(np.asarray(T), len(V), repeats=3)}


def to_energy(path, ref=None, budget=120.0):
    """Start + relaxation to a reference energy, on the CPU clock (process time: on a loaded
    machine wall time and map_surface's wall-clock budget vary by 30%+). The relaxation's own
    stop is no fair judge of a start: from starts 1e-9 apart it stopped 'converged' after 28 and
    after 68 steps at energies 297 and 227 (25k octopus), so two runs of one start differ as
    much as two starts. Without a reference energy (`ref` None) the row runs the relaxation as
    map_surface does, and its final energy becomes the reference. Then, from the same start, the
    relaxation without its convergence stop runs until its energy is at most the reference
    (+1e-4 relative, or `budget` CPU seconds): steps and CPU seconds to get there, start
    included, are the figures to compare between two versions of the start."""
    from core import embedding, membrane
    V, T, B, Ar = _unit_mesh(path)
    c = time.process_time()
    P, info = embedding.embed(T, len(V), V, MATERIAL, kappa=_embed_kappa())
    start_cpu = time.process_time() - c
    out = {"mesh": os.path.basename(path), "triangles": int(len(T)), "start_cpu": start_cpu,
           "relaxed_levels": info["relaxed_levels"], "folded": info["folded"]}
    if ref is None:
        _, ri, _ = membrane.newton_sphere(P, T, B, Ar, MATERIAL, _relax_options())
        ref = ri["energy"]
        out.update(ref_steps=ri["steps"], ref_stopped=ri["stopped"])
    out["ref"] = ref
    c = time.process_time()
    cpu = []
    # no stop but the clock: the steps' energies come back with the result, their CPU seconds
    # through the progress callback
    _, ri, _ = membrane.newton_sphere(P, T, B, Ar, MATERIAL, _relax_options(
        tol=0.0, time_budget=budget, max_steps=10 ** 6),
        progress=lambda f: cpu.append(time.process_time() - c))
    hit = [i for i, e in enumerate(ri["energies"]) if e <= ref * (1 + 1e-4)]
    k = hit[0] if hit else len(cpu) - 1
    out.update(reached=bool(hit), steps=k + 1, energy=ri["energies"][k] if ri["energies"] else None,
               relax_cpu=cpu[k] if cpu else 0.0, total_cpu=start_cpu + (cpu[k] if cpu else 0.0))
    return out


def main_to_energy(a, env):
    refs = {}
    if a.ref:
        with open(a.ref) as fh:
            refs = {r["mesh"]: r["ref"] for r in json.load(fh)}
    hdr = ("| mesh | F | start CPU s | relaxed levels | reference energy | steps to it | relax CPU s | "
           "start + relax CPU s |")
    jobs = []
    for p in rows(False):
        name = os.path.basename(p)
        if not p.endswith(".npz") or (a.only and not any(k in name for k in a.only)):
            continue
        if a.ref and name not in refs:
            continue
        jobs.append((name, "--one-energy", p, ["--ref-energy", repr(refs[name])] if a.ref else []))
    fmt = lambda r: (f"| {r['mesh']} | {r['triangles']} | {r['start_cpu']:.2f} | {r['relaxed_levels']} | "
                     f"{r['ref']:.3f}{'' if a.ref else ' (' + r['ref_stopped'] + ')'} | "
                     f"{r['steps'] if r['reached'] else 'not reached: ' + format(r['energy'], '.3f')} | "
                     f"{r['relax_cpu']:.2f} | {r['total_cpu']:.2f} |")
    rows_out = _table(hdr, jobs, fmt, "start_energy.md", env)
    if not a.ref:
        with open(os.path.join(OUT, "start_energy.json"), "w") as fh:
            json.dump(rows_out, fh, indent=1)


def _subrow(flag, path, env, extra=()):
    """Run this script with `flag path *extra` in a subprocess: (its last stdout line as JSON,
    None), or (None, why) when it failed, timed out or reported an "error"."""
    try:
        out = subprocess.run([sys.executable, __file__, flag, path, *extra], capture_output=True,
                             text=True, timeout=TIMEOUT, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return None, f"not finished in {TIMEOUT} s"
    try:
        r = json.loads(out.stdout.strip().splitlines()[-1])
    except Exception:
        return None, out.stderr.strip()[-160:]
    return (None, r["error"]) if "error" in r else (r, None)


def _table(hdr, jobs, fmt, md_name, env):
    """Print and write (bench/out/md_name) a markdown table with one row per job (label, flag,
    path, extra arguments), each run by _subrow and formatted by fmt; returns the rows' dicts."""
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    print(lines[0]); print(lines[1])
    done = []
    for label, flag, path, extra in jobs:
        r, err = _subrow(flag, path, env, extra)
        if r is None:
            line = f"| {label} | | error: {err} |" + " |" * (hdr.count("|") - 4)
        else:
            done.append(r)
            line = fmt(r)
        lines.append(line)
        print(line, flush=True)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, md_name), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return done


def main_start_only(a, env):
    hdr = ("| mesh | F | start s | start CPU s | levels | relaxed levels (triangles) | folded | "
           "energy at hand-off | relax s | relax steps | stopped | energy relaxed | p95 area | floor s |")
    jobs = [(os.path.basename(p), "--one-start", p, []) for p in rows(False)
            if not a.only or any(k in os.path.basename(p) for k in a.only)]
    fmt = lambda r: (f"| {r['mesh']} | {r['triangles']} | {r['start']:.3f} | {r['start_cpu']:.3f} | {r['levels']} | "
                     f"{r['relaxed_levels']} | {r['folded']} | {r['energy']:.2f} | {r['relax']:.2f} | "
                     f"{r['relax_steps']} | {r['stopped']} | {r['energy_relaxed']:.2f} | {r['p95']:.3f} | "
                     f"{r['floor']:.3f} |")
    _table(hdr, jobs, fmt, "start_only.md", env)


def _quick_row(p):
    try:
        return len(load(p)[1]) <= 15000
    except Exception:
        return True


def _surface_line(r):
    s = r["seconds"]
    rule = s["total"] / (30 * r["floor"] + 1.0)
    return (f"| {r['mesh']} | {r['triangles']} | {r['path']} | "
            f"{r['chart_folded'] if r['dissected'] else 'no dissection'} | {s.get('check', 0):.2f} | "
            f"{s.get('dissection+shell', 0):.2f} | {s.get('sphere', 0):.2f} | {s.get('relax', 0):.2f} | "
            f"{s['total']:.2f} | {r['floor']:.3f} | {rule:.2f}{'' if rule <= 1 else ' (missed)'} | "
            f"{r['flipped']} | {r['degenerate']} | {r['coverage']:.6f} | {r['p95']:.2f} | "
            f"{r['angle']:.1f} | {r['relax_iterations']} | {r['levels']} | {r['uv_flipped']} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", help="rows whose file name contains one of these")
    ap.add_argument("--start-only", action="store_true", help="time core.embedding.embed alone")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--one-start", help=argparse.SUPPRESS)
    ap.add_argument("--to-energy", action="store_true",
                    help="start + relaxation to a reference energy on the CPU clock")
    ap.add_argument("--ref", help="reference energies (a start_energy.json of an earlier --to-energy)")
    ap.add_argument("--one-energy", help=argparse.SUPPRESS)
    ap.add_argument("--ref-energy", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one_start:
        print(json.dumps(start_only(a.one_start, a.repeats)))
        return
    if a.one_energy:
        print(json.dumps(to_energy(a.one_energy, a.ref_energy)))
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
    if a.to_energy:
        return main_to_energy(a, env)
    hdr = ("| mesh | F | path | chart folded/crushed | check | dissection+shell | sphere | relax | total "
           "| floor (LU+solve) | total / (30 floor + 1 s) | flips | degenerate | coverage | p95 area | "
           "mean angle | relax it | levels | uv flipped |")
    jobs = [(os.path.basename(p), "--one", p, []) for p in rows(a.quick)
            if (not a.only or any(k in os.path.basename(p) for k in a.only))
            and (not a.quick or _quick_row(p))]
    _table(hdr, jobs, _surface_line, "start.md", env)


if __name__ == "__main__":
    main()
