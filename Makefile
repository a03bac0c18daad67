# The README's two commands are `make run` and `make test`; both set up first (idempotent).
.PHONY: setup run test bench clean base-model base-model-single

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

# Retrain the committed base detector (models/base/aquarium-mnv2-fpn.pt + aquarium-mnv2-fpn.md): a feature pyramid
# over the frozen ImageNet strides 8/16/32, aspect kept, trained on cached maps (~8 min caching + ~32 min on 2 CPU
# threads), its last layer also reading the ImageNet features (--semantic 1).
# Interrupted? Run it again with RESUME=--resume: it continues from models/base/aquarium-mnv2-fpn.pt.resume.
base-model: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --neck fpn --input-size 448 --scales 384 448 512 --iters 1500 --batch 4 --optimizer adamw --lr 0.001 --schedule cosine --semantic 1 --crop 96 --crop-top 30 --threads 2 --out models/base/aquarium-mnv2-fpn.pt --log-file var/base-model.log $(RESUME)

# The single-map model, the default until 2026-12-17 (models/base/aquarium-mnv2-single.pt + .md), in two stages:
# heads on frozen ImageNet features (~13 min on 2 CPU threads), then the last MobileNetV2 stage with them (~21 min).
base-model-single: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --iters 2400 --batch 4 --optimizer adamw --lr 0.001 --reduce pca --threads 2 --out var/base-stage1.pt
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --init var/base-stage1.pt --tune-from 14 --schedule cosine --iters 1500 --batch 4 --lr 0.0001 --threads 2 --out models/base/aquarium-mnv2-single.pt
