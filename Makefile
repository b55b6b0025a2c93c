# The two commands of the README. Both install what they need first.
.PHONY: setup demo test

setup:
	bash scripts/setup.sh

# Texture the bundled example (spot the cow) with tiny models on the CPU.
demo: setup
	castex texture examples/spot/spot.obj "a cow" -o runs/spot-smoke --preset smoke

test: setup
	python -m pytest -q
