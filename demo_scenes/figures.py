"""The paper's Fig. 4(d) for a planned path, drawn with matplotlib (demo and bench only; the
extension does not ship matplotlib): normalised arc length on x, clearance on the left axis,
curvature of the raw and the smooth path on the right axis (log scale: the raw path's spikes
at tet faces are orders of magnitude above the smooth path's curvature)."""
import numpy as np


def _arc(P):
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    return s / max(s[-1], 1e-300)


def path_profile(path, out_png, title=None, width_px=1000, dpi=125):
    """Write the clearance/curvature plot of a core Path (raw and smooth) to out_png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(width_px / dpi, 0.5 * width_px / dpi), dpi=dpi)
    raw_s, sm_s = _arc(path.raw_points), _arc(path.points)
    l1 = ax.plot(raw_s, path.raw_clearance, color="#1f5fbf", lw=1.2, ls="--",
                 label="clearance, raw path")
    l2 = ax.plot(sm_s, path.clearance, color="#1f5fbf", lw=2.0,
                 label="clearance, smooth path" if path.smooth else "clearance (no smooth path)")
    ax.set_xlabel("normalised arc length")
    ax.set_ylabel("clearance (distance to the surface)", color="#1f5fbf")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.1 * max(np.max(path.raw_clearance), np.max(path.clearance)))
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    inner = slice(1, -1)
    l3 = ax2.semilogy(raw_s[inner], np.maximum(path.raw_curvature[inner], 1e-3), color="#c0392b",
                      lw=0.9, alpha=0.7, label=f"curvature, raw (max {path.raw_max_curvature:.3g}; 0 drawn at 1e-3)")
    l4 = ax2.semilogy(sm_s[inner], np.maximum(path.curvature[inner], 1e-3), color="#c0392b", lw=2.0,
                      label=f"curvature, smooth (max {path.max_curvature:.3g})")
    ax2.set_ylabel("curvature (1 / length, log scale)", color="#c0392b")
    lines = l1 + l2 + l3 + l4
    ax.legend(lines, [l.get_label() for l in lines], loc="upper center", fontsize=8, ncol=2,
              framealpha=0.9)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=dpi)
    plt.close(fig)
    return out_png
