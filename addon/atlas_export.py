"""Export of the phi-theta atlas layout as an SVG or PNG picture."""
import bpy
import numpy as np

PART_COLORS = ((0.85, 0.15, 0.15), (0.15, 0.35, 0.9), (0.95, 0.65, 0.05), (0.1, 0.6, 0.25))


def write_file(filepath, seg, lab, size):
    """SVG or PNG by the extension of filepath (already checked by the caller)."""
    W, H = int(size), int(size) // 2
    if filepath.lower().endswith(".svg"):
        _write_svg(filepath, seg, lab, W, H)
    else:
        _write_png(filepath, seg, lab, W, H)


def _write_svg(path, seg, lab, W, H):
    pad = 10
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W + 2 * pad}" height="{H + 2 * pad}" '
           f'viewBox="{-pad} {-pad} {W + 2 * pad} {H + 2 * pad}">',
           '<rect x="0" y="0" width="%d" height="%d" fill="white" stroke="black" stroke-width="1"/>' % (W, H)]
    from ..core import PART_NAMES
    for k, (r, g, b) in enumerate(PART_COLORS):
        sel = seg[lab == k]
        if not len(sel):
            continue
        x = sel[:, :, 0] * W
        y = (1.0 - sel[:, :, 1]) * H
        dpath = " ".join(f"M{a:.2f} {b_:.2f}L{c:.2f} {e:.2f}" for a, b_, c, e in
                         zip(x[:, 0], y[:, 0], x[:, 1], y[:, 1]))
        col = "#%02x%02x%02x" % (int(r * 255), int(g * 255), int(b * 255))
        out.append(f'<path class="part{k}" data-part="{PART_NAMES[k]}" d="{dpath}" fill="none" '
                   f'stroke="{col}" stroke-width="0.6"/>')
    out.append("</svg>")
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(out))


def _write_png(path, seg, lab, W, H):
    img = np.ones((H, W, 4), dtype=np.float32)
    p0 = seg[:, 0] * [W - 1, H - 1]
    p1 = seg[:, 1] * [W - 1, H - 1]
    n = np.ceil(np.abs(p1 - p0).max(axis=1)).astype(np.int64) + 1
    idx = np.repeat(np.arange(len(seg)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = (np.arange(n.sum()) - start) / np.maximum(np.repeat(n, n) - 1, 1)
    pts = p0[idx] + (p1[idx] - p0[idx]) * t[:, None]
    x = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, W - 1)
    y = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, H - 1)
    cols = np.asarray(PART_COLORS, dtype=np.float32)[np.clip(lab[idx], 0, 3)]
    img[y, x, :3] = cols          # row 0 is the bottom in Blender images: v up
    name = "DM Atlas Export"
    im = bpy.data.images.get(name)
    if im is not None:
        bpy.data.images.remove(im)
    im = bpy.data.images.new(name, W, H, alpha=True)
    im.pixels.foreach_set(img.ravel())
    im.filepath_raw = path
    im.file_format = 'PNG'
    im.save()
    bpy.data.images.remove(im)
