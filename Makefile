# ClearField: `make demo` and `make test` are all a new clone needs.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO   := demo-out

.PHONY: demo test bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Detection on a simulated bleeding clip; the overlay video is what a surgeon would watch.
demo: $(STAMP)
	rm -rf $(DEMO)
	$(VENV)/bin/clearfield sim clip channel --out $(DEMO)/clip
	$(VENV)/bin/clearfield detect $(DEMO)/clip/frames --overlay $(DEMO)/overlay.mp4 --masks $(DEMO)/masks.npz
	$(VENV)/bin/clearfield eval $(DEMO)/clip/frames --truth $(DEMO)/clip/truth.npz
	@echo "Overlay video: $(DEMO)/overlay.mp4"

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
