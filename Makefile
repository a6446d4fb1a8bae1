# Thin wrappers over tasks.py, which needs nothing but Python.
.PHONY: help run test lint bench

help:  ## list the targets
	@grep -E '^[a-z]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

run:  ## model the bundled example runs into out/examples/
	python3 tasks.py run

test:  ## the whole test suite
	python3 tasks.py test

lint:  ## ruff
	.venv/bin/ruff check . && .venv/bin/ruff format --check .

bench:  ## the benchmarks; figures are ratios against a baseline of the same run
	for b in bench/bench_*.py; do .venv/bin/python $$b || exit 1; done
