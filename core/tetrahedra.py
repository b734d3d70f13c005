"""Tetrahedral mesh of the solid (paper, Sec. 3 "inside mapping", first step).

conforming_tets: TetGen tets whose boundary is the user's surface, triangle for triangle and
vertex for vertex (the inside map then extends the surface map exactly). tetrahedralize:
fTetWild tets, which re-mesh the surface, for surfaces TetGen refuses (self-intersecting).
Both run in a worker process (run_mesher) so that a time budget can end them. Also the
tet-mesh topology the inside mapping needs: positive orientation, boundary faces (a face in
exactly one tet), edges, signed volumes, and split_fixed, which splits what a fixed boundary
would leave without a free vertex.
"""
import atexit
import hashlib
import importlib.metadata
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from .mesh import TimeBudgetExceeded

_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for positive tets


class TetrahedralizationUnavailable(ImportError):
    """pytetwild (fTetWild) is not installed: interior features need it."""


def have_pytetwild():
    try:
        import pytetwild  # noqa: F401
        return True
    except ImportError:
        return False


def signed_volumes(X, tets):
    """Signed volume per tet, positive when (1 - 0, 2 - 0, 3 - 0) is right-handed."""
    x = [np.ascontiguousarray(X[:, i], np.float64) for i in range(3)]   # per coordinate: the
    tc = np.asarray(tets).T                                               # gathers run fast
    p = [[np.take(xi, tc[w]) for xi in x] for w in range(4)]
    a, b, c = ([p[w][i] - p[0][i] for i in range(3)] for w in (1, 2, 3))
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
            + a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0


def orient_positive(X, tets):
    """fTetWild emits negatively oriented tets; fix per tet (not by assumption) by swapping 2,3."""
    tets = np.ascontiguousarray(tets, dtype=np.int64).copy()
    neg = signed_volumes(X, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


class MesherFailed(RuntimeError):
    """The tet mesher refused the surface or crashed; the message says which and why."""


def _die_with_parent():             # Linux: the worker ends when its caller does
    import ctypes
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, 9)     # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        pass


class _Worker:
    """A mesher_job.py --serve process, kept between calls (starting Python and importing
    numpy and the meshers costs several times a TetGen run on a 10k-triangle surface). A job is
    done when its out.npz exists (written whole, by rename); no thread reads the process."""

    def __init__(self):
        script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mesher_job.py")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self.err = tempfile.TemporaryFile()
        flags = getattr(subprocess, "CREATE_NO_WINDOW", 0)          # Windows: no console
        self.proc = subprocess.Popen(
            [sys.executable, script, "--serve"], stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL, stderr=self.err, env=env, text=True,
            creationflags=flags, cwd=tempfile.gettempdir(),
            preexec_fn=_die_with_parent if sys.platform == "linux" else None)

    def submit(self, folder):
        self.err_from = self.err.seek(0, os.SEEK_END)
        try:
            self.proc.stdin.write(folder + "\n")
            self.proc.stdin.flush()
            return True
        except OSError:                       # it died since the last job
            return False

    def stderr_tail(self):
        """The end of what it wrote to stderr since the last job began."""
        self.err.seek(self.err_from)
        return self.err.read()[-400:].decode("utf-8", "replace").strip()

    def stop(self):
        """End the process; returns its exit code."""
        self.proc.kill()
        code = self.proc.wait()
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        self.err.close()
        return code


_IDLE = []                 # workers waiting for a job (one caller per worker at a time)
POLL = 0.005               # seconds between looks at a running job
HEARTBEAT = 0.5            # seconds between progress calls while a job runs


if hasattr(os, "register_at_fork"):   # a forked child must not talk to its parent's workers
    os.register_at_fork(after_in_child=_IDLE.clear)


@atexit.register
def _stop_idle():
    while _IDLE:
        _IDLE.pop().stop()


def start_mesher():
    """Start a mesher worker now, if none is idle, so that the next run_mesher does not wait
    for Python and the meshers to load (call it before work that precedes the tet meshing)."""
    if not _IDLE:
        _IDLE.append(_Worker())


def _take_worker():
    while _IDLE:
        w = _IDLE.pop()
        if w.proc.poll() is None:
            return w
        w.stop()
    return _Worker()


def _give_back(w):
    if len(_IDLE) < 2:
        _IDLE.append(w)
        return
    w.stop()


@dataclass
class MesherJob:
    """A mesher run begun in a worker process (begin_mesher); finish_mesher waits for it,
    cancel_mesher ends it."""
    mesher: str
    worker: _Worker
    folder: tempfile.TemporaryDirectory
    t0: float
    cancelled: bool = False

    @property
    def out(self):
        return os.path.join(self.folder.name, "out.npz")


def begin_mesher(mesher, V, T, opts):
    """Start a tet mesher ('tetgen' or 'fTetWild') on (V, T) in a worker process (mesher_job.py,
    kept between calls) and return at once: a MesherJob."""
    d = tempfile.TemporaryDirectory(prefix="dm_tets_", ignore_cleanup_errors=True)
    np.savez(os.path.join(d.name, "in.npz"), V=np.ascontiguousarray(V, np.float64),
             T=np.ascontiguousarray(T, np.int64), mesher=np.array(mesher),
             **{"opt_" + k: np.array(v) for k, v in opts.items()})
    w = _take_worker()
    if not w.submit(d.name):
        w.stop()
        w = _Worker()
        w.submit(d.name)
    return MesherJob(mesher, w, d, time.perf_counter())


def cancel_mesher(job):
    """End a job's worker (and so its mesher) and remove its folder."""
    job.cancelled = True
    job.worker.stop()
    job.folder.cleanup()


def _wait(job, deadline, progress):
    """Whether the job's output exists (False: its worker ended first), polled until the
    deadline with a progress heartbeat meanwhile."""
    beat = time.perf_counter()
    while not os.path.exists(job.out):
        if job.worker.proc.poll() is not None:
            return os.path.exists(job.out)
        now = time.perf_counter()
        if deadline is not None and now > deadline:
            raise TimeBudgetExceeded(f"{job.mesher} was stopped after {now - job.t0:.1f} s")
        if progress is not None and now - beat >= HEARTBEAT:     # a heartbeat, not a flood
            progress("tetrahedralize", 0.0)
            beat = now
        time.sleep(POLL)
    return True


def finish_mesher(job, deadline=None, progress=None):
    """Wait for a job (begin_mesher) until `deadline` (a time.perf_counter() value).

    Returns
    -------
    X (k,3), tets (t,4) as the mesher gives them.
    Raises TimeBudgetExceeded past the deadline (the worker is ended, as when `progress`
    raises), MesherFailed when the mesher refuses the input or its process dies.
    """
    try:
        done = _wait(job, deadline, progress)
    except BaseException:              # the budget, or a progress callback that cancels
        cancel_mesher(job)
        raise
    try:
        if not done:
            tail = job.worker.stderr_tail()
            code = job.worker.stop()
            raise MesherFailed(f"{job.mesher} ended without a result (exit code {code})"
                               + (f": {tail}" if tail else ""))
        _give_back(job.worker)
        with np.load(job.out) as z:
            if "error" in z.files:
                raise MesherFailed(f"{job.mesher}: {z['error']}")
            return z["X"], z["tets"]
    finally:
        job.folder.cleanup()


def run_mesher(mesher, V, T, opts, *, deadline=None, progress=None):
    """Run a tet mesher in a worker process (begin_mesher, finish_mesher), so that `deadline`
    (a time.perf_counter() value) can end it and a crash in its C code cannot end the caller.

    Returns
    -------
    X (k,3), tets (t,4) as the mesher gives them; raises as finish_mesher.
    """
    return finish_mesher(begin_mesher(mesher, V, T, opts), deadline, progress)


def begin_conforming(V, T, *, max_volume, radius_edge=1.5, min_dihedral=10.0):
    """Start TetGen on the closed surface (V, T) for conforming_tets; finish_conforming waits."""
    sw = f"pq{radius_edge:g}/{min_dihedral:g}Ya{max_volume:.17g}Q"
    return begin_mesher("tetgen", V, T, {"switches": sw})


def finish_conforming(job, V, T, *, deadline=None, progress=None):
    """conforming_tets' tets from a job of begin_conforming on (V, T), checked."""
    X, tets = finish_mesher(job, deadline, progress)
    X = np.asarray(X, np.float64)
    tets = orient_positive(X, np.asarray(tets, np.int64))
    n = len(V)
    if X.shape[0] < n or not np.array_equal(X[:n], V):
        raise MesherFailed("TetGen moved or dropped input vertices")
    key = lambda F: np.unique(np.sort(F, axis=1), axis=0)
    bF = boundary_faces(tets)
    if bF.shape[0] != len(T) or not np.array_equal(key(bF), key(np.asarray(T))):
        raise MesherFailed(f"TetGen's boundary ({bF.shape[0]} faces) is not the input's "
                           f"{len(T)} triangles")
    return X, tets


def conforming_tets(V, T, *, max_volume, radius_edge=1.5, min_dihedral=10.0, deadline=None,
                    progress=None):
    """TetGen tets of the solid bounded by the closed surface (V, T) that keep it exactly: its
    triangles are the boundary faces and its vertices the first len(V) nodes, bit for bit
    (-Y: no Steiner points on the boundary); Steiner points inside make the tets' radius-edge
    ratio <= radius_edge, their dihedral angles >= min_dihedral degrees and their volumes <=
    max_volume. TetGen is deterministic: the same input gives the same tets.

    Returns
    -------
    X (k,3), tets (t,4) positively oriented.
    Raises MesherFailed when TetGen refuses the surface (self-intersecting) or its result does
    not keep it.
    """
    job = begin_conforming(V, T, max_volume=max_volume, radius_edge=radius_edge,
                           min_dihedral=min_dihedral)
    return finish_conforming(job, V, T, deadline=deadline, progress=progress)


_MEMO = {}          # tet meshes of this process, by input + options (see tetrahedralize)
_MEMO_SIZE = 8


def tetrahedralize(V, T, *, edge_length=0.05, stop_energy=10.0, num_opt_iter=80, coarsen=False,
                   simplify=True, num_threads=1, epsilon=1e-3, optimize=True, cache_dir=None,
                   deadline=None, progress=None):
    """fTetWild tets of the solid bounded by (V, T), cleaned (see clean), made in a worker
    process (run_mesher: `deadline` ends it). Returns X, tets, and whether they came from the
    cache.

    fTetWild 0.2.3 is not deterministic, not even on one thread (another tet count from run to
    run on the same input). So the same input and options must not run it
    twice: the result is kept by a hash of the input and options, in memory (the last few) and,
    with cache_dir, as .npz files there (the add-on passes its user folder), so the same input
    always gets the same tets and therefore the same map."""
    V = np.ascontiguousarray(V, np.float64); T = np.ascontiguousarray(T, np.int32)
    opts = dict(edge_length_fac=float(edge_length), stop_energy=float(stop_energy),
                num_opt_iter=int(num_opt_iter), coarsen=bool(coarsen), simplify=bool(simplify),
                num_threads=int(num_threads), epsilon=float(epsilon), optimize=bool(optimize))
    h = cache_key(V, T, opts)
    if h in _MEMO:
        X, tets = _MEMO[h]
        return X.copy(), tets.copy(), True
    path = None
    if cache_dir:
        path = os.path.join(cache_dir, f"tets-{h[:20]}.npz")
        if os.path.exists(path):
            try:
                with np.load(path) as z:
                    X, tets = z["X"], z["tets"]
                _remember(h, X, tets)
                return X.copy(), tets.copy(), True
            except (OSError, KeyError, ValueError):
                pass                                   # unreadable: compute it again
    if not have_pytetwild():  # pragma: no cover - depends on the platform
        raise TetrahedralizationUnavailable(
            "fTetWild (pytetwild) is not installed on this platform")
    X, tets = run_mesher("fTetWild", V, T, opts, deadline=deadline, progress=progress)
    X = np.asarray(X, np.float64)
    tets = np.asarray(tets, np.int64)
    if tets.size == 0:
        raise RuntimeError("fTetWild produced no tetrahedra for this surface")
    X, tets = clean(X, tets)
    _remember(h, X, tets)
    if path is not None:
        try:
            os.makedirs(cache_dir, exist_ok=True)
            np.savez(path, X=X, tets=tets)
        except OSError:
            pass                                       # a cache that cannot be written is no error
    return X.copy(), tets.copy(), False


def cache_key(V, T, opts):
    """Hex key of one fTetWild run: input arrays, options and the fTetWild version (another
    release gives other tets for the same input; a cache filled by the old one must not pass
    for the new one's result)."""
    key = repr((V.shape, T.shape, _tetwild_version(), sorted(opts.items()))).encode()
    return hashlib.sha1(V.tobytes() + T.tobytes() + key).hexdigest()


def _tetwild_version():
    try:
        return importlib.metadata.version("pytetwild")
    except importlib.metadata.PackageNotFoundError:
        return "none"


def _remember(h, X, tets):
    _MEMO[h] = (X, tets)
    while len(_MEMO) > _MEMO_SIZE:
        _MEMO.pop(next(iter(_MEMO)))


def clean(X, tets):
    """Positive orientation, drop degenerate tets and unused vertices, keep the largest
    face-connected component (filtering can leave specks that the boundary map cannot place)."""
    tets = orient_positive(X, tets)
    scale = float(np.ptp(X, axis=0).max())
    vol = signed_volumes(X, tets)
    tets = tets[vol > 1e-15 * scale ** 3]
    tets = largest_component(tets)
    used = np.unique(tets)
    remap = np.full(X.shape[0], -1, np.int64)
    remap[used] = np.arange(used.size)
    return X[used], remap[tets]


def _sorted_rows3(F):
    """Each row of F (m,3) sorted, by min / max / the rest (np.sort on rows of 3 is slow)."""
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    return np.stack([lo, a + b + c - lo - hi, hi], axis=1)


def face_table(tets):
    """All 4t faces (outward order), unique id per face, and how many tets share it."""
    F = tets[:, _FACES].reshape(-1, 3)
    k = _sorted_rows3(F.astype(np.int64))
    n = int(tets.max()) + 1 if tets.size else 1
    # one int64 key per face (exact while n^3 < 2^63, i.e. n < 2M vertices): a 1-D unique is
    # several times faster than np.unique(axis=0)
    key = (k[:, 0] * n + k[:, 1]) * n + k[:, 2] if n < 2_000_000 else k
    _, fid, cnt = np.unique(key, axis=0 if key.ndim == 2 else None, return_inverse=True,
                            return_counts=True)
    fid = fid.ravel()
    return F, fid, cnt


def boundary_faces(tets):
    """Faces in exactly one tet, oriented outward."""
    F, fid, cnt = face_table(tets)
    return F[cnt[fid] == 1]


def largest_component(tets):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    t = tets.shape[0]
    F, fid, cnt = face_table(tets)
    owner = np.repeat(np.arange(t), 4)
    o = np.argsort(fid, kind="stable")
    fs, ts = fid[o], owner[o]
    same = fs[1:] == fs[:-1]
    A = sp.coo_matrix((np.ones(int(same.sum())), (ts[:-1][same], ts[1:][same])), shape=(t, t))
    n, lab = connected_components(A, directed=False)
    if n == 1:
        return tets
    keep = lab == np.argmax(np.bincount(lab))
    return tets[keep]


def edges_of(tets):
    """The tets' edges (e,2), each once, low end first, sorted."""
    tets = np.asarray(tets, np.int64)
    if tets.size == 0:
        return np.zeros((0, 2), np.int64)
    n = int(tets.max()) + 1
    a, b = tets[:, _PAIRS[:, 0]].ravel(), tets[:, _PAIRS[:, 1]].ravel()
    key = np.minimum(a, b) * n + np.maximum(a, b)
    key.sort()
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    return np.stack([key // n, key % n], axis=1)


_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def split_edges(tets, n, edges, max_rounds=64, seed=0):
    """Split the given edges (k,2) of a tet mesh with n vertices at new vertices n, n+1, ...

    Rounds split an independent set (at most one split edge per tet), so each round is a
    vectorized 1->2 split of every tet around the edge; replacing one corner by the new vertex
    keeps the orientation. Returns tets, ends (m,2): the original edge of each new vertex, in
    new-vertex order (a new vertex's position is the mean of its two ends, in any
    configuration, so every tet's signed volume is split exactly: sum of halves = whole), and
    parent: per output tet, the input tet it lies in."""
    edges = np.unique(np.sort(np.asarray(edges, np.int64).reshape(-1, 2), axis=1), axis=0)
    parent = np.arange(len(tets))
    if edges.size == 0:
        return tets, np.zeros((0, 2), np.int64), parent
    rng = np.random.default_rng(seed)
    B = n + edges.shape[0] + 1                      # key base, fixed over the rounds
    todo = edges[:, 0] * B + edges[:, 1]            # sorted (unique rows are lexicographic)
    # only tets with two ends of a listed edge can hold one; the rounds look at those alone
    ends_mask = np.zeros(n, bool)
    ends_mask[edges.ravel()] = True
    active = ends_mask[tets].sum(axis=1) >= 2
    ends = []
    m_next = n
    for _ in range(max_rounds):
        if todo.size == 0:
            break
        act = np.flatnonzero(active)
        ta = tets[act]
        key = np.minimum(ta[:, _PAIRS[:, 0]], ta[:, _PAIRS[:, 1]]) * B + np.maximum(
            ta[:, _PAIRS[:, 0]], ta[:, _PAIRS[:, 1]])                      # (a,6)
        marked = np.isin(key, todo)
        if not marked.any():
            break
        step = _split_round(ta, key, marked, rng, m_next)
        if step is None:
            break
        split_keys, loc, t1, t2 = step
        m_next += split_keys.size
        ends.append(np.stack([split_keys // B, split_keys % B], axis=1))
        sel = np.zeros(len(tets), bool)
        sel[act[loc]] = True
        unsplit = np.ones(len(act), bool)
        unsplit[loc] = False
        keep_active = active[~sel]
        keep_active[keep_active] = marked[unsplit].any(axis=1)     # a listed edge still there
        tets = np.vstack([tets[~sel], t1, t2])
        parent = np.concatenate([parent[~sel], parent[sel], parent[sel]])
        active = np.concatenate([keep_active, np.ones(2 * len(t1), bool)])
        todo = np.setdiff1d(todo, split_keys)
    ends = np.concatenate(ends) if ends else np.zeros((0, 2), np.int64)
    return tets, ends, parent


def _split_round(ta, key, marked, rng, m_next):
    """One round of split_edges on the tets ta (their edge keys, and which are listed): each
    tet picks its top-priority listed edge, an edge is split if every tet around it picked it.
    Returns the split edges' keys, the positions in ta of the tets split, and their halves
    (with the new vertices m_next, m_next + 1, ...), or None when nothing can be split."""
    ukeys = np.unique(key[marked])
    prio = rng.permutation(ukeys.size).astype(np.float64)
    kp = np.where(marked, prio[np.searchsorted(ukeys, np.where(marked, key, ukeys[0]))], -1.0)
    choice = np.argmax(kp, axis=1)                  # each tet's top-priority marked edge
    has = marked.any(axis=1)
    chosen_key = key[np.arange(len(ta)), choice]
    ok_edge = np.ones(ukeys.size, bool)             # split only if every tet around chose it
    rows, cols = np.nonzero(marked)
    np.logical_and.at(ok_edge, np.searchsorted(ukeys, key[rows, cols]), choice[rows] == cols)
    split_keys = ukeys[ok_edge]
    if split_keys.size == 0:
        return None
    loc = np.flatnonzero(has & np.isin(chosen_key, split_keys))
    tsel, c = ta[loc], choice[loc]
    m = m_next + np.searchsorted(split_keys, chosen_key[loc])
    r = np.arange(tsel.shape[0])
    t1 = tsel.copy(); t1[r, _PAIRS[c, 1]] = m
    t2 = tsel.copy(); t2[r, _PAIRS[c, 0]] = m
    return split_keys, loc, t1, t2


def split_faces(tets, n, faces):
    """Insert a vertex at each given face (k,3) (1->3 split of every tet on it: 2->6 for an
    interior face). At most one listed face per tet is split (the others are skipped and
    returned in `skipped`). Returns tets, corners (m,3) of each new vertex's face, skipped, and
    parent: per output tet, the input tet it lies in."""
    faces = np.unique(np.sort(np.asarray(faces, np.int64).reshape(-1, 3), axis=1), axis=0)
    if faces.size == 0:
        return tets, np.zeros((0, 3), np.int64), faces, np.arange(len(tets))
    F = tets[:, _FACES]                                   # (t,4,3) outward corner order
    key = np.sort(F, axis=2)
    fk = (key[..., 0] * n + key[..., 1]) * n + key[..., 2]
    want = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
    hit = np.isin(fk, want)
    # one face per tet: keep faces none of whose tets has an earlier listed face
    first = np.where(hit.any(1), np.argmax(hit, axis=1), -1)
    tk = fk[np.arange(len(tets)), np.maximum(first, 0)]
    rows, cols = np.nonzero(hit)
    ok = np.ones(want.size, bool)
    np.logical_and.at(ok, np.searchsorted(want, fk[rows, cols]), first[rows] == cols)
    done = want[ok]
    sel = (first >= 0) & np.isin(tk, done)
    idx = np.flatnonzero(sel)
    m = n + np.searchsorted(done, tk[idx])
    out = [tets[~sel]]
    for j in range(3):
        # the tet is the cone from its opposite corner over the face; replace one face corner
        # by the new face vertex: positive orientation is kept, volumes add up to the whole
        t = tets[idx].copy()
        corner = F[idx, first[idx], j]
        pos = np.argmax(t == corner[:, None], axis=1)
        t[np.arange(len(idx)), pos] = m
        out.append(t)
    corners = np.stack([done // (n * n), (done // n) % n, done % n], axis=1)
    parent = np.concatenate([np.flatnonzero(~sel)] + [idx] * 3)
    return np.vstack(out), corners, faces[~ok], parent


@dataclass
class Split:
    """A tet mesh after split_fixed: the input vertices first, new (free) vertices appended."""
    X: np.ndarray
    tets: np.ndarray
    boundary: np.ndarray      # (n,) bool, the input's boundary mask, False for new vertices
    parent: np.ndarray        # (t,) the input tet each output tet lies in
    edges: int = 0            # interior edges split at their midpoints
    faces: int = 0            # faces split at their centroids


def _spanning_edges(tets, boundary):
    """Interior edges (not on a boundary face) whose two ends are both boundary vertices. Only
    the tets' edges with two boundary ends and faces with two or more are looked at (every
    copy of such a face is, so a face's count is right): a few of the 6 t edges and 4 t faces."""
    B = int(tets.max()) + 1
    F = tets[:, _FACES].reshape(-1, 3)
    F = np.sort(F[boundary[F].sum(axis=1) >= 2], axis=1)
    if B < 2_000_000:                # one int64 key per face while B^3 < 2^63
        fkey, cnt = np.unique((F[:, 0] * B + F[:, 1]) * B + F[:, 2], return_counts=True)
        bF = np.stack([fkey // (B * B), (fkey // B) % B, fkey % B], axis=1)[cnt == 1]
    else:
        bF, cnt = np.unique(F, axis=0, return_counts=True)
        bF = bF[cnt == 1]
    bkey = np.unique(np.concatenate([bF[:, 0] * B + bF[:, 1], bF[:, 0] * B + bF[:, 2],
                                     bF[:, 1] * B + bF[:, 2]]))
    a, b = tets[:, _PAIRS[:, 0]].ravel(), tets[:, _PAIRS[:, 1]].ravel()
    both = boundary[a] & boundary[b]
    key = np.unique(np.minimum(a[both], b[both]) * B + np.maximum(a[both], b[both]))
    key = key[~np.isin(key, bkey)]
    return np.stack([key // B, key % B], axis=1)


def _face_partners(tets, boundary):
    """Per tet and face: is the face interior, and is the tet across it one with a free vertex."""
    Ft, fid, cnt = face_table(tets)
    interior = (cnt[fid] == 2).reshape(-1, 4)
    owner = np.repeat(np.arange(len(tets)), 4)
    o = np.argsort(fid, kind="stable")
    fs = fid[o]
    partner = np.full(4 * len(tets), -1)
    same = fs[1:] == fs[:-1]
    partner[o[:-1][same]] = owner[o[1:][same]]
    partner[o[1:][same]] = owner[o[:-1][same]]
    partner = partner.reshape(-1, 4)
    nb_free = np.where(partner >= 0, ~boundary[tets[np.maximum(partner, 0)]].all(1), False)
    return Ft.reshape(-1, 4, 3), interior, nb_free


def split_fixed(X, tets, boundary, max_rounds=12):
    """Give every tet a free (interior) vertex, so that a boundary held fixed leaves each tet
    something to move.

    1. Split interior edges whose two ends are boundary vertices at their midpoints: such an
       edge's length in the map is fixed by the boundary condition, and it may have to cross
       outside the target domain.
    2. A tet whose four corners are still all boundary vertices (e.g. a corner tet with three
       boundary faces, frequent on thin or sharp parts) is fixed by the boundary condition: if
       the boundary positions make it negative, nothing inside it can repair it. Split one of
       its interior faces (preferably towards a tet with a free vertex) with a new free vertex:
       the tet becomes three cones from that vertex.
    Every split keeps the orientation and the volumes (sub-tets add up to their parent) and
    leaves the boundary faces as they are.

    Returns
    -------
    Split
    """
    n0 = X.shape[0]
    tets = np.asarray(tets, np.int64)
    boundary = np.asarray(boundary, bool)
    tets, ends, parent = split_edges(tets, n0, _spanning_edges(tets, boundary), max_rounds=max_rounds)
    X = np.vstack([X, 0.5 * (X[ends[:, 0]] + X[ends[:, 1]])])
    boundary = np.concatenate([boundary, np.zeros(len(ends), bool)])
    nfaces = 0
    for _ in range(max_rounds):
        stuck = np.flatnonzero(boundary[tets].all(axis=1))
        if stuck.size == 0:
            break
        # a tet sharing a face with a stuck one has three of its corners: look at those only
        near_v = np.zeros(X.shape[0], bool)
        near_v[tets[stuck]] = True
        near = np.flatnonzero(near_v[tets].sum(axis=1) >= 3)
        F, interior, nb_free = _face_partners(tets[near], boundary)
        at = np.searchsorted(near, stuck)
        if not interior[at].any(1).any():
            break                                          # isolated tets: nothing to split
        pick = np.argmax(interior[at].astype(int) + nb_free[at], axis=1)
        keep = interior[at, pick]
        tets, corners, _, p = split_faces(tets, X.shape[0], F[at[keep], pick[keep]])
        if len(corners) == 0:
            break
        parent = parent[p]
        X = np.vstack([X, X[corners].mean(axis=1)])
        boundary = np.concatenate([boundary, np.zeros(len(corners), bool)])
        nfaces += len(corners)
    return Split(X, tets, boundary, parent, edges=len(ends), faces=nfaces)


def grid_tets(nx, ny, nz, lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0)):
    """Tet mesh of a box: each grid cell split into 6 tets around its main diagonal (Kuhn), all
    positively oriented. For tests and the 1M-tet memory benchmark (no fTetWild needed)."""
    xs = [np.linspace(lo[i], hi[i], m + 1) for i, m in enumerate((nx, ny, nz))]
    X = np.stack(np.meshgrid(*xs, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.arange(X.shape[0]).reshape(nx + 1, ny + 1, nz + 1)
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    def v(dx, dy, dz):
        return idx[c[:, 0] + dx, c[:, 1] + dy, c[:, 2] + dz]
    corners = {b: v(*b) for b in np.ndindex(2, 2, 2)}
    tets = []
    import itertools
    for perm in itertools.permutations(range(3)):
        p = [0, 0, 0]
        path = [tuple(p)]
        for ax in perm:
            p[ax] = 1
            path.append(tuple(p))
        tets.append(np.stack([corners[q] for q in path], axis=1))
    tets = np.concatenate(tets)
    return X, orient_positive(X, tets)
