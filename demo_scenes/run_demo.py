"""`make demo`: the whole pipeline on the paper's three domains, headless.

For each domain (surface of revolution, maze, star): map it with the add-on's operators (core
underneath), print the quality table, write demo_scenes/out/<domain>.blend ('Basis', 'DM Sphere',
'DM Atlas', 'dm_part', the path curve with a Follow Path follower, the sphere morph keyed, the
atlas SVG/PNG), and render the dissection by part, the checker through 'DM Atlas', and the path
with its follower plus the clearance/curvature plot (Fig. 4(d)). Then the star -> maze morph
scene (out/star_to_maze.blend: the in-place morph on the star and the exact morph object), a strip
of the exact morph's frames and, side by side, the maze frame of the in-place and of the exact
morph. A selection of pictures goes to docs/.

Run from the repository root:  .venv/bin/python -m demo_scenes.run_demo
Exit status 1 if any map has flipped/degenerate triangles or inverted tetrahedra.
"""
import os
import shutil
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __package__ in (None, ""):          # run as a script: make the repository importable
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

OUT = os.path.join(ROOT, "demo_scenes", "out")
DOCS = os.path.join(ROOT, "docs")
DOMAINS = ("revolution", "maze", "star")
# fTetWild edge length (relative to the bbox diagonal): coarse interiors keep the demo short
TET_EDGE = {"revolution": 0.08, "maze": 0.12, "star": 0.08}
# render-only object rotation: the surface of revolution is about Y; stand it up in Blender's Z-up
RENDER_ROTATION = {"revolution": (np.pi / 2, 0.0, 0.0)}
FRAMES = (1, 120)
SIZE = (800, 800)           # README pictures are at least 800 px wide
SAMPLES = 12
DOC_PICTURES = {   # out/<file> -> docs/<file>
    "star_parts.png": "star_parts.png",
    "maze_parts.png": "maze_parts.png",
    "revolution_parts.png": "revolution_parts.png",
    "maze_checker.png": "maze_checker.png",
    "star_checker.png": "star_checker.png",
    "revolution_checker.png": "revolution_checker.png",
    "maze_atlas_small.png": "maze_atlas.png",
    "star_atlas_small.png": "star_atlas.png",
    "revolution_atlas_small.png": "revolution_atlas.png",
    "revolution_path.png": "revolution_path.png",
    "star_path.png": "star_path.png",
    "revolution_clearance.png": "revolution_clearance.png",
    "morph_strip.png": "morph_strip.png",
    "morph_compare.png": "morph_compare.png",
}


def _fmt(x, spec):
    try:
        return format(x, spec)
    except (TypeError, ValueError):
        return str(x)


def quality_row(name, rep):
    s = rep.get("surface") or {}
    p = s.get("paper_map") or {}
    d = rep.get("domain") or {}
    ss, ds = s.get("seconds") or {}, d.get("seconds") or {}
    return {
        "domain": name, "V": rep.get("vertices"), "F": rep.get("triangles"),
        "flips paper/relaxed": f"{p.get('flipped', '-')}/{s.get('flipped', '-')}",
        "degenerate": f"{p.get('degenerate', '-')}/{s.get('degenerate', '-')}",
        "coverage": f"{_fmt(p.get('coverage'), '.4f')}/{_fmt(s.get('coverage'), '.4f')}",
        "angle mean deg": f"{_fmt(p.get('angle_distortion_mean_deg'), '.1f')}/"
                          f"{_fmt(s.get('angle_distortion_mean_deg'), '.1f')}",
        "area p95": f"{_fmt(p.get('area_distortion_p95'), '.2f')}/"
                    f"{_fmt(s.get('area_distortion_p95'), '.2f')}",
        "tets": d.get("tets", "-"),
        "inverted start/final": f"{d.get('inverted_start', '-')}/{d.get('inverted_final', '-')}",
        "t surface": _fmt(ss.get("total"), ".2f"),
        "t tets": _fmt(ds.get("tetrahedralize"), ".2f"),
        "t start": _fmt(ds.get("start", ds.get("truss")), ".2f"),
        "t repair": _fmt(ds.get("repair", ds.get("hyperelastic")), ".2f"),
        "t total": _fmt(rep.get("seconds"), ".2f"),
    }


def print_table(rows):
    if not rows:
        return
    cols = list(rows[0])
    w = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in cols}
    print("  ".join(c.rjust(w[c]) for c in cols))
    for r in rows:
        print("  ".join(str(r[c]).rjust(w[c]) for c in cols))
    print("(paper/relaxed: the paper's map, then the map relaxed on the sphere; seconds per stage)")


def failures(name, rep):
    bad = []
    s = rep.get("surface") or {}
    d = rep.get("domain") or {}
    if s.get("flipped", 1) != 0 or s.get("degenerate", 1) != 0:
        bad.append(f"{name}: {s.get('flipped')} flipped / {s.get('degenerate')} degenerate triangles")
    if abs(float(s.get("coverage", 0.0)) - 1.0) > 1e-6:
        bad.append(f"{name}: coverage {s.get('coverage')}")
    if d and d.get("inverted_final", 0) != 0:
        bad.append(f"{name}: {d.get('inverted_final')} inverted tetrahedra")
    return bad


# -- renders of one domain ----------------------------------------------------------------------

def follower_ball(scene, follower, radius):
    """A small sphere mesh on the follower (an Empty does not render)."""
    import bpy
    from demo_scenes import domains
    from demo_scenes.blend_demo import object_from_arrays
    Vs, Ts = domains.icosphere(2, radius=radius)
    ball = object_from_arrays("DM Follower Ball", Vs, Ts)
    ball.parent = follower
    return ball


def render_domain(name, info, log):
    import bpy
    from demo_scenes import render as R
    scene = bpy.context.scene
    obj = bpy.data.objects[info["object"]]
    R.setup_render(scene, *SIZE, samples=SAMPLES)
    R.freeze_shape(obj)
    R.smooth(obj, False)
    obj.rotation_euler = RENDER_ROTATION.get(name, (0.0, 0.0, 0.0))
    scene.frame_set(FRAMES[0])
    pts = R.world_points([obj])
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    R.add_camera(scene, pts)
    R.add_lights(scene)
    files = []
    t0 = time.perf_counter()
    # (a) the dissection by part (Fig. 1)
    R.assign(obj, R.part_material())
    cob = bpy.data.objects.get(obj.name + " DM Path")
    if cob is not None:
        cob.hide_render = True
    files.append(R.render_to(scene, os.path.join(OUT, f"{name}_parts.png")))
    # the same parts on the sphere ('DM Sphere' at 1)
    R.freeze_shape(obj, "DM Sphere", 1.0)
    files.append(R.render_to(scene, os.path.join(OUT, f"{name}_sphere_parts.png")))
    R.freeze_shape(obj)
    # (b) checker through 'DM Atlas' + the atlas layout
    R.assign(obj, R.checker_material())
    R.smooth(obj, True)
    files.append(R.render_to(scene, os.path.join(OUT, f"{name}_checker.png")))
    bpy.context.view_layer.objects.active = obj
    small = os.path.join(OUT, f"{name}_atlas_small.png")
    bpy.ops.dmap.export_atlas(filepath=small, size=800)
    files.append(small)
    # (c) the path with its follower + the clearance/curvature plot (Fig. 4(d))
    if cob is not None:
        cob.hide_render = False
        R.smooth(obj, False)
        R.assign(obj, R.flat_material("DM Glass", (0.55, 0.65, 0.8), alpha=0.22))
        cob.data.bevel_depth = 0.008 * diag
        cob.data.bevel_resolution = 3
        cob.data.materials.clear()
        cob.data.materials.append(R.flat_material("DM Path", (0.9, 0.15, 0.1), emission=0.5))
        fol = next((o for o in bpy.data.objects if o.type == 'EMPTY'
                    and any(c.type == 'FOLLOW_PATH' and c.target == cob for c in o.constraints)),
                   None)
        if fol is not None:
            ball = follower_ball(scene, fol, 0.025 * diag)
            ball.data.materials.append(R.flat_material("DM Ball", (0.95, 0.75, 0.1), emission=0.3))
            R.smooth(ball, True)
        # wireframe edges of the domain for shape
        wire = obj.modifiers.new("DM Wire", 'WIREFRAME')
        wire.thickness = 0.0015 * diag
        wire.use_replace = False
        wire.material_offset = 1
        obj.data.materials.append(R.flat_material("DM Edges", (0.2, 0.25, 0.35), alpha=0.5))
        scene.frame_set(int(FRAMES[0] + 0.6 * (FRAMES[1] - FRAMES[0])))
        files.append(R.render_to(scene, os.path.join(OUT, f"{name}_path.png")))
        obj.modifiers.remove(wire)
        # Fig. 4(d): the same path from the core (raw and smooth) drawn with matplotlib
        from demo_scenes.blend_demo import load_addon
        from demo_scenes.figures import path_profile
        _, res = load_addon().addon.api.get_mapping(obj, need_domain=True)
        path = res["domain"].plan_path(np.array(cob.data["dm_start"]), np.array(cob.data["dm_end"]),
                                       samples=len(cob.data["dm_clearance"]))
        files.append(path_profile(path, os.path.join(OUT, f"{name}_clearance.png"),
                                  title=f"{name}: clearance and curvature along the planned path"))
    log.append(f"{name}: rendered {len(files)} pictures in {time.perf_counter() - t0:.1f} s")
    return files


def morph_strip(star, maze, log):
    """The exact star -> maze morph (the maze exact at the last frame) as a strip, and one frame
    side by side: the in-place morph (the star's own vertices on the maze) and the exact one."""
    import bpy
    from demo_scenes import render as R
    from demo_scenes.blend_demo import write_morph_blend
    t0 = time.perf_counter()
    info = write_morph_blend("star_to_maze", star, maze, OUT, frame_start=FRAMES[0],
                             frame_end=FRAMES[1], two_step=True, exact=True)
    log.append(f"star_to_maze: {info['blend']} ({time.perf_counter() - t0:.1f} s); exact morph "
               f"object {info['exact']!r}: {info['exact_report']}")
    scene = bpy.context.scene
    a, b, ex = (bpy.data.objects[info[k]] for k in ("source", "target", "exact"))
    b.hide_render = True
    a.hide_render = True
    R.setup_render(scene, 240, 240, samples=SAMPLES)
    R.assign(a, R.flat_material("DM Morph", (0.3, 0.55, 0.85)))
    R.assign(ex, R.flat_material("DM Exact Morph", (0.3, 0.55, 0.85)))
    s, e = FRAMES
    mid = (s + e) // 2                     # A at s, sphere at q1, B at mid
    frames = [int(round(s + (mid - s) * k / 4)) for k in range(5)]
    pts = []
    for f in frames:
        scene.frame_set(f)
        pts.append(R.world_points([ex]))
    R.add_camera(scene, np.vstack(pts))
    R.add_lights(scene)
    t0 = time.perf_counter()
    paths = []
    for f in frames:
        scene.frame_set(f)
        paths.append(R.render_to(scene, os.path.join(OUT, f"morph_{f:03d}.png")))
    strip = R.hstack_pngs(paths, os.path.join(OUT, "morph_strip.png"))
    log.append(f"exact morph strip: frames {frames} in {time.perf_counter() - t0:.1f} s")
    # the same frame (the maze) of both morphs, same camera: A's vertices on B vs the overlay
    scene.frame_set(mid)
    R.setup_render(scene, 480, 480, samples=SAMPLES)   # the pair is 960 px wide: the facets show
    pair = []
    for obj, tag in ((a, "inplace"), (ex, "exact")):
        a.hide_render, ex.hide_render = obj is not a, obj is not ex
        pair.append(R.render_to(scene, os.path.join(OUT, f"morph_{tag}_{mid:03d}.png")))
    cmp_ = R.hstack_pngs(pair, os.path.join(OUT, "morph_compare.png"))
    log.append(f"in-place vs exact at frame {mid}: {cmp_}")
    return [strip, cmp_] + paths


def main(argv=None):
    t_start = time.perf_counter()
    from demo_scenes import domains
    try:
        import bpy  # noqa: F401
    except ImportError:
        bpy = None
    os.makedirs(OUT, exist_ok=True)
    rows, bad, log, meshes = [], [], [], {}
    if bpy is None:
        import core
        print("bpy is not available: mapping with the core only (no .blend files, no pictures)")
        for name in DOMAINS:
            V, T = domains.domain(name)
            sm = core.map_surface(V, T)
            rep = {"surface": sm.report, "vertices": len(V), "triangles": len(T),
                   "seconds": sm.report["seconds"]["total"]}
            rows.append(quality_row(name, rep))
            bad += failures(name, rep)
        print_table(rows)
        return 1 if bad else 0

    from demo_scenes.blend_demo import write_blend
    for name in DOMAINS:
        V, T = domains.domain(name)
        meshes[name] = (V, T)
        t0 = time.perf_counter()
        info = write_blend(name, V, T, OUT, frame_start=FRAMES[0], frame_end=FRAMES[1],
                           map_options={"tet_edge_length": TET_EDGE[name]}, samples=150)
        rep = info["report"] or {}
        rows.append(quality_row(name, rep))
        bad += failures(name, rep)
        pth = info["path"]
        if isinstance(pth, dict):
            log.append(f"{name}: path length {pth['length']:.3f}, min clearance "
                       f"{pth['min_clearance']:.4f}")
        else:
            log.append(f"{name}: path {pth}")
        log.append(f"{name}: {info['blend']} ({time.perf_counter() - t0:.1f} s)")
        print(f"[demo] {name}: mapped and saved in {time.perf_counter() - t0:.1f} s", flush=True)
        render_domain(name, info, log)
        print(f"[demo] {name}: rendered", flush=True)
    morph_strip(meshes["star"], meshes["maze"], log)

    os.makedirs(DOCS, exist_ok=True)
    copied = []
    for src, dst in DOC_PICTURES.items():
        p = os.path.join(OUT, src)
        if os.path.exists(p):
            shutil.copyfile(p, os.path.join(DOCS, dst))
            copied.append(dst)

    print()
    print("Quality (operators -> core), per paper domain:")
    print_table(rows)
    print()
    for line in log:
        print(" ", line)
    print(f"  docs/: {', '.join(copied)}")
    print(f"Demo finished in {time.perf_counter() - t_start:.1f} s; outputs in {OUT}")
    if bad:
        print("FAILED: " + "; ".join(bad))
        return 1
    print("OK: no flipped or degenerate triangles, coverage 1, no inverted tetrahedra")
    return 0


if __name__ == "__main__":
    sys.exit(main())
