# Thin wrappers over tasks.py, which needs nothing but Python.
.PHONY: help run test lint bench dist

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

dist:  ## the wheel and the sdist in dist/, with the web assets built in (setup.py)
	.venv/bin/python -m pip wheel --no-deps -w dist . \
	  && .venv/bin/python -c "from setuptools import build_meta; build_meta.build_sdist('dist')"
