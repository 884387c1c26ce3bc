# The two commands of the README: `make demo` (set up + run the synthetic default) and `make test`.
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean gpu-check mutation

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/neurocs-pipeline run --stages all

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -rs

bench: $(STAMP)
	for b in bench/bench_*.py; do [ $$b = bench/bench_student.py ] || $(VENV)/bin/python $$b || exit 1; done

# Mutation testing of stage 4's variants, the cache key and the evaluator (docs/MUTATION.md; ~1 h on 2 cores).
mutation: $(STAMP)
	$(VENV)/bin/pip install -q -e ".[mutation]"
	bash scripts/mutation.sh

# On a machine with an NVIDIA GPU: CUDA torch into .venv, then CUDA tests, tiny pipeline CUDA vs CPU, PnP,
# NCCL DDP, GPU throughput; one table in runs/gpu_check.md; non-zero on a mismatch. No GPU: one line, exit 0.
gpu-check:
	bash scripts/gpu_check.sh
