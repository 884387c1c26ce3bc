# The two commands of the README: `make demo` (set up + run the synthetic default) and `make test`.
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/neurocs-pipeline run --stages all

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -rs

bench: $(STAMP)
	for b in bench/bench_*.py; do $(VENV)/bin/python $$b || exit 1; done
