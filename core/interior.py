"""Interior map of a tet mesh with its boundary prescribed (paper, Sec. 3 "inside mapping": the
boundary nodes are fixed at their sphere positions, a bar FE model places the rest), made
flip-free (goes past the paper).

fixed_interior is the whole stage on a given tet mesh: tets that no interior solve can make
valid with their boundary fixed (an interior edge between two boundary nodes, a tet with four
boundary nodes) are split by interior points first; then the bars, as isotropic springs
(spring_map; the paper's truss is core.truss); then, if a tet is inverted or flatter than
MIN_VOLUME_RATIO, Garanzha untangling and a barrier polish near the bad tets (local_repair),
over every free node if that leaves some, then local fresh starts with the edges from the free
nodes near the bad tets to the boundary split (refine_links), or with the cramped input tets
near them refined (refine_cramped: four boundary corners that the sphere map leaves flat or
inverted), and for what is still left the last resort (repair_interior): kernel moves,
local refinement, edge removal. Boundary nodes never move. A valid interior exists for a star-shaped target such as a polyhedron
inscribed in the sphere whose triangles face away from the centre (coning it from the centre
is one), though not always for the given tets: the caller may refine and call again.
"""
import time
from dataclasses import dataclass, field, asdict

import numpy as np

from . import tetrahedra as tt
from . import volume
from .quality import chord_orientation
from .volume import TimeBudgetExceeded, rest_energy, untangle

MIN_VOLUME_RATIO = 1e-3     # no tet flatter than this share of its rest volume
LOCAL_RINGS = 3      # the repair moves the vertices this many tet-rings around the bad tets
POLISH_BELOW = 0.05  # the polish works around the tets flatter than this volume ratio
POLISH_TOL = 1e-3    # with no tet below MIN_VOLUME_RATIO, polish until the energy falls by less
                     # than this share per step (later steps leave the worst ratios unchanged)


def count_inverted(Y, tets):
    return int((tt.signed_volumes(Y, tets) <= 0).sum())


def _sphere_flips(S, F, c):
    return chord_orientation(S, F, c) <= 0


def volume_ratio_stats(X, Y, tets):
    r = _ratios(X, Y, tets)
    return float(r.min()), float(np.percentile(r, 5))


def refine_around(X, tets, boundary, Y, ring=1):
    """Local refinement for over-constrained inverted tets (too few free vertices around them
    to satisfy every adjacent tet against the fixed boundary): split every edge with a free end
    among the tets within `ring` tet-neighbourhoods of the inverted ones at its midpoint, in the
    rest mesh and in the current ball configuration alike (the halves add up to the whole, so
    the split itself inverts nothing new). Returns X, tets, boundary, Y, new vertex count."""
    n = X.shape[0]
    region = _near(tets, tt.signed_volumes(Y, tets) <= 0, ring, n)
    E = tt.edges_of(tets[region[tets].any(axis=1)])
    E = E[region[E[:, 0]] & region[E[:, 1]] & ~(boundary[E[:, 0]] & boundary[E[:, 1]])]
    tets, ends, _ = tt.split_edges(tets, n, E)
    X = np.vstack([X, 0.5 * (X[ends[:, 0]] + X[ends[:, 1]])])
    Y = np.vstack([Y, 0.5 * (Y[ends[:, 0]] + Y[ends[:, 1]])])
    boundary = np.concatenate([boundary, np.zeros(len(ends), bool)])
    return X, tets, boundary, Y, int(len(ends))


def _near(tets, bad, rings, n=None):
    """Vertices (mask of n, default: those the tets use) of the tets `bad` and of `rings`
    vertex-rings of tets around them."""
    v = np.zeros(tets.max() + 1 if n is None else n, bool); v[tets[bad].ravel()] = True
    for _ in range(rings):
        v[tets[v[tets].any(axis=1)].ravel()] = True
    return v


def _ratios(X, Y, tets):
    """Volume ratio per tet, normalised: 1 = uniform scaling everywhere."""
    v0 = tt.signed_volumes(X, tets); v1 = tt.signed_volumes(Y, tets)
    return (v1 / v0) / (v1.sum() / v0.sum())


KERNEL_MAX = 50     # kernel moves for at most this many tets left inverted
LOCAL_BELOW = 2e-3  # the local repair works around the tets flatter than this volume ratio
PASS_RINGS = (1, 2, 4)  # its neighbourhoods, tried in turn while a tet is left bad
SMOOTH_ROUNDS = 3   # averagings of the tet sizes for the local repair's rest tets


def kernel_moves(Y, tets, movable, max_tets=KERNEL_MAX, rounds=6):
    """Move each movable vertex of the few tets left inverted to the Chebyshev centre of the
    kernel of its star, when that is non-empty: the point farthest from the planes of the
    faces opposite it, by a linear program, so every tet at it becomes positive (Freitag and
    Plassmann, "Local optimization-based untangling algorithms for 3D meshes", 2001). The
    untangling can leave a few tets where its regularized minimum sits at J ~ -1.6 eps, at
    the eps floor.
    A move only changes the tets at that vertex and makes them all positive, so the inverted
    count never rises; vertices are taken one at a time (each LP sees the moves before it),
    odd rounds also centring the vertices around them. Returns Y and the vertices moved."""
    from scipy.optimize import linprog
    bad = tt.signed_volumes(Y, tets) <= 0
    if not bad.any() or bad.sum() > max_tets:
        return Y, 0
    Y = Y.copy()
    moved = 0
    for r in range(rounds):
        bad = tt.signed_volumes(Y, tets) <= 0
        if not bad.any():
            break
        # odd rounds: also centre the vertices around them, which opens their kernels
        cand = _near(tets, bad, r % 2)
        for v in np.flatnonzero(cand & movable):
            moved += _centre_in_kernel(Y, tets, v, linprog)
    return Y, moved


def _centre_in_kernel(Y, tets, v, linprog):
    """kernel_moves for one vertex, in place; 1 if it moved. It moves only when the centre's
    margin is more than twice the star's current one (a move must pay)."""
    st = tets[(tets == v).any(axis=1)]
    slot = st == v
    # the signed volume of each star tet is affine in v's position p: h + g . p
    Q = np.repeat(Y[st][None], 4, axis=0)                                # (4,s,4,3)
    for k in range(4):
        Q[k][slot] = 0.0 if k == 0 else np.eye(3)[k - 1]
    vols = tt.signed_volumes(Q.reshape(-1, 3), np.arange(4 * st.size).reshape(-1, 4)).reshape(4, -1)
    h, g = vols[0], (vols[1:] - vols[0]).T                               # (s,), (s,3)
    nrm = np.linalg.norm(g, axis=1)
    d = (h + g @ Y[v]) / nrm        # signed distance of v to each opposite face's plane
    # maximise the margin m over p = Y[v] + L q (L: the star's size; in these units the
    # distances are far above the LP's tolerances): ghat . q + d / L >= m
    L = float(np.linalg.norm(Y[st.ravel()] - Y[v], axis=1).max())
    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]),
                  A_ub=np.hstack([-g / nrm[:, None], np.ones((len(st), 1))]), b_ub=d / L,
                  bounds=[(None, None)] * 3 + [(None, 1.0)], method="highs")
    if res.status != 0 or res.x[3] <= 0 or res.x[3] * L <= 2.0 * max(d.min(), 0.0):
        return 0
    p = Y[v] + L * res.x[:3]
    if (h + g @ p).min() <= 0:          # checked, not trusted to the LP's tolerances
        return 0
    Y[v] = p
    return 1


def rescaled_untangle(X, tets, boundary, Y, *, deadline=None, rings=(1, 2, 3)):
    """Untangle the few tets left inverted once more, with the rest shapes of their neighbourhood
    (`rings` tet-rings, boundary fixed) scaled to the volume that neighbourhood has now in Y
    instead of the whole ball's. Under a crushed stretch of the surface map the tets around
    are ~1e-3 of their share, so with the global scale J ~ 1e-3 there and the eps floor of the
    untangle is of the same order: it stalls at J ~ -eps, where kernel moves, a lower eps
    and refinement do not help and the rescaled local solve does. A result is kept only when
    fewer tets are inverted. Returns Y and the number of solves kept."""
    kept = 0
    for r in rings:
        bad = tt.signed_volumes(Y, tets) <= 0
        if not bad.any() or bad.sum() > KERNEL_MAX:
            break
        free = _near(tets, bad, r) & ~boundary
        sub = tets[free[tets].any(axis=1)]
        have, rest = tt.signed_volumes(Y, sub).sum(), tt.signed_volumes(X, sub).sum()
        if not free.any() or have <= 0:
            continue
        E = volume.BarrierEnergy(X * np.cbrt(have / rest), sub, free)
        Yn, _ = untangle(E, Y, deadline=deadline)
        if count_inverted(Yn, tets) < bad.sum():
            Y, kept = Yn, kept + 1
    return Y, kept


def _edge_link(tets, a, b):
    """Ring of tets around the edge (a, b) and its link as a closed vertex cycle (None when the
    edge is on the boundary: its link is a path)."""
    ring = np.flatnonzero((tets == a).any(axis=1) & (tets == b).any(axis=1))
    pairs = [[int(v) for v in tets[i] if v != a and v != b] for i in ring]
    cyc, left = list(pairs[0]), pairs[1:]
    while left:
        nxt = [p for p in left if cyc[-1] in p]
        if not nxt:
            return ring, None
        left.remove(nxt[0])
        cyc.append(nxt[0][1] if nxt[0][0] == cyc[-1] else nxt[0][0])
    return ring, (cyc[:-1] if cyc[-1] == cyc[0] else None)


def remove_edges(X, tets, Y, max_tets=KERNEL_MAX, max_ring=7):
    """Edge removal (Shewchuk, "Two discrete optimization algorithms for the topological
    improvement of tetrahedral meshes", 2002) at the few tets left inverted: an interior edge
    (a, b) of an inverted tet is replaced by a fan triangulation of its link polygon, each
    triangle coned to a and to b, when every new tet is positive in the rest mesh X and in Y
    and the new tets fill the old ones' volume in X. The faces on the cluster's outside, and so
    the boundary, are unchanged. For a tet flattened between fixed neighbours (a ring of tets
    all near J = 0 around one edge) no vertex move can help; a flip can. Returns tets, flips."""
    flips = 0
    for _ in range(max_tets):
        bad = np.flatnonzero(tt.signed_volumes(Y, tets) <= 0)
        if bad.size == 0 or bad.size > max_tets:
            break
        best = None
        for t in bad:
            for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
                a, b = int(tets[t, a]), int(tets[t, b])
                ring, cyc = _edge_link(tets, a, b)
                if cyc is None or len(cyc) > max_ring:
                    continue
                k = len(cyc)
                near = tets[np.isin(tets, cyc).any(axis=1)]
                for j in range(k):
                    diag = [cyc[(j + i) % k] for i in range(2, k - 1)]
                    # a diagonal that is already an edge would make a tet twice
                    if any(((near == cyc[j]).any(axis=1) & (near == d).any(axis=1)).any() for d in diag):
                        continue
                    tri = np.array([(cyc[j], cyc[(j + i) % k], cyc[(j + i + 1) % k]) for i in range(1, k - 1)])
                    new = np.concatenate([np.c_[np.full(len(tri), a), tri], np.c_[np.full(len(tri), b), tri]])
                    vx = tt.signed_volumes(X, new)
                    new[vx < 0] = new[vx < 0][:, [1, 0, 2, 3]]
                    vx, vy = tt.signed_volumes(X, new), tt.signed_volumes(Y, new)
                    v_old = tt.signed_volumes(X, tets[ring]).sum()
                    if vx.min() <= 1e-9 * v_old or vy.min() <= 0 or abs(vx.sum() - v_old) > 1e-9 * v_old:
                        continue
                    if best is None or vy.min() > best[0]:
                        best = (vy.min(), ring, new)
        if best is None:
            break
        keep = np.ones(len(tets), bool); keep[best[1]] = False
        tets = np.concatenate([tets[keep], best[2]])
        flips += 1
    return tets, flips


def _flipped(Y, sphere):
    """Boundary triangles flipped on the sphere (none without one)."""
    return np.zeros(0, bool) if sphere is None else _sphere_flips(Y, sphere[2], sphere[0])


def _repair_energy(X, tets, boundary, Y, sphere, slide, free):
    """The repair's energy, the sphere (None: boundary fixed) and the configuration it works
    on (Y, with the centre appended when boundary vertices slide)."""
    if not slide.any():
        return rest_energy(X, tets, boundary, Y, free), None, Y
    c, R, faces = sphere
    E = volume.sliding_energy(X, tets, boundary, Y, slide, R, faces, free)
    return E, volume.Sphere(np.concatenate([slide, [False]]), c, R), np.vstack([Y, c])


def _polish_flat(X, tets, boundary, Y, sphere, slid, polish_iter, min_ratio, deadline):
    """Flip-free polish around the tets flatter than POLISH_BELOW, more while the worst is
    flatter than min_ratio (on a sphere, the boundary vertices near them slide; `slid` grows
    in place). Returns Y and the Newton steps taken."""
    steps = 0
    r = _ratios(X, Y, tets)
    for _ in range(3):
        if sphere is not None:
            slid |= _near(tets, r < min_ratio, 2) & boundary
        E, sph, Yw = _repair_energy(X, tets, boundary, Y, sphere, slid,
                                    _near(tets, r < POLISH_BELOW, LOCAL_RINGS))
        # the loose stop only once the worst tet is fine: the energy of a few flat tets
        # falls slowly while their ratio still climbs
        tol = POLISH_TOL if r.min() >= min_ratio else 1e-6
        Yw, k = volume.polish(E, Yw, sph, iters=polish_iter, tol=tol, deadline=deadline)
        Y = Yw[:X.shape[0]]
        steps += k
        r = _ratios(X, Y, tets)
        if r.min() >= min_ratio or (deadline is not None and time.perf_counter() > deadline):
            break
    return Y, steps


def _untangle_pass(E, Y, eps, sph, n_tets, info, n_slid, deadline, progress):
    """One untangle of the repair; past the deadline, say which pass and how far it got."""
    try:
        return untangle(E, Y, eps=eps, deadline=deadline, progress=progress, sphere=sph,
                        n_tets=n_tets)
    except TimeBudgetExceeded as e:
        raise TimeBudgetExceeded(
            f"{e} in pass {info['passes'] + 1} of the repair ({info['rounds']} rounds, "
            f"{info['newton_steps']} Newton steps before it; {n_slid} boundary vertices "
            "sliding)") from None


def repair_interior(X, tets, boundary, Y, *, sphere=None, deadline=None, progress=None,
                    refinements=2, polish_iter=10, min_ratio=MIN_VOLUME_RATIO):
    """One repair of an interior map with inverted (or near-flat) tets.

    Untangle (core.volume.untangle) with the boundary where Y has it. With sphere=(c, R,
    boundary faces), the boundary is on that sphere: where the untangle stalls, the boundary
    vertices near the tets still inverted slide on the sphere (volume.Sphere, no boundary
    triangle may flip) and it goes on; without, it refines around them (refine_around). After
    each pass that leaves a few inverted, kernel_moves re-centres their free vertices. Then a
    flip-free barrier polish (volume.polish) while any tet's volume ratio is below min_ratio,
    sliding the boundary vertices near the flattest tets when on a sphere: with the boundary
    fixed at a crushed surface map a tet under a triangle of 1e-9 of its area share cannot
    reach 1e-3 of its volume share. Returns X, tets, boundary, Y, info; info["slid_vertices"]
    counts the boundary vertices allowed to slide. Raises TimeBudgetExceeded past `deadline`."""
    t0 = time.perf_counter()
    info = {"method": "untangle the truss map (Garanzha et al. 2021), the boundary sliding on "
                      "the sphere where it stalls (else local refinement), barrier Newton polish"
                      + (" with the boundary sliding near the flattest tets" if sphere else ""),
            "passes": 0, "rounds": 0, "newton_steps": 0, "refinements": 0, "new_vertices": 0,
            "slid_vertices": 0, "untangled": True}
    slid = np.zeros(X.shape[0], bool)
    eps, ring, rings = None, 1, LOCAL_RINGS

    def energy(slide, free):
        return _repair_energy(X, tets, boundary, Y, sphere, slide, free)

    def flipped():
        return _flipped(Y, sphere)

    if flipped().any():                # folds the unfolding left: slide those from the start
        slid[sphere[2][flipped()].ravel()] = True
    while count_inverted(Y, tets) > 0 or flipped().any():
        if sphere is not None and info["rounds"] > 0:
            slid |= _near(tets, tt.signed_volumes(Y, tets) <= 0, 2 * ring) & boundary
            slid[sphere[2][flipped()].ravel()] = True
        # a local solve: only the vertices within `rings` tet-rings of the inverted tets move
        free = _near(tets, tt.signed_volumes(Y, tets) <= 0, rings)
        E, sph, Yw = energy(slid, free)
        Yw, u = _untangle_pass(E, Yw, eps, sph, len(tets), info, int(slid.sum()), deadline, progress)
        info["passes"] += 1
        Y = Yw[:X.shape[0]]
        info["rounds"] += u["rounds"]; info["newton_steps"] += u["newton_steps"]
        info["untangled"] = u["untangled"]
        eps = u["eps"]
        if not u["untangled"]:
            Y, nk = kernel_moves(Y, tets, ~boundary)
            info["kernel_moves"] = info.get("kernel_moves", 0) + nk
            if nk and count_inverted(Y, tets) == 0 and not flipped().any():
                info["untangled"] = True
        if info["untangled"]:
            break
        rings *= 2
        if sphere is not None:
            if sph is not None:
                ring += 1
            if ring > 3:
                break
            continue
        # refinement is for a few over-constrained tets; when many stay inverted the boundary
        # itself leaves them no room
        if info["refinements"] >= refinements or u["inverted"] > max(50, 0.01 * tets.shape[0]):
            break
        X, tets, boundary, Y, nnew = refine_around(X, tets, boundary, Y, ring)
        if nnew == 0:
            break
        # one ring each time: a growing ring multiplies the tet count
        info["refinements"] += 1; info["new_vertices"] += nnew
        slid = np.concatenate([slid, np.zeros(nnew, bool)])
    if not info["untangled"]:        # the last resort, once: a few tets at the eps floor
        Y, info["rescaled_untangles"] = rescaled_untangle(X, tets, boundary, Y, deadline=deadline)
        tets, info["edge_removals"] = remove_edges(X, tets, Y)
        info["untangled"] = bool(count_inverted(Y, tets) == 0 and not flipped().any())
    info["seconds_untangle"] = time.perf_counter() - t0
    if info["untangled"]:
        Y, info["polish_iterations"] = _polish_flat(X, tets, boundary, Y, sphere, slid,
                                                    polish_iter, min_ratio, deadline)
    info["slid_vertices"] = int(slid.sum())
    info["seconds"] = time.perf_counter() - t0
    return X, tets, boundary, Y, info



@dataclass
class InteriorReport:
    """What fixed_interior did. Volume ratios are normalised (1 = uniform scaling)."""
    split_edges: int = 0             # interior edges between two boundary nodes, split
    split_faces: int = 0             # faces split so that no tet has four boundary nodes
    start: str = "springs"           # the start of the repair: spring_map
    inverted_start: int = 0          # tets inverted by the start
    min_volume_ratio_start: float = float("nan")
    repaired: bool = False           # the flip-free repair ran
    repair: dict = field(default_factory=dict)
    refined_vertices: int = 0        # vertices the repair added (local refinement)
    inverted: int = 0                # tets inverted at the end
    min_volume_ratio: float = float("nan")
    p5_volume_ratio: float = float("nan")
    seconds: dict = field(default_factory=dict)

    @property
    def valid(self):
        return self.inverted == 0

    def as_dict(self):
        return dict(asdict(self), valid=self.valid)


@dataclass
class Interior:
    """A tet mesh and its map with the boundary fixed. Input nodes come first (same indices),
    split and refinement nodes are appended; boundary nodes sit exactly at their targets."""
    vertices: np.ndarray      # (n,3) rest positions
    tets: np.ndarray          # (t,4) positively oriented in `vertices` and in `ball`
    boundary: np.ndarray      # (n,) bool, the fixed nodes
    ball: np.ndarray          # (n,3) mapped positions
    parent: np.ndarray        # (t,) the input tet each tet lies in
    n_split: int              # input tets that were split
    report: InteriorReport


def _needs_repair(X, Y, tets):
    return count_inverted(Y, tets) > 0 or _ratios(X, Y, tets).min() < MIN_VOLUME_RATIO


_REGULAR = np.array([[1.0, 0.5, 0.5], [0.0, np.sqrt(3) / 2, np.sqrt(3) / 6],
                     [0.0, 0.0, np.sqrt(2.0 / 3.0)]])          # columns: a regular tet's edges


def regular_energy(tets, free, Y):
    """Barrier energy whose rest tets are all regular, of equal volume, filling the volume Y's
    boundary encloses. With the boundary fixed far from the input's shape (a solid on the
    ball), a reference of the input's own tets makes the untangling stall with a few tets left
    inverted; this one does not carry the input's shape into the map."""
    vol = tt.signed_volumes(Y, tets).sum() / len(tets)
    s = np.cbrt(vol / (np.linalg.det(_REGULAR) / 6.0))
    return volume.BarrierEnergy(None, tets, free, Dm=np.broadcast_to(s * _REGULAR, (len(tets), 3, 3)))


def smoothed_volumes(Y, tets, rounds=SMOOTH_ROUNDS):
    """Per-tet volumes of Y (inverted ones counted as 0) averaged `rounds` times over the tets
    at each vertex and back: the sizes a valid map near Y may give its tets, smooth across the
    bad ones."""
    n = int(tets.max()) + 1
    v = np.maximum(tt.signed_volumes(Y, tets), 0.0)
    at = np.maximum(np.bincount(tets.ravel(), minlength=n), 1)
    for _ in range(rounds):
        v = (np.bincount(tets.ravel(), np.repeat(v, 4), minlength=n) / at)[tets].mean(axis=1)
    return v


def local_regular_energy(tets, free, Y, volumes):
    """Barrier energy of the tets in `tets` whose rest shapes are regular tets, each of the
    geometric mean of its given volume (smoothed_volumes) and the tets' mean volume in Y. One
    common size (regular_energy) makes the whole neighbourhood change its sizes and needs many
    steps; the local sizes alone leave a few tets far smaller than their place, whose large
    inversion keeps the untangling's eps high while others fold."""
    mean = tt.signed_volumes(Y, tets).sum() / len(tets)
    volumes = np.sqrt(np.maximum(volumes, 1e-300) * max(mean, 1e-300))
    s = np.cbrt(volumes / (np.linalg.det(_REGULAR) / 6.0))
    return volume.BarrierEnergy(None, tets, free, Dm=s[:, None, None] * _REGULAR[None])


def spring_map(X, tets, boundary, targets):
    """Interior positions with every tet edge a zero-rest-length spring of stiffness 1/l (l its
    rest length) and the boundary at `targets`: a discrete harmonic map, one sparse Cholesky
    factorisation and three solves. The paper's truss bars resist stretch only along their rest
    direction, a linearisation about the rest shape that turns the large rotations of a sphere
    map into spurious stretch (most tets of a long-limbed shape invert); isotropic springs
    into a convex target invert few.

    Parameters
    ----------
    X : (n,3) rest positions; tets : (t,4); boundary : (n,) bool, the fixed nodes.
    targets : (b,3) their positions, in the order of np.flatnonzero(boundary).

    Returns
    -------
    Y : (n,3), the boundary nodes exactly at `targets`.
    """
    import scipy.sparse as sp
    from .linalg import spd_solver
    E = tt.edges_of(tets)
    w = 1.0 / np.linalg.norm(X[E[:, 0]] - X[E[:, 1]], axis=1)
    n = X.shape[0]
    W = sp.coo_matrix((np.r_[w, w], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                      shape=(n, n)).tocsr()
    L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    free = ~boundary
    Y = np.empty((n, 3))
    Y[boundary] = targets
    if free.any():
        Y[free] = spd_solver(L[free][:, free])(-(L[free][:, boundary] @ targets))
    return Y


def _local_pass(X, tets, boundary, Y, rings, deadline, progress):
    """Untangle, then polish while a tet is flatter than MIN_VOLUME_RATIO, only the free nodes
    within `rings` tet-rings of the tets flatter than LOCAL_BELOW, against regular rest tets
    of the sizes Y has there (local_regular_energy). Returns Y and the pass's counts."""
    free = _near(tets, _ratios(X, Y, tets) < LOCAL_BELOW, rings) & ~boundary
    sel = free[tets].any(axis=1)
    E = local_regular_energy(tets[sel], free, Y, smoothed_volumes(Y, tets)[sel])
    Y, u = untangle(E, Y, deadline=deadline, progress=progress, stall=10)
    polish_steps = 0
    if u["untangled"] and _ratios(X, Y, tets).min() < MIN_VOLUME_RATIO:
        Y, polish_steps = volume.polish(
            E, Y, None, iters=20, tol=1e-4, deadline=deadline,
            until=lambda Z: _ratios(X, Z, tets).min() >= 2.0 * MIN_VOLUME_RATIO)
    return Y, {"rings": rings, "free": int(free.sum()), "tets": int(sel.sum()),
               "newton_steps": u["newton_steps"], "polish_steps": polish_steps}


def local_repair(X, tets, boundary, Y, *, deadline=None, progress=None):
    """Make the few inverted or flat tets a good start leaves valid by local solves
    (_local_pass) over growing neighbourhoods, PASS_RINGS; a pass is kept only if it leaves
    fewer tets inverted, or as many and a larger minimum volume ratio. Boundary nodes never
    move.

    Returns
    -------
    Y : (n,3); info : dict with the passes tried and the Newton steps.
    """
    info = {"method": "local untangling (Garanzha et al. 2021) and barrier polish near the "
                      "flat tets, regular rest tets of the local size", "passes": [], "newton_steps": 0,
            "polish_steps": 0}
    for rings in PASS_RINGS:
        if not _needs_repair(X, Y, tets):
            break
        Yn, p = _local_pass(X, tets, boundary, Y, rings, deadline, progress)
        info["passes"].append(p)
        info["newton_steps"] += p["newton_steps"]
        info["polish_steps"] += p["polish_steps"]
        if _badness(X, Yn, tets) < _badness(X, Y, tets):
            Y = Yn
    return Y, info


def _regular_repair(X, tets, boundary, Y, deadline, progress):
    """Untangle (volume.untangle) with regular_energy over every free vertex, the boundary
    fixed; then, while a tet is flatter than MIN_VOLUME_RATIO of the regular share, a
    flip-free polish of the same energy. Returns Y and the untangle's info."""
    E = regular_energy(tets, ~boundary, Y)
    Y, info = untangle(E, Y, deadline=deadline, progress=progress, stall=10)
    info["polish_steps"] = 0
    if info["untangled"] and _ratios(X, Y, tets).min() < MIN_VOLUME_RATIO:
        Y, info["polish_steps"] = volume.polish(E, Y, None, iters=20, tol=1e-4, deadline=deadline)
    return Y, info


def _repair(X, tets, boundary, Y, deadline, progress, cramped=None):
    """local_repair; where it leaves tets bad, the untangling over every free node
    (_regular_repair), then local fresh starts with the boundary links near the bad tets split
    (refine_links), else the cramped tets near them refined (refine_cramped) and, for the few
    left, repair_interior. Returns X, tets, boundary, Y (refined where a stage refined) and
    the repair's info."""
    Y, info = _local_then_global(X, tets, boundary, Y, deadline, progress)
    # the links of a few stuck tets; around many, the split and restart only add inversions
    if _needs_repair(X, Y, tets) and (_ratios(X, Y, tets) < LOCAL_BELOW).sum() <= KERNEL_MAX:
        Xr, tr, br, Yr, info["links"] = refine_links(X, tets, boundary, Y, deadline=deadline,
                                                     progress=progress)
        if _badness(Xr, Yr, tr) < _badness(X, Y, tets):
            X, tets, boundary, Y, cramped = Xr, tr, br, Yr, None
    if _needs_repair(X, Y, tets) and cramped is not None and cramped.any():
        Xr, tr, br, Yr, info["cramped"] = refine_cramped(X, tets, boundary, Y, cramped,
                                                         deadline=deadline, progress=progress)
        if _badness(Xr, Yr, tr) < _badness(X, Y, tets):
            X, tets, boundary, Y = Xr, tr, br, Yr
    # the last resort is for a few tets; where many are left it only spends the budget
    if _needs_repair(X, Y, tets) and count_inverted(Y, tets) <= max(50, 0.005 * len(tets)):
        last = repair_interior(X, tets, boundary, Y, deadline=deadline, progress=progress)
        info["last_resort"] = last[4]
        if _badness(last[0], last[3], last[1]) < _badness(X, Y, tets):
            X, tets, boundary, Y = last[:4]
    return X, tets, boundary, Y, info


def _local_then_global(X, tets, boundary, Y, deadline, progress):
    """local_repair, then, where it leaves tets bad, _regular_repair (kept if it is better)."""
    Y, info = local_repair(X, tets, boundary, Y, deadline=deadline, progress=progress)
    if _needs_repair(X, Y, tets):
        Yg, info["global"] = _regular_repair(X, tets, boundary, Y, deadline, progress)
        Y = Yg if _badness(X, Yg, tets) < _badness(X, Y, tets) else Y
    return Y, info


CRAMPED_BELOW = 0.05    # an input tet with four boundary corners flatter than this is cramped
CRAMPED_RINGS = 1       # refine_cramped refines the cramped tets this many rings around the bad
LINK_RINGS = 1          # refine_links splits the boundary links of the free nodes this near
RESTART_RINGS = (2, 8)  # after such a split the springs place the free nodes this near again


def cramped_tets(X, tets, boundary, Y):
    """Input tets whose four corners are boundary nodes and whose corners' tet in Y is
    inverted or flatter than CRAMPED_BELOW of the volume share: split_fixed gave them free
    nodes only at their edge midpoints, and their sub-tets must bend around the fixed corners
    (a sliver under a flat stretch of surface, its corners on the sphere in another order)."""
    r = _ratios(X, Y, tets)
    return boundary[tets].all(axis=1) & (r < CRAMPED_BELOW)


def refine_cramped(X, tets, boundary, Y, cramped, *, rings=CRAMPED_RINGS, deadline=None,
                   progress=None):
    """Refine the sub-tets of cramped input tets (mask `cramped`, cramped_tets) within `rings`
    of the tets still bad: split their edges with a free end at the midpoint, which gives the
    fixed corners more free nodes to bend around; then _restart. Returns X, tets, boundary, Y
    and the counts."""
    bad = _ratios(X, Y, tets) < LOCAL_BELOW
    sel = cramped & _near(tets, bad, rings)[tets].any(axis=1)
    E = tt.edges_of(tets[sel])
    E = E[~(boundary[E[:, 0]] & boundary[E[:, 1]])]
    return _restart(X, tets, boundary, Y, E, deadline, progress)


def refine_links(X, tets, boundary, Y, *, rings=LINK_RINGS, deadline=None, progress=None):
    """Split every edge between a boundary node and a free node within `rings` tet-rings of
    the tets still bad, then _restart. A free node under many boundary faces (a Steiner point
    coning a flat stretch of surface) must see them all from one point, which the sphere map
    may leave no room for; the midpoints give each face an apex of its own. Returns X, tets,
    boundary, Y and the counts."""
    free = _near(tets, _ratios(X, Y, tets) < LOCAL_BELOW, rings) & ~boundary
    E = tt.edges_of(tets[free[tets].any(axis=1)])
    E = E[(free[E[:, 0]] & boundary[E[:, 1]]) | (free[E[:, 1]] & boundary[E[:, 0]])]
    best = None
    for r in RESTART_RINGS:     # a wider restart where the narrow one leaves tets bad
        out = _restart(X, tets, boundary, Y, E, deadline, progress, r)
        if best is None or _badness(out[0], out[3], out[1]) < _badness(best[0], best[3], best[1]):
            best = out
        if not _needs_repair(best[0], best[3], best[1]):
            break
    return best


def _restart(X, tets, boundary, Y, edges, deadline, progress, rings=RESTART_RINGS[0]):
    """Split `edges` at their midpoints, give the free nodes within `rings` of the tets bad
    after it fresh spring positions (spring_map with everything else held: a map left by an
    untangling that stalled keeps its trap after the split) and local_repair. Returns X,
    tets, boundary, Y and the counts."""
    tets, ends, _ = tt.split_edges(tets, X.shape[0], edges)
    X = np.vstack([X, 0.5 * (X[ends[:, 0]] + X[ends[:, 1]])])
    Y = np.vstack([Y, 0.5 * (Y[ends[:, 0]] + Y[ends[:, 1]])])
    boundary = np.concatenate([boundary, np.zeros(len(ends), bool)])
    held = ~(_near(tets, _ratios(X, Y, tets) < LOCAL_BELOW, rings) & ~boundary)
    Y = spring_map(X, tets, held, Y[held])
    info = {"new_vertices": int(len(ends)), "respring": int((~held).sum()),
            "inverted_start": count_inverted(Y, tets)}
    Y, info["repair"] = local_repair(X, tets, boundary, Y, deadline=deadline, progress=progress)
    return X, tets, boundary, Y, info


def _badness(X, Y, tets):
    """What a repair must lower: the inverted count, then minus the minimum volume ratio."""
    return count_inverted(Y, tets), -float(_ratios(X, Y, tets).min())


def _parents(X_in, tets_in, X, tets):
    """Parents of the tets after a repair that refined or flipped some: the input tet holding
    each one's centroid (every sub-tet lies in its parent)."""
    from .queries import TetLocator
    t, _ = TetLocator(X_in, tets_in).locate(X[tets].mean(axis=1))
    return t


def fixed_interior(X, tets, boundary, targets, *, progress=None, deadline=None):
    """Map the interior of a tet mesh with its boundary nodes fixed at `targets` (the paper's
    Dirichlet condition): split what cannot be valid with a fixed boundary (tetrahedra.
    split_fixed), the springs (spring_map), then, if needed, the flip-free repair with the
    boundary fixed (local_repair, then wider). Boundary nodes are never moved.

    Parameters
    ----------
    X : (n,3) rest positions of the nodes.
    tets : (t,4) tets, positively oriented in X.
    boundary : (n,) bool, the nodes to hold fixed (typically those on boundary faces).
    targets : (b,3) their positions, in the order of np.flatnonzero(boundary).
    progress : callable(stage, fraction), optional.
    deadline : time.perf_counter() value, optional; past it TimeBudgetExceeded.

    Returns
    -------
    Interior
    """
    X = np.asarray(X, np.float64)
    tets = np.asarray(tets, np.int64)
    boundary = np.asarray(boundary, bool)
    targets = np.asarray(targets, np.float64)
    if targets.shape != (int(boundary.sum()), 3):
        raise ValueError(f"targets must be ({int(boundary.sum())}, 3), one per boundary node; "
                         f"got {targets.shape}")
    rep = InteriorReport()
    t0 = time.perf_counter()
    s = tt.split_fixed(X, tets, boundary)
    rep.split_edges, rep.split_faces = s.edges, s.faces
    rep.seconds["split"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if progress:
        progress("start", 0.0)
    Xs, ts, bs = s.X, s.tets, s.boundary
    Y = spring_map(Xs, ts, bs, targets)
    rep.seconds["start"] = time.perf_counter() - t0
    rep.inverted_start = count_inverted(Y, ts)
    rep.min_volume_ratio_start = float(_ratios(Xs, Y, ts).min())
    parent = s.parent
    if _needs_repair(Xs, Y, ts):
        t0 = time.perf_counter()
        if progress:
            progress("repair", 0.0)
        n_before = Xs.shape[0]
        cramped = cramped_tets(X, tets, boundary, Y[:X.shape[0]])[s.parent]
        Xs, ts, bs, Y, rep.repair = _repair(Xs, ts, bs, Y, deadline, progress, cramped)
        rep.repaired = True
        rep.refined_vertices = Xs.shape[0] - n_before
        parent = _parents(X, tets, Xs, ts) if (
            ts.shape[0] != s.tets.shape[0] or not np.array_equal(ts, s.tets)) else parent
        rep.seconds["repair"] = time.perf_counter() - t0
    rep.inverted = count_inverted(Y, ts)
    rep.min_volume_ratio, rep.p5_volume_ratio = volume_ratio_stats(Xs, Y, ts)
    n_split = int(np.count_nonzero(np.bincount(parent, minlength=len(tets)) > 1))
    return Interior(vertices=Xs, tets=ts, boundary=bs, ball=Y, parent=parent, n_split=n_split,
                    report=rep)
