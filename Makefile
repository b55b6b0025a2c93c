# The two commands of the README.
#   make demo  pip only (no apt, npm, Blender or root): installs castex into the current
#              Python environment and textures the bundled example with the `smoke` preset.
#   make test  installs everything the test suite drives (scripts/setup.sh: apt, npm, bpy),
#              then runs it with --require-tools: a tool that set-up should have installed
#              and that is missing FAILS its tests instead of skipping them.
.PHONY: setup demo test blender-addon

PYTHON ?= python

setup:
	bash scripts/setup.sh

# Texture spot the cow with tiny randomly initialised models on the CPU (no weights, a few minutes).
demo:
	$(PYTHON) -m pip install -q -e .
	$(PYTHON) -m castex.cli texture examples/spot/spot.obj "a cow" -o runs/spot-smoke --preset smoke
	@echo "open runs/spot-smoke/report.html"

test: setup
	$(PYTHON) -m pytest -q --require-tools

# The Blender extension zip (dist/castex_blender-<version>.zip; docs/blender.md).
blender-addon:
	$(PYTHON) -m castex.integrations.blender build -o dist
