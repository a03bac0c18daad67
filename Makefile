# The README's two commands are `make run` and `make test`; both set up first (idempotent).
.PHONY: setup run test bench clean base-model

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

# Retrain the committed base detector (models/base/aquarium-mnv2.pt + MODEL_CARD.md); ~30 min on 2 CPU threads.
base-model: setup
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --iters 2400 --batch 4 --optimizer adamw --lr 0.001 --reduce pca --threads 2
