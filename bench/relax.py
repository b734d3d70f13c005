"""Bench of the final relaxation on the sphere: energy against CPU seconds.

    .venv/bin/python bench/relax.py                      # hand_creature quadruped coil octopus spider bunny
    .venv/bin/python bench/relax.py --against 969503b    # and the relaxation of that git revision
    .venv/bin/python bench/relax.py --only quadruped --against main
    .venv/bin/python bench/relax.py --only coil --trace   # and the relaxation's steps, one per row
    .venv/bin/python bench/relax.py --only coil --seeds 4 # and 4 replays from rounding-perturbed starts

For each mesh, map_surface runs once with the current core, and the inputs of its final
membrane.newton_sphere call are kept (the start on the sphere, rest shapes, options). That call is
then replayed in a fresh subprocess (OMP_NUM_THREADS=1) with the current core and, with --against,
with the core of `git archive REV`, on the same inputs, so only the relaxation differs. Times are
CPU seconds (time.process_time, per step through the progress callback): the machine may be
shared. --against needs a revision whose newton_sphere takes membrane.RelaxOptions. Per row: steps and stop, final energy, CPU seconds, p95 |log area ratio| and mean angle
distortion against the rest shapes, folded triangles; the CPU seconds each needs to reach the
reference's final energy (a run that stops above it is rerun past its stop, for up to twice the
reference's CPU seconds); the energy at 25/50/75/100% of the reference's CPU seconds (the energy
against CPU curve). Prints one markdown table and writes bench/out/relax.md.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

OUT = os.path.join(ROOT, "bench", "out")
ROWS = [("hand_creature", "npz", "bench/out/creatures/hand_creature.npz"),
        ("quadruped", "npz", "bench/out/creatures/quadruped.npz"),
        ("coil", "npz", "bench/out/creatures/coil.npz"),
        ("octopus", "npz", "bench/out/creatures/octopus.npz"),
        ("spider", "npz", "bench/out/creatures/spider.npz"),
        ("bunny", "off", "tests/data/meshes/good/bunny.off")]
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")

CAPTURE = r'''
import dataclasses, json, sys
sys.path.insert(0, ROOT)
import numpy as np
import core
from core import membrane
from bench.surface import load
orig = membrane.newton_sphere
def keep(P, T, B, A, material=(1.0, 0.1), options=None, **kw):
    if options is not None and options.reweight:   # map_surface's relaxation, not the start's levels
        np.savez(OUT + ".npz", P=P, T=T, B=B, A=A, material=np.array(material))
        # the gates are closures: kept as flags, rebuilt in the replay
        kept = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
        for gate in ("good_enough", "converged_if"):
            kept[gate] = kept[gate] is not None
        kept["soft_steps"] = float(kept["soft_steps"])
        json.dump(kept, open(OUT + ".json", "w"))
    return orig(P, T, B, A, material, options, **kw)
membrane.newton_sphere = keep
core.map_surface(*load(KIND, ARG))
'''

REPLAY = r'''
import json, sys, time
sys.path.insert(0, CORE)
import numpy as np
from core import membrane
z = np.load(IN + ".npz")
kw = json.load(open(IN + ".json"))
kw.update(EXTRA)
P, T, B, A = z["P"], z["T"], z["B"], z["A"]
seed = kw.pop("perturb", None)
if seed is not None:        # the start moved by rounding-sized noise (1e-12 relative)
    P = P * (1 + 1e-12 * np.random.default_rng(seed).standard_normal(P.shape))
from core import quality, surface
for gate in ("good_enough", "converged_if"):
    kw[gate] = (lambda X: quality.area_p95(X, T, A) <= surface.FAIR_AREA_P95) if kw.get(gate) else None
clock = []
t0 = time.process_time()
Q, info, J = membrane.newton_sphere(P, T, B, A, tuple(z["material"]), membrane.RelaxOptions(**kw),
                                    progress=lambda f: clock.append(time.process_time() - t0))
cpu = time.process_time() - t0
hist = list(zip(clock, info["energies"]))
trace = info["trace"]
R = np.zeros((len(T), 3, 2))
R[:, 1:] = np.linalg.inv(B).transpose(0, 2, 1)          # rest corners (0, Dm[:, 0], Dm[:, 1])
X = Q[T]
def angles(Y):
    out = []
    for a in range(3):
        u, v = Y[:, (a + 1) % 3] - Y[:, a], Y[:, (a + 2) % 3] - Y[:, a]
        out.append(np.arccos(np.clip((u * v).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1), -1, 1)))
    return np.stack(out, 1)
ar = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
det = np.einsum("ij,ij->i", X[:, 0], np.cross(X[:, 1], X[:, 2]))
print(json.dumps(dict(steps=info["steps"], stop=info["stopped"], energy=info["energy"], cpu=cpu,
                      p95=float(np.percentile(np.abs(np.log((ar / ar.sum()) / (A / A.sum()))), 95)),
                      angle=float(np.degrees(np.abs(angles(X) - angles(R))).mean()),
                      folded=int((det <= 0).sum()), history=hist, trace=trace)))
'''


def _py(code, **subs):
    for k, v in subs.items():
        code = code.replace(k, repr(v))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return out.stdout


def replay(core_root, inp, **options):
    """newton_sphere's run (dict) on the kept inputs with the core at core_root; `options`
    override the kept keyword arguments."""
    return json.loads(_py(REPLAY.replace("EXTRA", repr(options)), CORE=core_root, IN=inp).strip().splitlines()[-1])


def reach(hist, energy):
    t = [s for s, e in hist if e <= energy * (1 + 1e-12)]
    return f"{t[0]:.2f}" if t else "-"


def curve(hist, cpu):
    pts = []
    for f in (0.25, 0.5, 0.75, 1.0):
        e = [e for s, e in hist if s <= f * cpu]
        pts.append(f"{e[-1]:.4g}" if e else "-")
    return " / ".join(pts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*", help="row labels")
    ap.add_argument("--against", help="git revision whose core relaxes the same inputs")
    ap.add_argument("--seeds", type=int, default=0,
                    help="also replay the current core this many times from the start moved by "
                         "1e-12 relative noise (how far rounding alone moves the stop: the coil's "
                         "'converged' stop sits on a plateau of ~0.3%% decrease per step)")
    ap.add_argument("--trace", action="store_true",
                    help="also print the current core's steps: CG iterations and residual, the line "
                         "search's first and accepted t, the first fold along the Newton step, "
                         "actual / predicted decrease (a separate run: its tracing costs time)")
    args = ap.parse_args()
    os.makedirs(os.path.join(OUT, "relax"), exist_ok=True)
    cores = [("this", ROOT)]
    tmp = None
    if args.against:
        tmp = tempfile.mkdtemp(prefix="relax_against_")
        tar = subprocess.run(["git", "archive", args.against, "core"], cwd=ROOT, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=tar, check=True)
        cores.insert(0, (args.against, tmp))
    head = ("| mesh | core | steps (stop) | energy | CPU s | CPU s to the reference's energy | "
            "energy at 25/50/75/100% of the reference's CPU s | area p95 | angle° | folded |")
    lines = [head, "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|"]
    traces = []
    print(head, flush=True)
    for label, kind, arg in ROWS:
        if args.only and label not in args.only:
            continue
        inp = os.path.join(OUT, "relax", label)
        _py(CAPTURE, ROOT=ROOT, OUT=inp, KIND=kind, ARG=os.path.join(ROOT, arg))
        runs = [(name, replay(path, inp)) for name, path in cores]
        ref = runs[0][1]
        for i, (name, r) in enumerate(runs):
            # a run that stops above the reference's energy is run again past its stop (a window
            # no run fills: the same iterates, no convergence stop) for up to twice the
            # reference's CPU seconds, for the reach column
            go_on = r if i == 0 or r["energy"] <= ref["energy"] else \
                replay(cores[i][1], inp, window=10 ** 9, soft_steps=float("inf"),
                       time_budget=2 * ref["cpu"] + 0.5)
            row = (f"| {label} | {name} | {r['steps']} ({r['stop']}) | {r['energy']:.4g} | {r['cpu']:.2f} | "
                   f"{reach(go_on['history'], ref['energy'])} | {curve(r['history'], ref['cpu'])} | "
                   f"{r['p95']:.3f} | {r['angle']:.2f} | {r['folded']} |")
            lines.append(row)
            print(row, flush=True)
        for seed in range(1, args.seeds + 1):
            r = replay(ROOT, inp, perturb=seed)
            row = (f"| {label} | this, start + 1e-12 noise (seed {seed}) | {r['steps']} ({r['stop']}) | "
                   f"{r['energy']:.4g} | {r['cpu']:.2f} | {reach(r['history'], ref['energy'])} | "
                   f"{curve(r['history'], ref['cpu'])} | {r['p95']:.3f} | {r['angle']:.2f} | {r['folded']} |")
            lines.append(row)
            print(row, flush=True)
        if args.trace:
            traces.append((label, replay(ROOT, inp, trace=True)["trace"]))
    for label, tr in traces:
        lines += ["", f"{label}: per step", "",
                  "| step | CG its | CG residual | first t | accepted t | first fold t | actual / predicted |",
                  "|--:|--:|--:|--:|--:|--:|--:|"]
        for i, r in enumerate(tr, 1):
            fold = "-" if r["fold"] is None else f"{r['fold']:.3f}"
            lines.append(f"| {i} | {r['cg']} | {r['cg_residual']:.3f} | {r['first_trial']:.3f} | "
                         f"{r['step']:.3f} | {fold} | {r['actual'] / max(r['predicted'], 1e-300):.2f} |")
        print("\n".join(lines[-len(tr) - 4:]), flush=True)
    with open(os.path.join(OUT, "relax.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
