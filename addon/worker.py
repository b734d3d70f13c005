"""The computations the add-on runs, as plain Python (never imports bpy).

The same `compute()` runs synchronously in Blender (operator `execute()`, headless scripts) and in
a worker process started by `jobs.py` (operator `invoke()`). In the worker the core package is
loaded from its folder by file location (see `load_core`), so the child process never needs
`bpy` nor Blender's runtime-only `bl_ext.*` package.

Results cross the process boundary as plain state dicts (`pack` / `unpack`): numpy arrays,
scalars and dicts, keyed by attribute name, rebuilt in the parent with the parent's own core
classes.
"""
import importlib.util
import os
import sys
import time

WORKER_CORE_NAME = "_domain_mapper_worker_core"


def load_core(core_dir):
    """Import the core package found at `core_dir` under a private top-level name (worker only)."""
    mod = sys.modules.get(WORKER_CORE_NAME)
    if mod is not None:
        return mod
    spec = importlib.util.spec_from_file_location(
        WORKER_CORE_NAME, os.path.join(core_dir, "__init__.py"), submodule_search_locations=[core_dir])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[WORKER_CORE_NAME] = mod
    spec.loader.exec_module(mod)
    return mod


def has_pytetwild():
    return importlib.util.find_spec("pytetwild") is not None


def has_tet_mesher():
    """True if the interior can be meshed: TetGen (conforming) or fTetWild (the fallback)."""
    return importlib.util.find_spec("tetgen") is not None or has_pytetwild()


class Progress:
    """Adapter for the core's `progress` callback; accepts (stage, fraction), (fraction,),
    (fraction, stage) or keywords, and forwards (stage, fraction) to `sink`."""

    def __init__(self, sink, prefix=""):
        self.sink = sink
        self.prefix = prefix

    def __call__(self, *args, **kw):
        stage, frac = kw.get("stage"), kw.get("fraction")
        for a in args:
            if isinstance(a, str):
                stage = a
            elif isinstance(a, (int, float)):
                frac = float(a)
        try:
            self.sink(self.prefix + (stage or ""), frac)
        except Exception:  # progress must never break the computation
            pass


# -- the jobs ---------------------------------------------------------------------------------

# the map options of the surface map; the rest are the interior's
SURFACE_OPTIONS = ("axis", "poles", "cap_layers", "area_ratio", "material", "relax", "relax_time",
                   "relax_area")


def _map(core, args, progress):
    """The 'map' job: every part on its own sphere, holes capped (core.map_parts; one part is its
    map), and with 'interior' the solid of the one part (an open part's: its caps close it)."""
    opts = dict(args.get("options") or {})
    V, T = args["vertices"], args["triangles"]
    interior = opts.pop("interior", False)
    tet = opts.pop("tet_edge_length", 0.05)
    t0 = time.perf_counter()
    sm, seams, poles, corners, tiles = args.get("surface"), None, None, None, None
    key = None
    if sm is None:
        if interior and hasattr(core, "prefetch_tets"):
            # the tets of a closed one-part mesh need no map: TetGen meshes meanwhile
            key = core.prefetch_tets(V, T, tet)
        try:
            pm = core.map_parts(V, T, progress=Progress(progress),
                                **{k: v for k, v in opts.items() if k in SURFACE_OPTIONS})
        except BaseException:
            if key is not None:
                core.prefetch.discard(key)
            raise
        sm, seams, poles = pm.as_surface(), pm.seam_edges, pm.poles.ravel()
        poles = poles[poles >= 0]
        corners, tiles = pm.surface_corners(), pm.triangle_tiles()
    out = {"surface": sm, "domain": None}
    if interior:
        try:
            _check_one_solid(core, sm)
            mode = interior if isinstance(interior, str) else "auto"
            dm = core.map_domain(sm.vertices, sm.triangles, surface=sm, tet_edge_length=tet,
                                 interior=mode, progress=Progress(progress),
                                 **{k: v for k, v in opts.items() if k not in SURFACE_OPTIONS})
        finally:
            if key is not None:      # not taken: several parts, or caps closed a hole
                core.prefetch.discard(key)
        out = {"surface": dm.surface, "domain": dm}
    out["seams"], out["poles"] = seams, poles
    # the corners name the vertices of pm's own surface map (the interior may bring another)
    out["corners"] = corners if out["surface"] is sm else None
    out["uv_tiles"] = tiles
    out["seconds"] = time.perf_counter() - t0
    return out


def _check_one_solid(core, sm):
    """RuntimeError unless the interior can be mapped: a tet mesher, one part, no loose vertex."""
    if not has_tet_mesher():
        raise RuntimeError(
            "Interior mapping needs a tet mesher (tetgen or pytetwild); neither is installed, so "
            "it is not available on this platform. Turn 'Interior' off to map the surface only.")
    if not hasattr(core, "map_domain"):
        raise RuntimeError("This build of the core has no interior mapping (core.map_domain).")
    parts, split = int(sm.report.get("parts", 1)), int(sm.report.get("split_vertices", 0))
    if parts > 1:
        touch = (f" ({split} vertices where sheets touch were split: sheets that share only a "
                 "vertex are separate parts)" if split else "")
        raise RuntimeError(
            f"Interior mapping needs one solid; this mesh has {parts} separate parts{touch}. "
            "Map without 'Interior' (every part on its own sphere): Plan Path then maps "
            "the interior of the part that holds its start point.")
    loose = int(sm.report.get("loose_vertices", 0))
    if loose:
        raise RuntimeError(
            f"Interior mapping needs every vertex in a face; this mesh has {loose} loose "
            "vertices: delete them (Edit Mode: Mesh > Clean Up > Delete Loose)")


def compute(core, fn_name, args, progress=None):
    """Run job `fn_name` with keyword `args` using the `core` module. Returns core objects."""
    progress = progress or (lambda *a, **k: None)
    if fn_name == "map":
        return _map(core, args, progress)
    if fn_name == "overlay":  # the exact morph: maps arrive packed (see `pack`), as core objects
        A, B = unpack(args["map_a"], core), unpack(args["map_b"], core)
        t0 = time.perf_counter()
        ov = core.overlay(A, B, align="poles", landmarks=args.get("landmarks"), progress=Progress(progress))
        return {"overlay": ov, "seconds": time.perf_counter() - t0}
    if fn_name == "sleep":  # used by tests of the runner (cancel, progress)
        n = int(args.get("steps", 100))
        for i in range(n):
            progress("sleeping", i / n)
            time.sleep(float(args.get("dt", 0.05)))
        return {"slept": n}
    if fn_name == "fail":  # used by tests of the runner (error reporting)
        raise core.MeshError(args.get("message", "test failure"))
    raise ValueError(f"unknown job {fn_name!r}")


# -- state transport --------------------------------------------------------------------------

_MARK = "__dm_obj__"


def pack(obj):
    """Core object -> nested dict of picklable state (arrays, scalars, dicts, lists)."""
    if obj is None or isinstance(obj, (int, float, str, bool, bytes)):
        return obj
    if isinstance(obj, dict):
        return {k: pack(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(pack(v) for v in obj)
    if type(obj).__module__ == "numpy" or hasattr(obj, "__array_interface__"):
        return obj
    state = getattr(obj, "__dict__", None)
    if state is None:
        return obj
    return {_MARK: type(obj).__name__,
            "state": {k: pack(v) for k, v in state.items() if not _is_function(v) and not _is_cache(k, v)}}


def _is_cache(k, v):
    """Private non-array attributes are lazily built caches (e.g. locators): rebuilt on demand."""
    return k.startswith("_") and not (v is None or isinstance(v, (int, float, str, bool)) or
                                      hasattr(v, "__array_interface__"))


def _is_function(v):
    import types
    return isinstance(v, (types.FunctionType, types.MethodType, types.LambdaType, types.BuiltinFunctionType))


def unpack(data, core):
    """Inverse of `pack`, rebuilding objects with the classes of the `core` module."""
    if isinstance(data, dict):
        if _MARK in data:
            cls = getattr(core, data[_MARK], None)
            state = {k: unpack(v, core) for k, v in data["state"].items()}
            if cls is None:
                return state
            return rebuild(cls, state)
        return {k: unpack(v, core) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return type(data)(unpack(v, core) for v in data)
    return data


def rebuild(cls, state):
    """An instance of cls with the given attribute state (re-running __post_init__ for caches)."""
    obj = cls.__new__(cls)
    obj.__dict__.update(state)
    post = getattr(cls, "__post_init__", None)
    if post is not None:
        try:
            post(obj)
        except Exception:
            pass
        obj.__dict__.update({k: v for k, v in state.items() if not k.startswith("_")})
    return obj


def child_main(fn_name, args, queue, core_dir):
    """Entry point of the worker process (run via runpy, see jobs.py)."""
    try:
        core = load_core(core_dir)
        last = [0.0]

        def sink(stage, frac):
            now = time.perf_counter()
            if now - last[0] > 0.05 or frac in (0.0, 1.0):
                last[0] = now
                queue.put(("progress", stage, frac))

        out = compute(core, fn_name, args, progress=sink)
        queue.put(("done", pack(out)))
    except BaseException as e:  # noqa: BLE001 - everything goes back to the user
        import traceback
        queue.put(("error", type(e).__name__, str(e) or type(e).__name__, traceback.format_exc()))


if __name__ == "__dm_worker__":  # executed by runpy.run_path in the child process
    child_main(**_DM_JOB)  # noqa: F821 - injected by jobs.start through init_globals
