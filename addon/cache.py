"""The mapping of an object: its options, the core run (in the worker), and the mapping cache
(in memory while Blender runs, and as .npz files in the extension's user folder), keyed by the mesh
data and the options."""
import hashlib
import json
import os
import tempfile

import bpy
import numpy as np

from .. import core
from . import worker
from .mesh_data import MapError, MeshArrays, mesh_fingerprint, pole_vertices

ROOT_PACKAGE = __name__.rsplit(".", 2)[0]     # "bl_ext.<repo>.domain_mapper" when installed

DEFAULT_OPTIONS = {"axis": "AUTO", "pole_source": "AUTO", "pole_group": "", "cap_layers": 3,
                   "area_ratio": 1.0, "relax": True, "relax_time": 0.0, "interior": False, "tet_edge_length": 0.05,
                   "time_budget": 120.0}

_MEMORY = {}          # cache key -> result dict (while Blender runs)
_MEMORY_MAX = 8


def clear():
    """Forget the mappings held in memory (the .npz files in the cache folder stay)."""
    _MEMORY.clear()


def normalize_options(options=None):
    o = dict(DEFAULT_OPTIONS)
    o.update({k: v for k, v in (options or {}).items() if k in DEFAULT_OPTIONS})
    o["cap_layers"] = int(o["cap_layers"])
    o["area_ratio"] = float(o["area_ratio"])
    o["relax"] = bool(o["relax"])
    o["relax_time"] = max(float(o["relax_time"]), 0.0)
    o["interior"] = bool(o["interior"])
    o["tet_edge_length"] = float(o["tet_edge_length"])
    o["time_budget"] = float(o["time_budget"])
    return o


def core_surface_options(obj, options, arrays):
    o = normalize_options(options)
    axis = None if o["axis"] == "AUTO" else o["axis"].lower()
    return {"axis": axis, "poles": pole_vertices(obj, o, arrays), "cap_layers": o["cap_layers"],
            "area_ratio": o["area_ratio"], "relax": o["relax"],
            # 0: automatic (core.map_surface's default budget, which follows the time rule)
            "relax_time": o["relax_time"] or None}


def job_args(obj, options, arrays=None, surface=None):
    """Arguments of worker.compute('map', ...) for `obj` (arrays are taken now, on the main thread)."""
    arrays = arrays or MeshArrays(obj)
    o = normalize_options(options)
    opts = core_surface_options(obj, o, arrays)
    if o["interior"]:
        # fTetWild is not deterministic: its tets are kept in the user folder by input and
        # options, so mapping the same mesh again gives the same interior
        opts.update(interior=True, tet_edge_length=o["tet_edge_length"],
                    time_budget=o["time_budget"], tet_cache_dir=cache_dir())
    return arrays, {"vertices": arrays.vertices, "triangles": arrays.triangles, "options": opts,
                    "surface": surface}


def compute_map(obj, options, arrays=None, progress=None, surface=None):
    """Run the core synchronously. Returns (arrays, result dict with 'surface', 'domain')."""
    arrays, args = job_args(obj, options, arrays, surface)
    try:
        res = worker.compute(core, "map", args, progress=progress)
    except (core.MeshError, ValueError, RuntimeError, ImportError) as e:
        raise MapError(str(e)) from None
    return arrays, res


def cache_dir():
    try:
        return bpy.utils.extension_path_user(ROOT_PACKAGE, path="cache", create=True)
    except (ValueError, AttributeError):  # not running as an installed extension (tests)
        d = os.path.join(tempfile.gettempdir(), "domain_mapper_cache")
        os.makedirs(d, exist_ok=True)
        return d


def cache_key(arrays, options):
    o = normalize_options(options)
    h = hashlib.sha1(arrays.digest().encode())
    h.update(json.dumps(o, sort_keys=True).encode())
    return h.hexdigest()[:24]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist() if x.size <= 64 else f"array{x.shape}"
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, (int, float, str, bool)) or x is None:
        return x
    return str(x)


def _save_npz(path, result):
    arrays, meta = {}, {"classes": {}}
    for part in ("surface", "domain"):
        obj = result.get(part)
        if obj is None:
            continue
        meta["classes"][part] = type(obj).__name__
        meta[part] = {}
        for k, v in vars(obj).items():
            if k == "surface":
                continue
            if isinstance(v, np.ndarray) and v.dtype != object:
                arrays[f"{part}.{k}"] = v
            elif isinstance(v, (int, float, str, bool, dict, list, tuple, np.generic)) or v is None:
                meta[part][k] = _jsonable(v)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _load_npz(path):
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        out = {"surface": None, "domain": None}
        for part, cname in meta["classes"].items():
            cls = getattr(core, cname)
            state = {k: v for k, v in meta.get(part, {}).items() if not k.startswith("_")}
            for k in z.files:
                if k.startswith(part + "."):
                    state[k[len(part) + 1:]] = z[k]
            out[part] = worker.rebuild(cls, state)
    if out["domain"] is not None:
        out["domain"].__dict__["surface"] = out["surface"]
        out["domain"].to_ball(np.asarray(out["surface"].vertices[:1]))  # must be usable
    return out


def store_mapping(obj, arrays, result, options):
    o = normalize_options(options)
    key = cache_key(arrays, o)
    _MEMORY[key] = result
    while len(_MEMORY) > _MEMORY_MAX:
        _MEMORY.pop(next(iter(_MEMORY)))
    path = os.path.join(cache_dir(), key + ".npz")
    try:
        _save_npz(path, result)
        _prune_cache(cache_dir())
    except Exception as e:  # the cache is an optimisation; report but continue
        print(f"Domain Mapper: could not write the cache {path}: {e}")
    sm, dm = result["surface"], result.get("domain")
    rep = {"surface": _jsonable(getattr(sm, "report", {}) or {}),
           "domain": _jsonable(getattr(dm, "report", {}) or {}) if dm is not None else None,
           "seconds": float(result.get("seconds", 0.0)),
           "uv_clamped_loops": int(result.get("uv_clamped_loops", 0)),
           "vertices": int(len(arrays.vertices)), "triangles": int(len(arrays.triangles))}
    for user in mesh_users(obj):            # linked duplicates show the same outputs
        user["dm_options"] = json.dumps(o)
        user["dm_cache_key"] = key
        user["dm_report"] = json.dumps(rep)
    record_mesh(obj, "Map")
    return key


def mesh_users(obj):
    """obj and the other objects that share its mesh data."""
    return [obj] + [o for o in bpy.data.objects if o.data == obj.data and o != obj]


def record_mesh(obj, by):
    """Remember the mesh the outputs were written for (on every object sharing it)."""
    rec = json.dumps({"fingerprint": mesh_fingerprint(obj.data), "vertices": len(obj.data.vertices),
                      "by": by})
    for user in mesh_users(obj):
        user["dm_mesh"] = rec


def changed_since(obj):
    """None while obj's mesh is the one its outputs were written for; else what changed, as a
    sentence for the user."""
    try:
        rec = json.loads(obj.get("dm_mesh", "null"))
    except (TypeError, ValueError):
        rec = None
    if not rec or mesh_fingerprint(obj.data) == rec.get("fingerprint"):
        return None
    by = rec.get("by", "Map")
    return (f"the mesh changed since {by} ({rec.get('vertices', '?')} -> "
            f"{len(obj.data.vertices)} vertices); run {by} again")


def _prune_cache(d, keep=64):
    """Keep the newest `keep` mappings in the cache folder."""
    files = [os.path.join(d, f) for f in os.listdir(d) if f.endswith(".npz")]
    if len(files) > keep:
        files.sort(key=os.path.getmtime)
        for f in files[:-keep]:
            try:
                os.remove(f)
            except OSError:
                pass


def stored_options(obj):
    try:
        return normalize_options(json.loads(obj.get("dm_options", "{}")))
    except (TypeError, ValueError):
        return normalize_options()


def report_of(obj):
    try:
        return json.loads(obj.get("dm_report", "null"))
    except (TypeError, ValueError):
        return None


def get_mapping(obj, need_domain=False, options=None, progress=None):
    """The mapping of `obj` for its current mesh: from memory, the .npz cache, or recomputed
    (transparently, with the options of the last Map). Does not write anything on the mesh."""
    arrays = MeshArrays(obj)
    o = normalize_options(options if options is not None else stored_options(obj))
    cands = [dict(o, interior=True)] if need_domain else [o, dict(o, interior=True)]
    for c in cands:
        key = cache_key(arrays, c)
        res = _MEMORY.get(key)
        if res is None:
            path = os.path.join(cache_dir(), key + ".npz")
            if os.path.exists(path):
                try:
                    res = _load_npz(path)
                    _MEMORY[key] = res
                except Exception as e:
                    print(f"Domain Mapper: cache {path} unusable ({e}); recomputing")
                    res = None
        if res is not None and (res.get("domain") is not None or not need_domain):
            return arrays, res
    # recompute; reuse a cached surface map for the interior
    surf = None
    if need_domain:
        k0 = cache_key(arrays, dict(o, interior=False))
        if k0 in _MEMORY:
            surf = _MEMORY[k0]["surface"]
    c = cands[0]
    arrays, res = compute_map(obj, c, arrays=arrays, progress=progress, surface=surf)
    key = cache_key(arrays, c)
    _MEMORY[key] = res
    try:
        _save_npz(os.path.join(cache_dir(), key + ".npz"), res)
    except Exception as e:
        print(f"Domain Mapper: could not write the cache: {e}")
    return arrays, res
