# Fabrica developer commands. Every target installs what it needs (tools/setup.sh) on a fresh machine.
PY := .venv/bin/python
BLENDER_EXT := .venv/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/bl_pkg/cli/blender_ext.py
VALID_TAGS := .venv/lib/python3.11/site-packages/bpy/5.0/scripts/modules/_bpy_internal/extensions/tags.py
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
ZIP := dist/fabrica-$(VERSION).zip

.PHONY: setup build validate test demo bench report clean

setup:
	@bash tools/setup.sh

build: setup
	@mkdir -p dist
	@rm -f $(ZIP)
	$(PY) $(BLENDER_EXT) build --source-dir . --output-filepath $(ZIP) --valid-tags=$(VALID_TAGS)
	$(PY) $(BLENDER_EXT) validate $(ZIP)

validate: setup
	$(PY) $(BLENDER_EXT) validate . --valid-tags=$(VALID_TAGS)

test: build
	FABRICA_ZIP=$(ZIP) $(PY) -m pytest -c tests/pytest.ini -q tests $(PYTEST_ARGS)

demo: build
	FABRICA_ZIP=$(ZIP) $(PY) tools/demo.py
	FABRICA_ZIP=$(ZIP) $(PY) tools/gallery_xsection.py
	FABRICA_ZIP=$(ZIP) $(PY) tools/gallery_unsharp.py
	FABRICA_ZIP=$(ZIP) $(PY) tools/gallery_meshes.py

bench: build
	$(PY) -m pip install -q -r requirements-bench.txt
	FABRICA_ZIP=$(ZIP) $(PY) tools/bench.py

report: build
	$(PY) -m pip install -q -r requirements-bench.txt
	FABRICA_ZIP=$(ZIP) $(PY) tools/report.py

clean:
	rm -rf dist out .pytest_cache
