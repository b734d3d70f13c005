"""Where the coil's area error sits and which level of the hierarchy decides it.

    .venv/bin/python bench/coil_basin.py

The coil of bench/creatures.py is a tube of aspect ~75 (6 turns, tube radius 0.08, 16 vertices
around, 600 rings). This prints, on the same mesh:
  * the area p95 (core.quality) of the fold-free start (map_surface(relax=False)) and of
    map_surface's result (start + relaxation);
  * per level of core.embedding's hierarchy: the level's area p95 against its own target areas
    (the fine area each coarse triangle stands for) as that level ends, and how many vertices of
    a tube ring the level keeps (its cross-section);
  * where on the tube the error is: mean log area ratio over the first, middle and last sixth of
    the rings, and the sphere's share held by the 1% largest triangles (by area ratio);
  * the membrane energy (the paper's, without the area term) and area p95 of a hand-made
    "meridian" map (the tube's axis on a meridian, z linear in arc length, exactly
    area-preserving along the tube) and of the relaxation (with map_surface's area term) from it.
It showed why core.embedding.simplify collapses by quadric error, not into the nearest
neighbour: a ring's edges are shorter than the tube's, so nearest-first collapses took the rings
first and the coarse levels were a zig-zag strip, a far worse basin (docs/tuning.md).
"""
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import numpy as np  # noqa: E402

import core  # noqa: E402
from core import embedding, membrane, quality, surface  # noqa: E402
from bench.creatures import coil  # noqa: E402

N_AROUND, N_ALONG = 16, 600     # bench/creatures.coil's defaults: its vertex layout


def meridian_map(n):
    """Ring i (along the tube) at z = 1 - 2 (i + 1/2) / N_ALONG, vertex j of a ring at longitude
    -2 pi j / N_AROUND (the sign that faces outward), the two end caps' centres at the poles."""
    k = np.arange(N_ALONG * N_AROUND)
    z = np.empty(n)
    th = np.zeros(n)
    z[:k.size] = 1 - 2 * (k // N_AROUND + 0.5) / N_ALONG
    th[:k.size] = -2 * np.pi * (k % N_AROUND) / N_AROUND
    z[-2], z[-1] = 1.0, -1.0
    r = np.sqrt(np.maximum(1 - z * z, 0))
    return np.stack([r * np.cos(th), r * np.sin(th), z], axis=1)


def _log_ratios(P, T, ref):
    """log((sphere area share) / (ref area share)) per triangle, chord areas."""
    def area(X):
        return 0.5 * np.linalg.norm(np.cross(X[T[:, 1]] - X[T[:, 0]], X[T[:, 2]] - X[T[:, 0]]), axis=1)
    a = area(P)
    r = ref if ref.ndim == 1 else area(ref)
    return np.log((a / a.sum()) / (r / r.sum()))


def levels_report(Vw, Tw):
    """Per level of the hierarchy: its area p95 against its own target areas as it ends, and the
    vertices it keeps per tube ring. The positions of a level are recorded when the next level's
    insertion begins (embedding._insert is wrapped for this diagnostic only)."""
    Vn = (Vw - Vw.mean(axis=0)) / float(np.linalg.norm(np.ptp(Vw, axis=0)))
    seen = []
    insert = embedding._insert

    def recording(P, Tk, B, Ar, *args, **kw):
        seen.append((P.copy(), Tk, Ar))
        return insert(P, Tk, B, Ar, *args, **kw)
    embedding._insert = recording
    try:
        P, _ = embedding.embed(Tw, len(Vn), Vn, (1.0, 0.1), kappa=surface.RELAX_AREA)
    finally:
        embedding._insert = insert
    seen.append((P, Tw, None))
    print("| level triangles | area p95 vs its targets | vertices per occupied ring (median) | rings occupied |")
    print("|--:|--:|--:|--:|")
    for (_, Tk, Ar), (P_end, _, _) in zip(seen[:-1], seen[1:]):
        if len(Tk) < 64:
            continue
        idx = np.unique(Tk)
        ring = idx[idx < N_ALONG * N_AROUND] // N_AROUND
        occ = np.bincount(ring, minlength=N_ALONG)
        p95 = np.percentile(np.abs(_log_ratios(P_end, Tk, Ar)), 95)
        print(f"| {len(Tk)} | {p95:.2f} | {np.median(occ[occ > 0]):.0f} | {(occ > 0).sum()} |")


def where(P, Tw, Vw):
    """Mean log area ratio over the first, middle and last sixth of the rings; the sphere's share
    of the 1% triangles with the largest ratio."""
    lr = _log_ratios(P, Tw, Vw)
    ring = np.minimum(Tw.min(axis=1) // N_AROUND, N_ALONG - 1)
    six = ring * 6 // N_ALONG
    a = 0.5 * np.linalg.norm(np.cross(P[Tw[:, 1]] - P[Tw[:, 0]], P[Tw[:, 2]] - P[Tw[:, 0]]), axis=1)
    top = np.argsort(-lr)[:max(1, len(lr) // 100)]
    return (f"mean log ratio by sixth of the tube {' '.join(f'{lr[six == k].mean():+.1f}' for k in range(6))}, "
            f"the top 1% triangles hold {a[top].sum() / a.sum():.0%} of the sphere")


def main():
    V, T = coil()
    tic = time.perf_counter()
    m = core.map_surface(V, T)
    secs = time.perf_counter() - tic
    assert len(m.vertices) == len(V), "the coil's vertices were welded: the layout no longer holds"
    Vw, Tw = m.vertices, m.triangles
    Vn = (Vw - Vw.mean(axis=0)) / float(np.linalg.norm(np.ptp(Vw, axis=0)))
    area = 0.5 * np.linalg.norm(np.cross(Vn[Tw[:, 1]] - Vn[Tw[:, 0]], Vn[Tw[:, 2]] - Vn[Tw[:, 0]]), axis=1)
    B, A, _ = membrane.rest_shapes(Vn, Tw, np.sqrt(4 * np.pi / area.sum()))
    s = core.map_surface(V, T, relax=False)
    kappa = surface.RELAX_AREA

    def row(name, P, extra=""):
        e = membrane._sphere_terms(P, Tw, B, A, 1.0, 0.1, grad=False)[0]
        q = quality.sphere_quality(Vw, Tw, P, np.zeros(3), 1.0)
        print(f"| {name} | {e:.1f} | {q['area_distortion_p95']:.2f} | {q['angle_distortion_mean_deg']:.1f} | "
              f"{q['flipped']} | {extra} |")

    print("| map | energy | area p95 | mean angle° | flipped | note |")
    print("|---|--:|--:|--:|--:|---|")
    row("fold-free start (map_surface, relax=False)", (s.sphere - s.center) / s.radius,
        f"{s.report['seconds']['sphere']:.1f} s")
    P = (m.sphere - m.center) / m.radius
    row("map_surface", P, f"{secs:.1f} s, relax {m.report['relax']['steps']} steps ({m.report['relax']['stopped']})")
    P0 = meridian_map(len(Vw))
    row("meridian (hand-made)", P0)
    tic = time.perf_counter()
    P1, info, _ = membrane.newton_sphere(P0, Tw, B, A, (1.0, 0.1), membrane.RelaxOptions(reweight=10, area=kappa))
    row("relaxed from the meridian map (area term as map_surface)", P1,
        f"{time.perf_counter() - tic:.1f} s, {info['steps']} steps ({info['stopped']})")
    print()
    print("start:      ", where((s.sphere - s.center) / s.radius, Tw, Vw))
    print("map_surface:", where(P, Tw, Vw))
    print()
    levels_report(Vw, Tw)


if __name__ == "__main__":
    main()
