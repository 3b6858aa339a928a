# ClearField: `make demo` and `make test` are all a new clone needs.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO   := demo-out

.PHONY: demo demo-detect test bench lint docs clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The supervision app on the simulated cavity: open the address it prints (Ctrl-C stops it).
demo: $(STAMP)
	$(VENV)/bin/clearfield serve --scene cavity --injection top-left

# Detection alone on a simulated clip, with the overlay video (the earlier demo).
demo-detect: $(STAMP)
	rm -rf $(DEMO)
	$(VENV)/bin/clearfield sim export cavity --injection top-left --frames 150 --out $(DEMO)/cavity
	$(VENV)/bin/clearfield detect $(DEMO)/cavity/frames --overlay $(DEMO)/cavity-overlay.mp4 --masks $(DEMO)/cavity-masks.npz
	$(VENV)/bin/clearfield eval $(DEMO)/cavity/frames --truth $(DEMO)/cavity/truth.npz
	@echo "Simulated field: $(DEMO)/cavity/preview.mp4"
	@echo "Detector overlay: $(DEMO)/cavity-overlay.mp4"

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench

# The documentation site (docs/, mkdocs.yml) into site/.
docs: $(STAMP)
	$(PY) -m mkdocs build --strict

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache test-out site clearfield.db*
