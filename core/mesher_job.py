"""Tet meshing in a worker process: `python mesher_job.py IN.npz OUT.npz`.

TetGen and fTetWild are C calls that cannot be interrupted, and TetGen aborts the process on
some self-intersecting inputs; run here, a time budget can end them and a crash cannot take the
caller down (tetrahedra.run_mesher). IN holds V, T, the mesher's name and its options; OUT gets
X, tets, or the error message. Imports numpy and the mesher only (no package imports: this file
runs as a script).
"""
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
    try:
        if mesher == "tetgen":
            X, tets = _tetgen(V, T, str(opts["switches"]))
        else:
            X, tets = _ftetwild(V, T, opts)
    except Exception as e:                    # the caller raises it, with the mesher's message
        np.savez(out, error=np.array(f"{type(e).__name__}: {e}"))
        return
    np.savez(out, X=np.asarray(X, np.float64), tets=np.asarray(tets, np.int64))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
