"""Tet meshing in a worker process: `python mesher_job.py --serve` (or, for one job,
`python mesher_job.py IN.npz OUT.npz`).

TetGen and fTetWild are C calls that cannot be interrupted, and TetGen aborts the process on
some self-intersecting inputs; run here, a time budget can end them and a crash cannot take the
caller down (tetrahedra.run_mesher). Serving, the process loads numpy and each mesher once and
then runs one job per line read from stdin (a folder holding in.npz); the caller sees a job done
when its OUT exists (the meshers' C output goes to stderr); it ends when stdin closes (its caller
is gone). IN holds V, T, the mesher's name and its
options; OUT gets X, tets, or the error message, written to OUT.part and renamed, so OUT is
whole once it exists. Imports numpy and the meshers only (no package imports: this file runs as
a script).
"""
import os
import sys

import numpy as np

def _tetgen(V, T, switches):
    import tetgen
    X, tets, *_ = tetgen.TetGen(V, T.astype(np.int32)).tetrahedralize(switches=switches)
    return X, tets


def _ftetwild(V, T, opts):
    import pytetwild
    return pytetwild.tetrahedralize(V, T, quiet=True, **opts)


def main(inp, out):
    with np.load(inp, allow_pickle=False) as z:
        V, T, mesher = z["V"], z["T"], str(z["mesher"])
        opts = {k[4:]: z[k].item() for k in z.files if k.startswith("opt_")}
    part = out + ".part"
    try:
        if mesher == "tetgen":
            X, tets = _tetgen(V, T, str(opts["switches"]))
        else:
            X, tets = _ftetwild(V, T, opts)
    except Exception as e:                    # the caller raises it, with the mesher's message
        with open(part, "wb") as f:
            np.savez(f, error=np.array(f"{type(e).__name__}: {e}"))
    else:
        with open(part, "wb") as f:
            np.savez(f, X=np.asarray(X, np.float64), tets=np.asarray(tets, np.int64))
    os.replace(part, out)


def serve():
    os.dup2(2, 1)                             # C-level prints of the meshers go to stderr
    sys.stdout = sys.stderr
    try:                                      # once, before the first job (the conforming
        import tetgen  # noqa: F401           # route's mesher; fTetWild loads when needed)
    except ImportError:
        pass
    home = os.getcwd()
    for line in sys.stdin:
        folder = line.rstrip("\r\n")
        os.chdir(folder)                      # files TetGen leaves (skipped faces) go with it
        try:
            main(os.path.join(folder, "in.npz"), os.path.join(folder, "out.npz"))
        finally:
            os.chdir(home)                    # Windows cannot delete a folder in use as cwd


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        main(sys.argv[1], sys.argv[2])
