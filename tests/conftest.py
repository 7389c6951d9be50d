"""Test session: build-or-take the extension zip, install and enable it headless, test the installed module.

Every test starts from a fresh empty file, every earlier background cache write landed (autouse fixture
``fresh_file``). The installed package is the
``fab`` fixture (``bl_ext.user_default.fabrica``); tests never import the source tree directly.
"""
import importlib
import importlib.util
import os
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "tests"
OUT.mkdir(parents=True, exist_ok=True)

# The test process must hold what a user's Blender holds (bpy, its bundled numpy, pytest) and nothing that
# would let a reader work here but not there: Pillow makes pydicom decode JPEG 2000, the decoder plugins decode
# what the extension may not bundle. Generators and oracles run in .venv-gen (helpers.run_gen).
_NOT_IN_BLENDER = ("PIL", "pylibjpeg", "openjpeg", "libjpeg", "jpeg_ls", "gdcm", "highdicom", "SimpleITK",
                   "slicerio", "imagecodecs", "blender_asset_tracer")
_extra = [m for m in _NOT_IN_BLENDER if importlib.util.find_spec(m) is not None]
if _extra:
    raise pytest.UsageError(f"the test venv holds {', '.join(_extra)}, which a user's Blender does not: the "
                            f"readers' tests would pass here and fail there. Remove them (they belong in "
                            f".venv-gen, requirements-gen.txt).")

_user = tempfile.mkdtemp(prefix="fabrica-user-")
os.environ["BLENDER_USER_RESOURCES"] = _user

import bpy  # noqa: E402  (after BLENDER_USER_RESOURCES)
import sys  # noqa: E402

# samples/ (the users' phantom generator, `python -m samples.generate`) is importable as ``samples``; appended, so
# nothing of the source tree shadows a module of tests/ (tests import the installed extension, never ``addon``).
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))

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
    """An empty file, with no background cache write of an earlier test still running (the caches share one folder
    and the read-back cache: a write landing mid-test would look like something this test made)."""
    FAB.addon.cache_writer.wait()
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def tmp_out(request):
    """A per-test folder under out/tests, kept after the run for looking at the images."""
    d = OUT / request.node.name.replace("/", "_").replace("[", "_").replace("]", "")
    d.mkdir(parents=True, exist_ok=True)
    return d


# Leaving the process. bpy 4.5's exit handlers can deadlock: a GPU worker thread (blender::gpu::GPUWorker, made by
# EEVEE's / the compositor's shader compilation) still waits on a condition variable that a static destructor
# (GlobalState::~GlobalState -> pthread_cond_destroy) then waits for, forever, after the last test has passed
# (seen in `make test-matrix` on bpy 4.5.0, gdb backtrace in docs/farm.md). Once pytest has printed its summary
# and closed its files there is nothing left to run, so the session leaves with its own exit status without the
# C++ static destructors.
_EXIT = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "status" in _EXIT and os.environ.get("FABRICA_TEST_NO_HARD_EXIT") != "1":
        import shutil
        import sys
        sys.stdout.flush()
        sys.stderr.flush()
        shutil.rmtree(_user, ignore_errors=True)  # os._exit skips atexit: the scratch user folder (~50 MB) goes here
        os._exit(_EXIT["status"])
