# make demo: the main job end to end on the embedded simulator.  make test: the test suite.
# Both set up .venv on first use (CPU PyTorch from torch==2.13.0, then the project with its test
# and ray extras).
PY      := .venv/bin/python
STAMP   := .venv/.installed
DEMO    ?= demo

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,ray]'  # ray: CI runs the --executor ray tests on a local Ray
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	rm -rf $(DEMO)  # from scratch: a demo left by an older version would be refused as other arguments
	.venv/bin/nrc-data collect --out $(DEMO)/frames --scenes 4 --videos-per-scene 2 --actions 50 --seed 0 --workers 2
	.venv/bin/nrc-data verify $(DEMO)/frames
	.venv/bin/nrc-data stats $(DEMO)/frames
	.venv/bin/nrc-data shard $(DEMO)/frames --out $(DEMO)/pairs --window 5 --max-angle 30 --pairs-per-shard 200 --workers 2
	.venv/bin/nrc-data verify $(DEMO)/pairs
	.venv/bin/nrc-data stats $(DEMO)/pairs
	.venv/bin/nrc-data preview $(DEMO)/pairs --out $(DEMO)/preview.png --n 16
	.venv/bin/nrc-model train --shards $(DEMO)/pairs --out $(DEMO)/run --preset small --steps 300
	.venv/bin/nrc-model curves $(DEMO)/run
	.venv/bin/nrc-model codebook --checkpoint $(DEMO)/run/checkpoints/last.pt --frames $(DEMO)/frames --split-from $(DEMO)/pairs --out $(DEMO)/codebook.png
	.venv/bin/nrc-model segment --checkpoint $(DEMO)/run/checkpoints/last.pt --frames $(DEMO)/frames --split-from $(DEMO)/pairs --split test --out $(DEMO)/seg --verbose
	.venv/bin/nrc-model depth-order --checkpoint $(DEMO)/run/checkpoints/last.pt --frames $(DEMO)/frames --split-from $(DEMO)/pairs --split test --pairs 2000 --out $(DEMO)/depth_order.json
	.venv/bin/nrc-model report --segment $(DEMO)/seg --depth-order $(DEMO)/depth_order.json

bench: $(STAMP)
	$(PY) -m pytest -q -m slow  # the scale tests every CI run leaves out (a benchmark's run end to end)
	$(PY) benchmarks/collect.py
	$(PY) benchmarks/shard.py
	$(PY) -m pip install -q pillow  # the loader benchmark's naive baseline reads files with PIL
	$(PY) benchmarks/loader.py
	$(PY) benchmarks/train.py

clean:
	rm -rf $(DEMO) .venv
