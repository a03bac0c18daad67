# The README's two commands are `make run` and `make test`; both set up first (idempotent).
.PHONY: setup run test bench clean base-model base-model-fpn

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

# Retrain the committed base detector (models/base/aquarium-mnv2.pt + MODEL_CARD.md) in two stages:
# heads on frozen ImageNet features (~13 min on 2 CPU threads), then the last MobileNetV2 stage
# with them (~21 min). The first stage's checkpoint stays in var/.
base-model: setup
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --iters 2400 --batch 4 --optimizer adamw --lr 0.001 --reduce pca --threads 2 --out var/base-stage1.pt --card var/base-stage1.md
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --init var/base-stage1.pt --tune-from 14 --schedule cosine --iters 1500 --batch 4 --lr 0.0001 --threads 2

# The multi-scale candidate (models/base/aquarium-mnv2-fpn.pt + aquarium-mnv2-fpn.md): a feature pyramid over the
# frozen ImageNet strides 8/16/32, aspect kept, trained on cached maps (~10 min caching + ~40 min on 2 CPU threads).
# Interrupted? Run it again with RESUME=--resume: it continues from models/base/aquarium-mnv2-fpn.pt.resume.
base-model-fpn: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --neck fpn --input-size 448 --scales 384 448 512 --iters 1500 --batch 4 --optimizer adamw --lr 0.001 --schedule cosine --threads 2 --out models/base/aquarium-mnv2-fpn.pt --card models/base/aquarium-mnv2-fpn.md --log-file var/base-model-fpn.log $(RESUME)
