"""Shared set-up for the add-on tests (imported by tests/test_addon*.py; not a pytest conftest).

`load_addon()` imports the repository root as the package `domain_mapper` (as an installed
extension would be, minus the bl_ext prefix) so that the add-on's relative imports
(`from ..core import ...`) resolve, and registers it once.
"""
import importlib.util
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = "domain_mapper"


def load_addon():
    import bpy
    mod = sys.modules.get(PKG)
    if mod is None:
        spec = importlib.util.spec_from_file_location(
            PKG, os.path.join(ROOT, "__init__.py"), submodule_search_locations=[ROOT])
        mod = importlib.util.module_from_spec(spec)
        sys.modules[PKG] = mod
        spec.loader.exec_module(mod)
    if not hasattr(bpy.types, "DMAP_OT_map_domain") and not hasattr(bpy.ops.dmap, "map_domain") \
            or getattr(mod, "_test_registered", False) is False:
        try:
            mod.register()
        except ValueError:  # already registered
            pass
        mod._test_registered = True
    return mod


def reset():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture(autouse=True)
def clean():
    """Each test of a module that imports this fixture starts from an empty scene, an empty
    mapping cache and a registered add-on."""
    reset()
    load_addon().addon.cache.clear()
    yield


def mesh_state(obj):
    """Everything the add-on could touch, as comparable Python/numpy data."""
    me = obj.data
    n = len(me.vertices)
    co = np.empty(3 * n, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    seams = np.zeros(len(me.edges), dtype=bool)
    me.edges.foreach_get("use_seam", seams)
    lv = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", lv)
    keys = {}
    if me.shape_keys:
        for kb in me.shape_keys.key_blocks:
            a = np.empty(3 * n, dtype=np.float32)
            kb.data.foreach_get("co", a)
            keys[kb.name] = a.tobytes()
    uvs = {}
    for uvl in me.uv_layers:
        a = np.empty(2 * len(me.loops), dtype=np.float32)
        uvl.data.foreach_get("uv", a)
        uvs[uvl.name] = a.tobytes()
    attrs = sorted((a.name, a.domain, a.data_type) for a in me.attributes)
    props = sorted(obj.keys()) + sorted("mesh:" + k for k in me.keys())
    return {"co": co.tobytes(), "loops": lv.tobytes(), "seams": seams.tobytes(), "keys": keys,
            "uvs": uvs, "attrs": attrs, "props": props, "n_objects": None}


def key_coords(obj, name):
    me = obj.data
    a = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.shape_keys.key_blocks[name].data.foreach_get("co", a)
    return a.reshape(-1, 3).astype(np.float64)


def loop_tris(obj):
    me = obj.data
    me.calc_loop_triangles()
    m = len(me.loop_triangles)
    T = np.empty(3 * m, dtype=np.int32)
    L = np.empty(3 * m, dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", T)
    me.loop_triangles.foreach_get("loops", L)
    return T.reshape(-1, 3), L.reshape(-1, 3)


def flipped_on_sphere(S, T, center=None):
    """Triangles of the sphere image facing inward (orientation against the outward normal)."""
    c = S.mean(axis=0) if center is None else center
    a, b, d = S[T[:, 0]], S[T[:, 1]], S[T[:, 2]]
    nrm = np.cross(b - a, d - a)
    return int((np.einsum("ij,ij->i", nrm, (a + b + d) / 3 - c) <= 0).sum())


class Recorder:
    """Records calls (a stand-in for the window manager / workspace a window would give)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a))


def modal_harness(cls, task, methods, **attrs):
    """A modal operator of class `cls` driving `task` without a window: a stand-in `self` with the
    class's `methods` bound to it, reports collected, and a context of Recorders. (cls, op, ctx)."""
    import types
    op = types.SimpleNamespace(_task=task, _timer=None, reports=[], **attrs)
    op.report = lambda kind, msg: op.reports.append((set(kind), msg))
    for name in methods:
        setattr(op, name, types.MethodType(getattr(cls, name), op))
    op._cancelled = cls._cancelled
    ctx = types.SimpleNamespace(window_manager=Recorder(), workspace=Recorder(), screen=None)
    return cls, op, ctx


def uv_breaks(obj, poles):
    """Edges whose two sides disagree in 'DM Atlas' at an end that is not a pole (at a pole the
    longitude is undefined and every face has its own), by a plain per-loop walk."""
    me = obj.data
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers["DM Atlas"].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    sides = {}
    for p in me.polygons:
        ls = list(p.loop_indices)
        for i, l in enumerate(ls):
            nl = ls[(i + 1) % len(ls)]
            e = me.loops[l].edge_index
            a, b = me.loops[l].vertex_index, me.loops[nl].vertex_index
            sides.setdefault(e, []).append({a: uv[l], b: uv[nl]})
    out = set()
    for e, ss in sides.items():
        for v in me.edges[e].vertices:
            if v not in poles and any(np.abs(s[v] - ss[0][v]).max() > 1e-5 for s in ss[1:]):
                out.add(e)
    return out
