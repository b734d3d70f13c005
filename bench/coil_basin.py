"""Why the coil's area p95 stays near 4 (issue 8): the relaxation's basin, not the energy's optimum.

    .venv/bin/python bench/coil_basin.py

The coil of bench/creatures.py is a tube of aspect ~75 (6 turns, tube radius 0.08). On the same
mesh this prints the membrane energy (core.membrane, the relaxation's energy) and the area p95
(core.quality) of three maps:
  * map_surface's result (the fold-free start of core.embedding, then the relaxation);
  * a hand-made "meridian" map: the tube's axis on a meridian from pole to pole with z linear
    in arc length (exactly area-preserving along the tube), its cross-sections on latitudes;
  * the relaxation (membrane.newton_sphere, as map_surface runs it) started from that map.
Measured on main c88d931 (before the hierarchical route's area term; 2 cores, loaded): map_surface
energy 2383, p95 3.91 (52 steps, "converged": the energy still falls, ~0.2% a step; 500 steps
reach only 2346 and 3.89); meridian map energy 2150, p95 0.09; relaxed from it energy 1309, p95
1.96 in 15 steps. With the area term (map_surface's default on this route, not in the energy
column, which is the paper's membrane alone): map_surface 2696, p95 3.64, 19 steps (a float64
coil; the bench's float32 copy gives 3.28). So the relaxation stops in a far worse basin than one
that exists (the start decides it), and even the better minimum trades area for stretch
(p95 ~2 > 1.5) with the membrane energy alone (C01/C10 = 0.1).
"""
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import numpy as np  # noqa: E402

import core  # noqa: E402
from core import membrane, quality  # noqa: E402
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

    def row(name, P, extra=""):
        e = membrane._sphere_terms(P, Tw, B, A, 1.0, 0.1, grad=False)[0]
        q = quality.sphere_quality(Vw, Tw, P, np.zeros(3), 1.0)
        print(f"| {name} | {e:.1f} | {q['area_distortion_p95']:.2f} | {q['angle_distortion_mean_deg']:.1f} | "
              f"{q['flipped']} | {extra} |")

    print("| map | energy | area p95 | mean angle° | flipped | note |")
    print("|---|--:|--:|--:|--:|---|")
    row("map_surface", (m.sphere - m.center) / m.radius,
        f"{secs:.1f} s, relax {m.report['relax']['steps']} steps ({m.report['relax']['stopped']})")
    P0 = meridian_map(len(Vw))
    row("meridian (hand-made)", P0)
    tic = time.perf_counter()
    P1, info, _ = membrane.newton_sphere(P0, Tw, B, A, (1.0, 0.1), reweight=10)
    row("relaxed from the meridian map", P1,
        f"{time.perf_counter() - tic:.1f} s, {info['steps']} steps ({info['stopped']})")


if __name__ == "__main__":
    main()
