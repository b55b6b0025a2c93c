# The two commands of the README.
#   make demo  pip only (no apt, npm, Blender or root): installs castex into the current
#              Python environment and textures the bundled example with the `smoke` preset.
#   make test  installs everything the test suite drives (scripts/setup.sh: apt, npm, bpy),
#              then runs it with --require-tools: a tool that set-up should have installed
#              and that is missing FAILS its tests instead of skipping them.
.PHONY: setup demo test blender-addon

# The active venv's interpreter when there is one, else `python`, else `python3` (Debian/Ubuntu ship only
# python3; `make: python: No such file or directory` was a newcomer's first error).
PYTHON ?= $(if $(VIRTUAL_ENV),$(VIRTUAL_ENV)/bin/python,$(if $(shell command -v python 2>/dev/null),python,python3))

setup:
	PYTHON=$(PYTHON) bash scripts/setup.sh

# Texture spot the cow with tiny randomly initialised models on the CPU (no weights, a few minutes).
demo:
	$(PYTHON) -m pip install -q -e .
	$(PYTHON) -m castex.cli texture examples/spot/spot.obj "a cow" -o runs/spot-smoke --preset smoke
	@echo "open runs/spot-smoke/report.html"

# Three pytest-xdist workers, on the 2-core machine too (tests/conftest.py keeps the tests that share a
# module's or the session's fixture on one worker): much of the suite waits on castex subprocesses, Prefect
# servers and Blender, so a third worker fills the cores (measured at 8733fb7: 1350 s with 3, 1483 s with 2).
# PYTEST_WORKERS=0 runs it in one process.
PYTEST_WORKERS ?= 3
test: setup
	$(PYTHON) -m pytest -q --require-tools -n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder

# The Blender extension zip (dist/castex_blender-<version>.zip; docs/blender.md).
blender-addon:
	$(PYTHON) -m castex.integrations.blender build -o dist
