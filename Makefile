# The README's two commands are `make run` and `make test`; both set up first (idempotent).
.PHONY: setup run test bench clean

setup:
	@bash scripts/setup.sh

run: setup
	.venv/bin/airint run

test: setup
	.venv/bin/python -m pytest

bench: setup
	.venv/bin/airint bench --out bench/results.json

clean:
	rm -rf var test-artifacts .pytest_cache
