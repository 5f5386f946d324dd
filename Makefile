# Shortcuts for developers; the README's two commands do not need make.
.PHONY: setup serve test lint format bench

setup:
	bash .ci/setup

serve:
	.venv/bin/exoassist serve

test:
	.venv/bin/python -m pytest

lint:
	.venv/bin/ruff check . && .venv/bin/ruff format --check .

format:
	.venv/bin/ruff format . && .venv/bin/ruff check --fix .

bench:
	for f in bench/bench_*.py; do echo "== $$f"; .venv/bin/python $$f || exit 1; done
