"""Test session: build-or-take the extension zip, install and enable it headless, test the installed module.

Every test starts from a fresh empty file (autouse fixture ``fresh_file``). The installed package is the
``fab`` fixture (``bl_ext.user_default.fabrica``); tests never import the source tree directly.
"""
import importlib
import os
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "tests"
OUT.mkdir(parents=True, exist_ok=True)

_user = tempfile.mkdtemp(prefix="fabrica-user-")
os.environ["BLENDER_USER_RESOURCES"] = _user

import bpy  # noqa: E402  (after BLENDER_USER_RESOURCES)

bpy.utils.expose_bundled_modules()

from helpers import install_extension  # noqa: E402

FAB, _ZIP = install_extension(ROOT)


@pytest.fixture(scope="session")
def fab():
    return FAB


@pytest.fixture(scope="session")
def FabricaError(fab):
    """The installed package's error class (the one its messages to the user are raised as)."""
    return importlib.import_module(fab.__name__ + ".addon.errors").FabricaError


@pytest.fixture(autouse=True)
def fresh_file():
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def tmp_out(request):
    """A per-test folder under out/tests, kept after the run for looking at the images."""
    d = OUT / request.node.name.replace("/", "_").replace("[", "_").replace("]", "")
    d.mkdir(parents=True, exist_ok=True)
    return d
