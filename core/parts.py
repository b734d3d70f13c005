"""Everyday meshes onto spheres: open surfaces, several parts, sheets that touch at a vertex.

The boundary map of the paper (Sec. 2, `map_surface`) needs one closed genus-0 surface. Most
meshes are not that, so `map_parts` takes them apart first:
1. weld exactly coincident vertices on boundary edges (as the mesh check does), then split every
   vertex where separate sheets touch (one vertex per triangle fan);
2. split into edge-connected parts;
3. close each hole of a part with a cap: a fan from the rim to one new vertex over the rim's
   centroid, lifted a little along the rim's vector area, so every cap triangle has a rest shape
   from the rim's own geometry and the capped part is a closed 2-manifold (genus 0 if the part
   has no handle);
4. map each capped part with `map_surface` onto its own sphere (centre at the part's area
   centroid, 4 pi r^2 = area_ratio times the capped area) and drop the caps again: a cap is an
   honest hole on the sphere, and the part's own triangles stay fold-free and disjoint there.
The atlas puts each part's phi-theta atlas in its own square tile of [0, 1]^2, tiles sized by
area. A part of genus > 0 and a non-orientable part are refused by name; nothing is mapped.
"""
from dataclasses import dataclass, field, replace
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .mesh import (MeshError, _vertex_fans, edge_table, unique_rows, validate_arrays,
                   weld_coincident, zero_area)
from .quality import solid_angles, sphere_quality
from .queries import winding_number
from .surface import SurfaceMap, map_surface

CAP_LIFT = 0.1       # a cap's apex above the rim's centroid, in mean rim radii
TILE_GAP = 0.02      # the empty margin round each tile's atlas, as a share of the tile's side


@dataclass
class Part:
    """One connected part of the input on its own sphere."""
    vertex_ids: np.ndarray     # (k,) input vertices used by the part's triangles, ascending
    triangle_ids: np.ndarray   # (t,) input triangles of the part, ascending
    center: np.ndarray         # (3,) centre of its sphere: the area centroid of its own triangles
    radius: float              # 4 pi r^2 = area_ratio * area of the capped part
    holes_closed: int          # boundary loops capped before mapping
    surface: SurfaceMap        # the capped part's map: rows < t of its triangles are the part's own
    sphere: np.ndarray         # (k,3) position of each vertex_ids on the sphere
    tile: np.ndarray           # (4,) u0, v0, side of the square tile and the atlas scale in it
    report: dict = field(default_factory=dict)


@dataclass
class PartsMap:
    """`map_parts`'s result: every input vertex on its part's sphere, one tiled atlas."""
    vertices: np.ndarray       # (n,3) the input vertices
    triangles: np.ndarray      # (m,3) the input triangles, each oriented outward on its sphere
    sphere: np.ndarray         # (n,3) image of every input vertex (a loose vertex stays put)
    uv: np.ndarray             # (m,3,2) atlas per corner of `triangles`, in [0, 1]
    part_of_triangle: np.ndarray   # (m,) index into `parts`
    parts: list
    seam_edges: np.ndarray     # (k,2) input vertex pairs: every part's path and every hole rim
    poles: np.ndarray          # (p,2) input vertex of each part's south and north pole (-1: a cap)
    report: dict = field(default_factory=dict)
    working: "_Working" = None     # the welded, split vertices the parts are made of

    def as_surface(self):
        """The map as one SurfaceMap over the input's triangles, for writers that take one:
        with one part, that part's map itself (its cap triangles follow the input's); with
        several, the input's triangles on their spheres (no caps), labels and atlas tiles of
        every part, centre, radius, poles and path of the largest part. `vertex_map` takes
        input vertices to the map's vertices."""
        w = self.working
        if len(self.parts) == 1 and w.part[w.vertex_map].min() == 0:
            p = self.parts[0]
            vm = p.surface.vertex_map[w.local[w.vertex_map]]
            # the totals are the part's own triangles'; the stages' times are its map's
            rep = dict(p.surface.report, **self.report)
            rep["seconds"] = p.surface.report["seconds"]
            return replace(p.surface, vertex_map=vm, uv=p.surface.uv.copy(), report=rep)
        return _joined_surface(self)

    def surface_corners(self):
        """(m,3) vertex of `as_surface()` at every corner of the input's triangles, in the
        input's corner order. Unlike its vertex_map, this holds where a vertex was split (sheets
        touching at a vertex): each sheet's corners name that sheet's own copy."""
        w = self.working
        if len(self.parts) == 1 and w.part[w.vertex_map].min() == 0:
            return self.parts[0].surface.vertex_map[w.local[w.T]]
        return w.T.copy()

    def triangle_tiles(self):
        """(m,2) u origin and u period of every input triangle's atlas: its part's tile (the
        atlas's seam jumps by the period in u)."""
        out = np.zeros((len(self.triangles), 2))
        for p in self.parts:
            u0, _, side, scale = p.tile
            out[p.triangle_ids] = u0 + (side - scale) / 2, scale
        return out


@dataclass
class _Working:
    """The welded and split vertices: rep[w] the input vertex of working vertex w, T the input's
    triangles on them, vertex_map the working vertex of each input vertex (a loose vertex has its
    own, in no part), part (-1: none) and local (the index in its part's capped mesh) of each."""
    rep: np.ndarray
    T: np.ndarray
    vertex_map: np.ndarray
    part: np.ndarray = None
    local: np.ndarray = None


def _weld(V, T):
    """Weld exactly coincident boundary vertices, except where that would put three or more
    triangles on an edge or collapse a triangle (those stay apart, so splitting resolves them).
    Returns (T on the welded vertices, input -> welded vertex map, number welded)."""
    e, _, c, _ = edge_table(T)
    on_b = np.zeros(len(V), dtype=bool)
    on_b[e[c == 1].ravel()] = True
    for _ in range(4):
        _, Tw, nw, vmap = weld_coincident(V, T, on_b)
        if nw == 0:
            return T, np.arange(len(V)), 0
        bad = np.zeros(len(V), dtype=bool)
        rep = (Tw[:, 0] == Tw[:, 1]) | (Tw[:, 1] == Tw[:, 2]) | (Tw[:, 0] == Tw[:, 2])
        bad[T[rep].ravel()] = True
        _, tew, cw, _ = edge_table(Tw)
        if (cw > 2).any():
            hit = (cw > 2)[tew].any(axis=1)
            bad[T[hit].ravel()] = True
        bad &= on_b
        if not bad.any():
            return Tw, vmap, nw
        on_b &= ~bad
    return T, np.arange(len(V)), 0


def _split_fans(n, T):
    """One vertex per triangle fan: a vertex where separate sheets touch becomes one vertex per
    sheet (its first fan keeps the index, the others get n, n+1, ...). Returns (T, source vertex
    of each vertex, number split off)."""
    _, tri_edge, _, _ = edge_table(T)
    lab, fan_vertex = _vertex_fans(n, T, tri_edge)
    k = len(fan_vertex)
    if k == len(np.unique(T)):
        return T, np.arange(n), 0
    o = np.argsort(fan_vertex, kind="stable")
    fv = fan_vertex[o]
    extra = o[np.r_[False, fv[1:] == fv[:-1]]]
    target = fan_vertex.copy()
    target[extra] = n + np.arange(extra.size)
    src = np.r_[np.arange(n), fan_vertex[extra]]
    return target[lab].reshape(-1, 3), src, int(extra.size)


def _working_mesh(V, T):
    """(_Working, report) after the weld and the split; refuses duplicate faces and edges of
    three or more triangles the weld did not make."""
    st = np.sort(T, axis=1)
    _, cnt = unique_rows(st, return_counts=True)
    if (cnt > 1).any():
        raise MeshError(f"non-manifold: {int((cnt > 1).sum())} duplicate faces (the same three "
                        "vertices twice); delete the duplicates")
    Tw, vmap, nw = _weld(V, T)
    edges, _, counts, _ = edge_table(Tw)
    if (counts > 2).any():
        bad = edges[counts > 2]
        inv = np.full(int(vmap.max()) + 1, -1); inv[vmap[::-1]] = np.arange(len(vmap))[::-1]
        ex = tuple(int(x) for x in inv[bad[0]])
        raise MeshError(f"non-manifold: {len(bad)} edges are shared by more than two triangles "
                        f"(e.g. edge {ex}); splitting at vertices cannot separate them: split "
                        "those faces off or delete the extra faces")
    nwv = int(vmap.max()) + 1
    Ts, src, nsplit = _split_fans(nwv, Tw)
    first = np.full(nwv, len(V)); np.minimum.at(first, vmap, np.arange(len(V)))
    used = np.zeros(len(V), dtype=bool); used[T.ravel()] = True
    loose = np.flatnonzero(~used)
    # a loose vertex is a working vertex of no part: it keeps its place
    rep = np.r_[first[src], loose]
    vm = vmap.copy()
    vm[loose] = len(src) + np.arange(loose.size)
    rpt = {"welded_vertices": int(nw), "split_vertices": int(nsplit),
           "loose_vertices": int((~used).sum())}
    return _Working(rep=rep, T=Ts, vertex_map=vm), rpt


def _orient(T, n):
    """Consistent orientation of a connected mesh whose edges have one or two triangles:
    (T, number flipped), or None if it is not orientable. Triangle 0 keeps its orientation."""
    m = len(T)
    edges, tri_edge, counts, he = edge_table(T)
    e = tri_edge.ravel()
    o = np.argsort(e, kind="stable")
    pair = np.flatnonzero(e[o[1:]] == e[o[:-1]])
    h1, h2 = o[pair], o[pair + 1]
    fwd = he[:, 0] < he[:, 1]
    same = (fwd[h1] == fwd[h2]).astype(np.int64)
    if not same.any():
        return T.copy(), 0
    t1, t2 = h1 // 3, h2 // 3
    r = np.concatenate([2 * t1, 2 * t1 + 1])
    c = np.concatenate([2 * t2 + same, 2 * t2 + 1 - same])
    A = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(2 * m, 2 * m))
    _, lab = connected_components(A, directed=False)
    if (lab[0::2] == lab[1::2]).any():
        return None
    flip = lab[0::2] != lab[0]
    T = T.copy()
    T[flip] = T[flip][:, ::-1]
    return T, int(flip.sum())


@dataclass
class _PartMesh:
    """A part ready for map_surface: the capped mesh (V, T), own triangles first."""
    triangle_ids: np.ndarray   # (t,) input triangles
    verts: np.ndarray          # (k,) working vertices, ascending: local vertex i is verts[i]
    V: np.ndarray              # (k + holes, 3) the part's vertices, then one apex per cap
    T: np.ndarray              # (t + cap triangles, 3) local
    T_raw: np.ndarray          # (t,3) the own triangles as given, local
    holes: int
    rim: np.ndarray            # (r,2) local rim edges


def _part_meshes(V, W):
    """The parts of the working mesh W, each checked (orientable, genus 0 once capped) and
    capped. Refuses the first bad part by name, before anything is mapped."""
    n_w = len(W.rep)
    e, tri_edge, counts, _ = edge_table(W.T)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_w, n_w))
    _, lab = connected_components(A, directed=False)
    tri_lab = lab[W.T[:, 0]]
    # parts in the order of their first triangle
    _, first = np.unique(tri_lab, return_index=True)
    order = tri_lab[np.sort(first)]
    rank = np.empty(lab.max() + 1, dtype=np.int64); rank[order] = np.arange(order.size)
    tri_part = rank[tri_lab]
    by_part = np.argsort(tri_part, kind="stable")
    bounds = np.searchsorted(tri_part[by_part], np.arange(order.size + 1))
    out = []
    for i in range(order.size):
        tris = by_part[bounds[i]:bounds[i + 1]]
        out.append(_cap_part(V, W, tris, i))
    return out, tri_part


def _cap_part(V, W, tris, i):
    """Part i (input triangles `tris` of the working mesh W) checked and, if open, capped and
    oriented outward; a closed part keeps its triangles as given (map_surface orients them)."""
    Tp = W.T[tris]
    verts, T_loc = np.unique(Tp, return_inverse=True)
    T_loc = T_loc.reshape(-1, 3)
    k = len(verts)
    edges, _, counts, _ = edge_table(T_loc)
    name = _part_name(i, V[W.rep[verts]], len(tris))
    nb = counts == 1
    b = edges[nb]
    holes = 0
    if b.size:
        Ab = sp.coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(k, k))
        _, blab = connected_components(Ab, directed=False)
        holes = np.unique(blab[b[:, 0]]).size
    oriented = _orient(T_loc, k)
    if oriented is None:
        raise MeshError(f"{name} is not orientable (like a Moebius strip): its triangles cannot be "
                        "oriented consistently, so it has no outside to map")
    chi = k - len(edges) + len(tris) + holes
    if chi != 2:
        g = (2 - chi) / 2
        gs = f"{int(g)}" if g == int(g) else f"{g}"
        closed = (f" once its {holes} hole{'s are' if holes != 1 else ' is'} closed"
                  if holes else "")
        raise MeshError(
            f"{name} has genus {gs} (Euler characteristic {chi}{closed}), needs genus 0: a sphere "
            f"map cannot hold a handle. Cut each handle open (delete a ring of faces round it; "
            f"the hole is then capped) or delete the part")
    Vp = V[W.rep[verts]]
    if zero_area(Vp, T_loc, float(np.ptp(V, axis=0).max())).all():
        raise MeshError(f"{name} has no area: all its triangles are degenerate (zero area); "
                        "delete it (Mesh > Clean Up > Degenerate Dissolve)")
    if holes == 0:
        return _PartMesh(tris, verts, Vp, T_loc, T_loc, 0, np.zeros((0, 2), dtype=np.int64))
    To = oriented[0]
    Vc, Tc = _caps(Vp, To)
    if _signed_volume(np.vstack([Vp, Vc]), np.vstack([To, Tc])) < 0:
        # inward: turned round first, so the caps bulge outward (the interior's solid)
        To = To[:, ::-1].copy()
        Vc, Tc = _caps(Vp, To)
    return _PartMesh(tris, verts, np.vstack([Vp, Vc]), np.vstack([To, Tc]), T_loc, holes, b)


def _part_name(i, Vp, t):
    """How a message names part i (its vertices Vp, t triangles): counts and where it is (the
    centre of its bounding box), so the part can be found in a mesh of many."""
    c = (Vp.min(axis=0) + Vp.max(axis=0)) / 2
    at = ", ".join(f"{x + 0.0:.4g}" for x in np.round(c, 6))
    return f"part {i} ({len(Vp)} vertices, {t} triangles, around ({at}))"


def _signed_volume(V, T):
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _caps(V, T):
    """One cap per boundary loop of the oriented T: apex vertices (h,3) and cap triangles (b, a,
    apex) for every boundary half-edge a -> b. The apex sits over the rim's length-weighted
    centroid, CAP_LIFT mean rim radii along the cap's vector area, so no cap triangle is flat."""
    k = len(V)
    _, tri_edge, counts, he = edge_table(T)
    hb = he[counts[tri_edge.ravel()] == 1]
    Ab = sp.coo_matrix((np.ones(len(hb)), (hb[:, 0], hb[:, 1])), shape=(k, k))
    _, blab = connected_components(Ab, directed=False)
    _, loop = np.unique(blab[hb[:, 0]], return_inverse=True)
    h = int(loop.max()) + 1
    a, b = V[hb[:, 0]], V[hb[:, 1]]
    w = np.linalg.norm(b - a, axis=1)
    wsum = np.maximum(np.bincount(loop, w, h), 1e-300)
    mid = w[:, None] * (a + b) / 2
    cen = np.stack([np.bincount(loop, mid[:, j], h) for j in range(3)], 1) / wsum[:, None]
    rel_a, rel_b = a - cen[loop], b - cen[loop]
    va = 0.5 * np.cross(rel_b, rel_a)
    area = np.stack([np.bincount(loop, va[:, j], h) for j in range(3)], 1)
    rad = np.bincount(loop, np.linalg.norm(rel_a, axis=1), h) / np.bincount(loop, minlength=h)
    nrm = np.linalg.norm(area, axis=1)
    unit = np.where(nrm[:, None] > 0, area / np.maximum(nrm, 1e-300)[:, None], 0.0)
    apex = cen + CAP_LIFT * rad[:, None] * unit
    Tc = np.stack([hb[:, 1], hb[:, 0], k + loop], axis=1)
    return apex, Tc


def map_parts(vertices, triangles, *, poles=None, progress=None, **options):
    """Map every connected part of a triangle mesh onto its own sphere, holes capped.

    Parameters
    ----------
    vertices : (n, 3) array_like of float
    triangles : (m, 3) array_like of int
        Any orientation; open parts, several parts, loose vertices and sheets touching at a
        vertex are fine. Each part must be orientable and of genus 0 once its holes are capped.
    poles : (south, north) input vertex indices, optional
        Poles of the part that holds both; the other parts choose their own.
    progress : callable(stage, fraction), optional
        Stages are prefixed with "part i/p: ".
    **options
        Passed to `map_surface` for every part (axis, cap_layers, area_ratio, material, relax,
        relax_time (per part), relax_area).

    Returns
    -------
    PartsMap
        sphere (n,3) for every input vertex, uv (m,3,2) tiled atlas, parts, seam_edges, report.

    Raises
    ------
    MeshError
        Bad arrays (NaN, indices out of range, ...), duplicate faces, edges of three or more
        triangles, a part that is not orientable or of genus > 0 (named, with its genus).
    """
    V, T = validate_arrays(vertices, triangles)
    if not float(np.ptp(V, axis=0).max()) > 0:
        raise MeshError("all vertices coincide: the mesh has zero extent")
    W, rpt = _working_mesh(V, T)
    pms, tri_part = _part_meshes(V, W)
    W.part = np.full(len(W.rep), -1); W.local = np.full(len(W.rep), -1)
    for i, pm in enumerate(pms):
        W.part[pm.verts], W.local[pm.verts] = i, np.arange(len(pm.verts))
    part_poles = _poles_per_part(poles, W, len(pms), len(V))
    maps = []
    # overall progress: the parts' shares of the triangles
    share = np.cumsum([0] + [len(pm.T) for pm in pms]) / sum(len(pm.T) for pm in pms)
    for i, pm in enumerate(pms):
        pr = None if progress is None else (
            lambda s, f, i=i: progress(f"part {i + 1}/{len(pms)}: {s}",
                                       share[i] + (share[i + 1] - share[i]) * f))
        try:
            sm = map_surface(pm.V, pm.T, poles=part_poles[i], progress=pr, **options)
        except MeshError as e:
            raise MeshError(f"{_part_name(i, pm.V[:len(pm.verts)], len(pm.triangle_ids))}: "
                            f"{e}") from None
        maps.append(_own_centre(sm, pm))
    return _assemble(V, T, W, pms, maps, tri_part, rpt)


def _poles_per_part(poles, W, count, n):
    """The user's poles (input vertex ids) as local ids of the part that holds both."""
    out = [None] * count
    if poles is None:
        return out
    try:
        s, t = (int(p) for p in poles)
    except (TypeError, ValueError):
        raise MeshError(f"poles must be a pair of vertex indices, got {poles!r}") from None
    if not (0 <= s < n and 0 <= t < n) or s == t:
        raise MeshError(f"poles must be two different vertex indices in 0..{n - 1}, got {poles!r}")
    ws, wt = W.vertex_map[s], W.vertex_map[t]
    if W.part[ws] < 0 or W.part[ws] != W.part[wt]:
        raise MeshError(f"poles {poles!r} are not in one part (parts {W.part[ws]} and "
                        f"{W.part[wt]}; -1: a loose vertex); pick both in the part they orient")
    out[W.part[ws]] = (int(W.local[ws]), int(W.local[wt]))
    return out


def _own_centre(sm, pm):
    """A capped part's sphere centred at its own triangles' area centroid (a closed part's map
    is left exactly as map_surface made it: that is its area centroid already)."""
    if pm.holes == 0:
        return sm
    t = len(pm.triangle_ids)
    a, b, c = (sm.vertices[sm.triangles[:t, j]] for j in range(3))
    w = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    centre = (((a + b + c) / 3) * w[:, None]).sum(axis=0) / w.sum()
    return replace(sm, sphere=sm.sphere - sm.center + centre, center=centre)


def _assemble(V, T, W, pms, maps, tri_part, rpt):
    """The PartsMap of the mapped parts: positions, oriented triangles, tiled atlas, seams."""
    P = V[W.rep].copy()                     # loose vertices keep their place
    T_out, uv = T.copy(), np.zeros((len(T), 3, 2))
    tiles = pack_tiles(np.array([_own_area(sm, len(pm.triangle_ids)) for sm, pm in zip(maps, pms)]))
    seams, parts = [], []
    for i, (pm, sm) in enumerate(zip(pms, maps)):
        t, k = len(pm.triangle_ids), len(pm.verts)
        P[pm.verts] = sm.sphere[sm.vertex_map[:k]]
        flipped = sm.triangles[:t, 0] != sm.vertex_map[pm.T_raw[:, 0]]
        rows = T[pm.triangle_ids]
        T_out[pm.triangle_ids] = np.where(flipped[:, None], rows[:, ::-1], rows)
        u0, v0, side, scale = tiles[i]
        uv[pm.triangle_ids] = (u0, v0) + (side - scale) / 2 + scale * sm.uv[:t]
        seams.append(pm.verts[_part_seams(sm, pm)])
        parts.append((pm, sm, tiles[i]))
    sphere = P[W.vertex_map]
    built = [_part(V, T, W, P, pm, sm, tile, i) for i, (pm, sm, tile) in enumerate(parts)]
    report = _totals(built, rpt)
    return PartsMap(vertices=V, triangles=T_out, sphere=sphere, uv=uv, part_of_triangle=tri_part,
                    parts=built, seam_edges=_input_edges(T, W.T, np.vstack(seams)),
                    poles=np.array([_poles(W, pm, sm) for pm, sm in zip(pms, maps)]).reshape(-1, 2),
                    report=report, working=W)


def _poles(W, pm, sm):
    """(south, north) of a part's map as input vertices, -1 where a pole is a cap's apex."""
    inv = np.full(len(sm.vertices), -1)
    inv[sm.vertex_map[:len(pm.verts)]] = W.rep[pm.verts]
    return int(inv[sm.south]), int(inv[sm.north])


def _own_area(sm, t):
    a, b, c = (sm.vertices[sm.triangles[:t, j]] for j in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _part_seams(sm, pm):
    """(s,2) local edges of the part that are seams: its path (the atlas's cut) and its rims."""
    inv = np.full(len(sm.vertices), -1)
    inv[sm.vertex_map] = np.arange(len(sm.vertex_map))
    path = inv[np.asarray(sm.path)]
    e = np.stack([path[:-1], path[1:]], axis=1)
    k = len(pm.verts)
    e = e[((e >= 0) & (e < k)).all(axis=1)]         # a path through a cap is no mesh edge
    return np.vstack([e, pm.rim]).astype(np.int64)


def _input_edges(T, Tw, seams_w):
    """Input vertex pairs (sorted, unique) of the input triangles' sides whose working vertex
    pair is a seam: welded and split vertices then name the sides as the input does."""
    if len(seams_w) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    n = int(max(Tw.max(), seams_w.max())) + 1
    key = np.sort(seams_w, axis=1) @ np.array([n, 1])
    sides_w = np.sort(np.stack([Tw, np.roll(Tw, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    sides = np.sort(np.stack([T, np.roll(T, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    hit = np.isin(sides_w @ np.array([n, 1]), key)
    return unique_rows(sides[hit]) if hit.any() else np.zeros((0, 2), dtype=np.int64)


def pack_tiles(areas):
    """Square tiles in [0, 1]^2, sides proportional to sqrt(area), shelf-packed largest first
    (ties by index); the shelf width is the best of a few tried. Returns (p, 4): u0, v0, side
    and the scale of the part's [0,1]^2 atlas inside its tile (the side less TILE_GAP margins;
    one part: the whole square)."""
    areas = np.asarray(areas, dtype=np.float64)
    if len(areas) == 1:
        return np.array([[0.0, 0.0, 1.0, 1.0]])
    s = np.sqrt(np.maximum(areas, 1e-300))
    order = np.lexsort((np.arange(len(s)), -s))
    best = None
    for width in np.geomspace(s.max(), s.sum(), 24):
        pos, extent = _shelves(s[order], width)
        if best is None or extent < best[1] - 1e-12:
            best = (pos, extent)
    pos, extent = best
    out = np.zeros((len(s), 4))
    out[order, :2] = pos / extent
    out[:, 2] = s / extent
    out[:, 3] = out[:, 2] * (1 - 2 * TILE_GAP)
    return out


def _shelves(sides, width):
    """Shelf packing of squares (sorted large first) into rows of `width`: (corners, extent)."""
    pos = np.zeros((len(sides), 2))
    x = y = row_h = used_w = 0.0
    for j, a in enumerate(sides):
        if x > 0 and x + a > width * (1 + 1e-9):
            y, x, row_h = y + row_h, 0.0, 0.0
        pos[j] = x, y
        x += a
        row_h = max(row_h, a)
        used_w = max(used_w, x)
    return pos, max(used_w, y + row_h)


def _part(V, T, W, P, pm, sm, tile, i):
    """The Part record: its input vertices on its sphere and its own triangles' quality."""
    t = len(pm.triangle_ids)
    corners_in = T[pm.triangle_ids].ravel()
    corners_w = W.T[pm.triangle_ids].ravel()
    ids, first = np.unique(corners_in, return_index=True)
    own = sm.triangles[:t]
    q = sphere_quality(sm.vertices, own, sm.sphere, sm.center, sm.radius)
    omega = solid_angles(sm.sphere, sm.triangles, sm.center)
    rep = dict(vertices=int(len(ids)), triangles=int(t), holes_closed=int(pm.holes), **q)
    rep.update(coverage=float(omega[:t].sum() / (4 * np.pi)),
               cap_share=float(omega[t:].sum() / (4 * np.pi)),
               capped_coverage=sm.report.get("coverage"), capped_flipped=sm.report.get("flipped"),
               route=sm.report.get("path"), seconds=float(sm.report["seconds"]["total"]))
    return Part(vertex_ids=ids, triangle_ids=pm.triangle_ids, center=np.asarray(sm.center),
                radius=float(sm.radius), holes_closed=int(pm.holes), surface=sm,
                sphere=P[corners_w[first]], tile=tile, report=rep)


def _totals(parts, rpt):
    r = dict(rpt)
    r.update(parts=len(parts), holes_closed=sum(p.holes_closed for p in parts),
             flipped=sum(p.report["flipped"] for p in parts),
             degenerate=sum(p.report["degenerate"] for p in parts),
             capped_flipped=sum(p.report["capped_flipped"] or 0 for p in parts),
             # the parts' distortion: the mean angle change over all their triangles, the worst p95
             angle_distortion_mean_deg=float(np.average(
                 [p.report["angle_distortion_mean_deg"] for p in parts],
                 weights=[p.report["triangles"] for p in parts])),
             area_distortion_p95=max(p.report["area_distortion_p95"] for p in parts),
             seconds={"total": sum(p.report["seconds"] for p in parts)},
             per_part=[p.report for p in parts])
    return r


def _joined_surface(pm):
    """as_surface for several parts: one SurfaceMap over the working vertices."""
    W, parts = pm.working, pm.parts
    big = max(range(len(parts)), key=lambda i: len(parts[i].triangle_ids))
    n_w = len(W.rep)
    P = pm.vertices[W.rep].copy()
    phi, theta = np.zeros(n_w), np.zeros(n_w)
    labels = np.zeros(len(pm.triangles), dtype=np.int64)
    Tw = np.empty_like(W.T)
    for i, p in enumerate(parts):
        sm, t = p.surface, len(p.triangle_ids)
        verts = np.flatnonzero(W.part == i)
        loc = sm.vertex_map[W.local[verts]]
        P[verts], phi[verts], theta[verts] = sm.sphere[loc], sm.phi[loc], sm.theta[loc]
        labels[p.triangle_ids] = sm.labels[:t]
        inv = np.full(len(sm.vertices), -1); inv[sm.vertex_map[W.local[verts]]] = verts
        Tw[p.triangle_ids] = inv[sm.triangles[:t]]
    sb = parts[big].surface
    inv = np.full(len(sb.vertices), -1)
    vb = np.flatnonzero(W.part == big)
    inv[sb.vertex_map[W.local[vb]]] = vb
    path = inv[np.asarray(sb.path)]
    path = path[path >= 0]          # the path leaves out cap apexes
    south, north = (int(inv[x]) if inv[x] >= 0 else int(y) for x, y in
                    ((sb.south, path[0]), (sb.north, path[-1])))
    return SurfaceMap(vertices=pm.vertices[W.rep], triangles=Tw, sphere=P, center=parts[big].center,
                      radius=parts[big].radius, phi=phi, theta=theta, uv=pm.uv.copy(),
                      labels=labels,
                      south=south, north=north, path=path,
                      frame=sb.frame, report=dict(pm.report), vertex_map=W.vertex_map.copy())


def part_at(vertices, triangles, point):
    """The part of a mesh whose capped solid holds a point, as `map_parts` splits the mesh.

    Parameters
    ----------
    vertices, triangles : the mesh, as for `map_parts`
    point : (3,) array_like

    Returns
    -------
    (int, ndarray)
        The part's index in `map_parts(...).parts` and its input triangle ids: the part whose
        capped surface winds most round the point (its winding number is ~1 inside).
    """
    V, T = validate_arrays(vertices, triangles)
    W, _ = _working_mesh(V, T)
    pms, _ = _part_meshes(V, W)
    p = np.asarray(point, dtype=np.float64).reshape(1, 3)
    wind = [abs(float(winding_number(p, pm.V, _orient(pm.T, len(pm.V))[0])[0])) for pm in pms]
    i = int(np.argmax(wind))
    return i, pms[i].triangle_ids
