"""Packaging: the manifest follows the extension schema, and the built linux zip installs into a
throwaway user profile (HOME in a temp dir, in a subprocess) and its operators run from there."""
import json
import os
import re
import subprocess
import sys
import textwrap
import tomllib
import zipfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPDX = re.compile(r"^SPDX:[A-Za-z0-9.+-]+$")
PLATFORMS = {"windows-x64", "windows-arm64", "macos-x64", "macos-arm64", "linux-x64"}


def check_manifest(m, zip_names=None):
    """The documented schema 1.0.0 (docs.blender.org/manual/en/latest/advanced/extensions)."""
    for k in ("schema_version", "id", "version", "name", "tagline", "maintainer", "type",
              "blender_version_min", "license"):
        assert k in m, f"manifest lacks {k}"
    assert m["schema_version"] == "1.0.0"
    assert m["id"] == "domain_mapper" and re.match(r"^[a-z][a-z0-9_]*$", m["id"])
    assert re.match(r"^\d+\.\d+\.\d+$", m["version"])
    assert m["type"] == "add-on"
    assert len(m["tagline"]) <= 64 and m["tagline"][-1] not in ".!?,;:"
    assert m["blender_version_min"] == "4.2.0"
    assert m["license"] == ["SPDX:GPL-3.0-or-later"] and all(SPDX.match(x) for x in m["license"])
    assert set(m.get("platforms", [])) <= PLATFORMS and m.get("platforms")
    for reason in m.get("permissions", {}).values():
        assert len(reason) <= 64 and reason[-1] not in ".!?"
    assert "bl_info" not in open(os.path.join(ROOT, "__init__.py")).read()
    for w in m.get("wheels", []):
        assert w.startswith("./wheels/") and w.endswith(".whl")
        assert not os.path.basename(w).startswith("numpy-")
        if zip_names is not None:
            assert w[2:] in zip_names, f"{w} listed but not in the zip"


def test_source_manifest_schema():
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
        m = tomllib.load(f)
    check_manifest(m)
    assert set(m["platforms"]) == {"linux-x64", "windows-x64", "macos-arm64"}


def _blender_ext_cli():
    import bpy  # the bpy module ships Blender's own extension CLI
    f = os.path.join(bpy.utils.system_resource('SCRIPTS'), "addons_core", "bl_pkg", "cli", "blender_ext.py")
    return f if os.path.exists(f) else None


def _validate(path):
    cli = _blender_ext_cli()
    assert cli, "Blender's blender_ext.py (extension validator) not found in the bpy module"
    r = subprocess.run([sys.executable, cli, "validate", path], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr


def test_source_manifest_passes_blender_validator():
    _validate(ROOT)


def _build_linux(tmp_path):
    dist = os.path.join(ROOT, "dist")
    name = None
    if os.path.isdir(dist):
        zips = [z for z in os.listdir(dist) if z.endswith("-linux-x64.zip")]
        if zips:
            name = os.path.join(dist, sorted(zips)[-1])
    if name and os.path.getmtime(name) >= max(
            os.path.getmtime(os.path.join(dp, f)) for top in ("addon", "core")
            for dp, _, fs in os.walk(os.path.join(ROOT, top)) for f in fs if f.endswith(".py")):
        return name
    r = subprocess.run([sys.executable, os.path.join(ROOT, "addon", "build_extension.py"),
                        "--platform", "linux-x64", "--dist", str(tmp_path / "dist")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, ("building the extension failed (the wheels download needs PyPI):\n"
                               + r.stdout + r.stderr)
    return str(tmp_path / "dist" / next(z for z in os.listdir(tmp_path / "dist") if z.endswith(".zip")))


def run_in_fresh_profile(tmp_path, script_text, *args):
    """Run script_text with bpy in a fresh user profile (HOME in tmp_path); its RESULT line."""
    home = tmp_path / "home"
    home.mkdir()
    script = tmp_path / "script.py"
    script.write_text(script_text)
    env = dict(os.environ, HOME=str(home))
    env.pop("BLENDER_USER_RESOURCES", None)
    env.pop("PYTHONPATH", None)
    r = subprocess.run([sys.executable, str(script), *args], env=env,
                       capture_output=True, text=True, timeout=600, cwd=str(tmp_path))
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and line, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(line[0][7:])


INSTALL_SCRIPT = textwrap.dedent(r'''
    import json, sys, time
    def main():
        import bpy
        out = {}
        r = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default",
                                                     enable_on_install=True)
        out["install"] = sorted(r)
        pkg = "bl_ext.user_default.domain_mapper"
        out["modules"] = sorted(m for m in sys.modules if m.startswith(pkg))
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
        obj = bpy.context.active_object
        out["map"] = sorted(bpy.ops.dmap.map_domain())
        out["keys"] = [k.name for k in obj.data.shape_keys.key_blocks]
        out["uvs"] = [u.name for u in obj.data.uv_layers]
        out["report"] = json.loads(obj["dm_report"])["surface"]["flipped"]
        api = sys.modules[pkg + ".addon.api"]
        out["cache_dir"] = api.cache_dir()
        out["animate"] = sorted(bpy.ops.dmap.animate_morph(frame_start=1, frame_end=20))
        out["export"] = sorted(bpy.ops.dmap.export_atlas(filepath=sys.argv[2]))
        bpy.ops.mesh.primitive_cube_add(location=(3, 0, 0))
        cube = bpy.context.active_object
        bpy.context.view_layer.objects.active = obj
        out["morph"] = sorted(bpy.ops.dmap.morph_to_target(target=cube.name))
        # the worker process from the installed copy
        jobs = sys.modules[pkg + ".addon.jobs"]
        core = sys.modules[pkg + ".core"]
        arrays, args = api.job_args(obj, {})
        st = jobs.start("map", args, core_module=core).wait(timeout=120)
        out["job"] = [st[2], type(st[3]).__name__ if not isinstance(st[3], dict) else "ok"]
        out["job_is_installed_core"] = type(st[3]["surface"]).__module__.startswith(pkg)
        out["pytetwild"] = sys.modules[pkg + ".addon.worker"].has_pytetwild()
        out["linalg"] = sys.modules[pkg + ".core.linalg"].BACKEND
        if out["pytetwild"]:
            out["interior"] = sorted(bpy.ops.dmap.map_domain(interior=True))
            out["path"] = sorted(bpy.ops.dmap.plan_path(start=(-0.5, 0, 0), end=(0.5, 0.2, 0)))
        print("RESULT " + json.dumps(out))
    if __name__ == "__main__":
        main()
''')


def test_install_built_zip_and_run(tmp_path):
    z = _build_linux(tmp_path)
    with zipfile.ZipFile(z) as zf:
        names = set(zf.namelist())
        m = tomllib.loads(zf.read("blender_manifest.toml").decode())
    check_manifest(m, names)
    _validate(z)
    assert m["platforms"] == ["linux-x64"]
    assert {"__init__.py", "addon/__init__.py", "addon/jobs.py", "core/__init__.py"} <= names
    assert "addon/build_extension.py" not in names
    assert not any(n.startswith(("tests/", "demo_scenes/", "bench/")) or "__pycache__" in n for n in names)
    wheels = [os.path.basename(w) for w in m["wheels"]]
    assert any(w.startswith("scipy-") and "cp311" in w for w in wheels)
    assert any(w.startswith("pytetwild-0.2.3-") for w in wheels)
    assert any(w.startswith("cholespy-2.2.0-") for w in wheels)
    assert any(w.startswith("tetgen-0.8.4-") for w in wheels)
    assert any(w.startswith("meshio-5.3.5-") for w in wheels)
    assert all("linux" in w or w.endswith("-none-any.whl") for w in wheels)   # or pure Python
    out = run_in_fresh_profile(tmp_path, INSTALL_SCRIPT, z, str(tmp_path / "atlas.svg"))
    home = tmp_path / "home"
    assert out["install"] == ["FINISHED"]
    assert "bl_ext.user_default.domain_mapper.addon.operators" in out["modules"]
    assert out["map"] == ["FINISHED"] and out["report"] == 0
    assert out["keys"] == ["Basis", "DM Sphere"] and "DM Atlas" in out["uvs"]
    assert out["cache_dir"].startswith(str(home)) and "extensions" in out["cache_dir"]
    assert out["animate"] == ["FINISHED"] and out["export"] == ["FINISHED"] and out["morph"] == ["FINISHED"]
    assert os.path.getsize(tmp_path / "atlas.svg") > 1000
    assert out["job"] == [True, "ok"] and out["job_is_installed_core"]
    assert out["linalg"] == "cholespy"
    if out["pytetwild"]:
        assert out["interior"] == ["FINISHED"] and out["path"] == ["FINISHED"]
    # nothing was written into the installed extension folder except what Blender put there
    ext = home / ".config" / "blender"
    installed = [p for p in ext.rglob("domain_mapper") if p.is_dir() and "user_default" in p.parts
                 and ".user" not in p.parts]
    assert installed
    files = {str(p.relative_to(installed[0])) for p in installed[0].rglob("*") if p.is_file()
             and "__pycache__" not in p.parts}
    assert files <= names | {".blender_ext/index.json"}, files - names
