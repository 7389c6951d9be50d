"""One extension zip per Blender platform (issue 19 A): `make build` made all of them with Blender's own tool
(--split-platforms) and validated each; here every zip is checked to hold, for each transfer syntax, the decoder
wheel whose platform tags fit that zip, for every Python the supported Blenders run, and nothing for another
platform; the zip this platform installs really decodes with its bundled wheel."""
import importlib
import os
import re
import subprocess
import sys
import tomllib
import zipfile

import pytest

from conftest import ROOT, _ZIP

PLATFORMS = ("linux-x64", "macos-arm64", "macos-x64", "windows-x64")
PYTHONS = ((3, 11), (3, 13))  # Blender 4.5 .. 5.1 / 5.2+
BPY = next((ROOT / ".venv" / "lib").glob("python*/site-packages/bpy/[0-9]*"))
CLI = BPY / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def _manifest():
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def _version():
    return _manifest()["version"]


def _zip(platform):
    return ROOT / "dist" / f"fabrica-{_version()}-{platform.replace('-', '_')}.zip"


def _cli():
    """Blender's own extension tool as a module (its wheel-tag helpers: what build and install use)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("fabrica_test_blender_ext", CLI)
    m = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = m
    spec.loader.exec_module(m)
    return m


def _fits_python(cli, wheel, py):
    """The installer's rule (bl_pkg `_extensions_wheel_filter_for_this_system`): the exact CPython, or a
    stable-ABI wheel for this major version built for an older minor."""
    tag, abi = wheel[:-4].split("-")[-3:-1]
    for v in cli.python_versions_from_wheel_python_tag(tag):
        if (len(v) == 1 and v[0] == py[0]) or tuple(v) == py:
            return True
        if (py[0],) in cli.python_versions_from_wheel_abi_tag(abi, stable_only=True) and py >= tuple(v):
            return True
    return False


def _fits_platform(cli, wheel, platform):
    return cli.blender_platform_compatible_with_wheel_platform(platform, wheel[:-4].split("-")[-1])


@pytest.fixture(scope="module")
def cli():
    return _cli()


@pytest.mark.parametrize("platform", PLATFORMS)
def test_each_platform_zip_holds_the_decoders_that_fit_it(cli, platform, fab):
    z = _zip(platform)
    assert z.exists(), f"{z} is missing: `make build` makes one zip per platform"
    codecs = importlib.import_module(fab.__name__ + ".addon.readers.dicom_codecs")
    with zipfile.ZipFile(z) as zf:
        names = zf.namelist()
        inner = tomllib.loads(zf.read("blender_manifest.toml").decode())
        wheels = [n.split("/")[-1] for n in names if n.endswith(".whl")]
        gen = inner["build"]["generated"]  # what Blender's split build wrote for this zip (it overrides the top)
        assert gen["platforms"] == [platform]
        assert sorted(w.split("/")[-1] for w in gen["wheels"]) == sorted(wheels)
        # nothing for another platform
        for w in wheels:
            assert _fits_platform(cli, w, platform), (platform, w)
        # every pure reader wheel of the source manifest is there
        pure = [w.split("/")[-1] for w in _manifest()["wheels"] if w.endswith("-none-any.whl")]
        assert set(pure) <= set(wheels)
        # each syntax: its decoder's wheel, for every Python of the supported Blenders, with a native module
        # built for this platform inside
        need = {"pydicom": sorted(codecs.NATIVE), "imagecodecs": sorted(codecs.SYNTAXES)}
        for dist, uids in need.items():
            for py in PYTHONS:
                fit = [w for w in wheels if w.split("-")[0].lower() == dist and _fits_python(cli, w, py)]
                assert len(fit) == 1, (platform, py, dist, uids, wheels)
            if dist == "imagecodecs":
                with zipfile.ZipFile(zf.open(f"wheels/{fit[0]}")) as wz:
                    mods = {n.split("/")[1].split(".")[0][1:]: n for n in wz.namelist()
                            if re.match(r"imagecodecs/_[a-z0-9]+\.(abi3\.so|pyd)$", n)}
                suffix = ".pyd" if platform == "windows-x64" else ".so"
                for uid in uids:  # a native module of the syntax's decoders (in the plugin's order) is there
                    options = codecs.MODULES[codecs.SYNTAXES[uid]]
                    have = [m for m in options if m in mods and mods[m].endswith(suffix)]
                    assert have, (platform, uid, options, sorted(mods))


def test_every_zip_passes_blenders_validation():
    for platform in PLATFORMS:
        r = subprocess.run([sys.executable, str(CLI), "validate", str(_zip(platform))], capture_output=True,
                           text=True)
        assert r.returncode == 0, (platform, r.stdout, r.stderr)


def test_the_installed_zip_is_this_platforms_and_decodes_with_its_bundled_wheel(fab):
    """The suite installed this platform's zip; Blender's installer put its imagecodecs wheel into the user's
    extension site-packages (the test venv has none: conftest), and the decoder plugin uses it."""
    import imagecodecs
    assert _ZIP.name.endswith({"linux": "linux_x64.zip", "darwin": "macos_arm64.zip" if os.uname().machine ==
                               "arm64" else "macos_x64.zip", "win32": "windows_x64.zip"}[sys.platform])
    assert os.environ["BLENDER_USER_RESOURCES"] in imagecodecs.__file__, imagecodecs.__file__
    pinned = [ln.split("==")[1] for ln in (ROOT / "requirements-wheels.txt").read_text().splitlines()
              if ln.startswith("imagecodecs==")]
    assert imagecodecs.__version__ == pinned[0]
    codecs = importlib.import_module(fab.__name__ + ".addon.readers.dicom_codecs")
    assert all(codecs.is_available(u) for u in codecs.SYNTAXES)


def test_blenders_installer_filter_keeps_the_decoder_wheel_here(fab):
    """Blender's own wheel filter (bl_pkg) for this Blender's Python and platform keeps the zip's decoder wheel;
    _fits_python agrees with it here (and so stands for it for the other Python of the range)."""
    cli = _cli()
    bl_pkg = importlib.import_module("bl_pkg.bl_extension_ops")
    with zipfile.ZipFile(_ZIP) as zf:
        wheels = ["./wheels/" + n.split("/")[-1] for n in zf.namelist() if n.endswith(".whl")]
    kept = bl_pkg._extensions_wheel_filter_for_this_system(wheels)
    assert any("imagecodecs" in w for w in kept) and len(kept) == len(wheels)
    here = sys.version_info[:2]
    for w in wheels:
        assert _fits_python(cli, w.split("/")[-1], here)


@pytest.mark.parametrize("platform", PLATFORMS)
def test_the_zip_carries_only_what_users_run(platform):
    """The extension's own files and its wheels: no tests, tools, docs, samples, venvs or git files (a git
    worktree's .git is a file, not the directory the manifest excluded)."""
    with zipfile.ZipFile(_zip(platform)) as zf:
        tops = {n.split("/")[0] for n in zf.namelist()}
    assert tops <= {"__init__.py", "blender_manifest.toml", "README.md", "LICENSE", "addon", "operators",
                    "gpu_shaders", "wheels"}, sorted(tops)
    assert {"addon", "operators", "gpu_shaders", "wheels", "__init__.py", "blender_manifest.toml"} <= tops
