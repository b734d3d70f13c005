"""Build the Blender extension zips: dist/domain_mapper-<version>-<platform>.zip.

    python addon/build_extension.py [--platform linux-x64 ...] [--dist DIR] [--wheels DIR]

For each platform it downloads the scipy, tetgen==0.8.4, pytetwild==0.2.3, cholespy==2.2.0 and meshio (with its
pure-Python dependencies) wheels for cp311 (Blender 4.2-5.0)
and cp313 (Blender 5.1+), wherever they exist, with
`pip download --only-binary=:all: --no-deps --platform <tag> --python-version <v> --implementation cp`
into wheels/ (never numpy: Blender ships it), writes a manifest listing only that platform's
wheels, and zips __init__.py, the manifest, addon/ (minus this script), core/ and the wheels.
Needs network access to PyPI unless the wheels are already in wheels/.
Not part of the extension (excluded from the zip).
"""
import argparse
import fnmatch
import os
import re
import subprocess
import sys
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PLATFORMS = {
    # Blender platform -> pip platform tags (pip matches any of them)
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_12_0_arm64", "macosx_13_0_arm64",
                    "macosx_14_0_arm64", "macosx_15_0_arm64"],
}
PYTHONS = ("3.11", "3.13")
# scipy for cp311 stays on the version tested with Blender's numpy 1.26 (Blender 4.2-5.0).
# cholespy (sparse Cholesky for the membrane solvers; core falls back to SuperLU without it):
# cp311 wheels and cp312-abi3 wheels (used for cp313) exist for all three platforms.
# meshio (tet mesh files, core.io) is pure Python; it imports rich, which needs markdown-it-py,
# mdurl and pygments: one wheel each for every platform. threadpoolctl (pure Python) pins BLAS
# to one thread in the maps, so they do not depend on the thread count.
PURE = ["meshio==5.3.5", "rich==15.0.0", "markdown-it-py==4.4.0", "mdurl==0.1.2",
        "pygments==2.21.1", "threadpoolctl==3.8.0"]
# tetgen (TetGen 1.6, the conforming tets of the interior map): cp311 and abi3 wheels for all three.
REQUIREMENTS = {"3.11": ["scipy==1.17.1", "tetgen==0.8.4", "pytetwild==0.2.3", "cholespy==2.2.0"] + PURE,
                "3.13": ["scipy", "tetgen==0.8.4", "pytetwild==0.2.3", "cholespy==2.2.0"] + PURE}
EXCLUDE = ["__pycache__", "*.pyc", "build_extension.py"]


def version():
    with open(os.path.join(ROOT, "blender_manifest.toml"), encoding="utf-8") as f:
        return re.search(r'^version\s*=\s*"([^"]+)"', f.read(), re.M).group(1)


def _wheel_matches(name, platform, py):
    tags = PLATFORMS[platform]
    plat = name[:-4].split("-")[-1]
    pyt = name[:-4].split("-")[-3]
    abi = name[:-4].split("-")[-2]
    if plat == "any":                   # a pure-Python wheel fits every platform
        return "py3" in pyt.split(".")
    cp = "cp" + py.replace(".", "")
    ok_py = pyt == cp or (abi == "abi3" and pyt.startswith("cp3") and int(pyt[3:]) <= int(cp[3:]))
    if platform == "macos-arm64":
        ok_plat = any(p.endswith("arm64") and p.startswith("macosx") for p in plat.split("."))
    else:
        ok_plat = any(p in tags for p in plat.split("."))
    return ok_py and ok_plat


def download(platform, wheel_dir, log=print):
    """Download (if missing) the platform's wheels into wheel_dir; return their file names."""
    os.makedirs(wheel_dir, exist_ok=True)
    found, missing = [], []
    for py in PYTHONS:
        for req in REQUIREMENTS[py]:
            pkg = req.split("==")[0].lower().replace("-", "_")   # as in wheel names
            have = [w for w in os.listdir(wheel_dir) if w.endswith(".whl") and
                    w.lower().startswith(pkg + "-") and _wheel_matches(w, platform, py) and
                    ("==" not in req or w.split("-")[1] == req.split("==")[1])]
            if not have:
                cmd = [sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:", "--no-deps",
                       "--python-version", py, "--implementation", "cp", "-d", wheel_dir]
                for tag in PLATFORMS[platform]:
                    cmd += ["--platform", tag]
                cmd.append(req)
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or [""]
                    log(f"  {platform} cp{py}: no wheel for {req} ({tail[0]})")
                have = [w for w in os.listdir(wheel_dir) if w.endswith(".whl") and
                        w.lower().startswith(pkg + "-") and _wheel_matches(w, platform, py) and
                        ("==" not in req or w.split("-")[1] == req.split("==")[1])]
            if not have:
                missing.append((py, req))
            # the newest matching version only
            have.sort(key=lambda w: [int(x) if x.isdigit() else x for x in re.split(r"[.]", w.split("-")[1])])
            if have and have[-1] not in found:
                found.append(have[-1])
    return sorted(found), missing


def manifest_for(platform, wheels):
    with open(os.path.join(ROOT, "blender_manifest.toml"), encoding="utf-8") as f:
        text = f.read()
    text = re.sub(r"^platforms\s*=.*$", f'platforms = ["{platform}"]', text, flags=re.M)
    wl = ",\n".join(f'  "./wheels/{w}"' for w in wheels)
    text = re.sub(r"^wheels\s*=.*$", "wheels = [\n" + wl + ",\n]" if wheels else "wheels = []",
                  text, flags=re.M)
    return text


def _excluded(rel):
    parts = rel.replace(os.sep, "/").split("/")
    return any(fnmatch.fnmatch(p, pat) for p in parts for pat in EXCLUDE)


def build(platform, dist, wheel_dir, log=print):
    wheels, missing = download(platform, wheel_dir, log=log)
    if not any(w.startswith("scipy-") for w in wheels):
        raise SystemExit(f"{platform}: could not get a scipy wheel (network to PyPI needed): {missing}")
    os.makedirs(dist, exist_ok=True)
    out = os.path.join(dist, f"domain_mapper-{version()}-{platform}.zip")
    tmp = out + ".part"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        z.write(os.path.join(ROOT, "__init__.py"), "__init__.py")
        z.writestr("blender_manifest.toml", manifest_for(platform, wheels))
        for top in ("addon", "core"):
            for dp, dns, fns in os.walk(os.path.join(ROOT, top)):
                dns[:] = [d for d in dns if not _excluded(d)]
                for fn in sorted(fns):
                    rel = os.path.relpath(os.path.join(dp, fn), ROOT)
                    if not _excluded(rel) and fn.endswith((".py", ".txt", ".md", ".json")):
                        z.write(os.path.join(dp, fn), rel.replace(os.sep, "/"))
        for w in wheels:
            z.write(os.path.join(wheel_dir, w), "wheels/" + w, compress_type=zipfile.ZIP_STORED)
    os.replace(tmp, out)
    log(f"{out}: {len(wheels)} wheels ({', '.join(wheels)})")
    if not any(w.startswith("pytetwild-") for w in wheels):
        log(f"  note: no pytetwild for {platform}: interior features will say they are unavailable")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--platform", action="append", choices=sorted(PLATFORMS))
    ap.add_argument("--dist", default=os.path.join(ROOT, "dist"))
    ap.add_argument("--wheels", default=os.path.join(ROOT, "wheels"))
    a = ap.parse_args(argv)
    return [build(p, a.dist, a.wheels) for p in (a.platform or list(PLATFORMS))]


if __name__ == "__main__":
    main()
