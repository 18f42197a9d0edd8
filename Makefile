# cospa_ros: `make demo` trains COSPA on the shipped archive; `make test` runs the suite.
# Both set up the virtual environment first (Python 3.12, pinned wheels, no apt ROS).
VENV := .venv
STAMP := $(VENV)/.installed
PYTHON := $(VENV)/bin/python

.PHONY: demo test lint venv clean bags chromium results-doc

venv: $(STAMP)

$(STAMP): requirements.txt setup.py
	@PY=$$(scripts/find_python.sh) && { [ -x $(PYTHON) ] || "$$PY" -m venv $(VENV); }
	$(PYTHON) -m pip install --quiet --upgrade pip
	$(PYTHON) -m pip install --quiet -r requirements.txt
	$(PYTHON) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cospa demo

test: $(STAMP) chromium
	$(VENV)/bin/ruff check .
	$(PYTHON) -m pytest -q -n 2 --dist loadfile --durations=15 tests

# The HTML report's test renders it in headless Chromium; where it cannot be installed, that
# test skips and the rest runs.
chromium:
	@scripts/install_chromium.sh || true

bags: $(STAMP)
	$(VENV)/bin/cospa bags generate --task goal2d --out bags/goal2d --deployments 150 --force

# docs/results.md is generated from results/*.json and the narrative in docs/results/*.md; the
# script needs only the standard library (`--check` says whether the file is stale, and
# tests/test_results_doc.py runs that in the suite).
results-doc:
	$(PYTHON) scripts/results_doc.py

clean:
	rm -rf $(VENV) build install log .pytest_cache
