# The README's two commands are `make run` and `make test`; both set up first (idempotent).
.PHONY: setup run test bench clean base-model base-model-stage1 base-model-stage2 base-model-single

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

# Retrain the committed base detector (models/base/aquarium-mnv2-fpn.pt + .md) in two stages, each on 2 CPU threads:
# 1. base-model-stage1: a feature pyramid over the frozen ImageNet strides 8/16/32, aspect kept, trained on cached
#    maps (~8 min caching + ~32 min), its last layer also reading ImageNet crops (--semantic 1 --crop 96);
#    models/base/aquarium-mnv2-fpn-stage1.pt (committed, so stage 2 can run alone).
# 2. base-model-stage2: from it, MobileNetV2 blocks 4-17 tuned with the pyramid and heads (~3 min caching + ~44 min);
#    the crops keep ImageNet's own blocks and go where the taught classes look likeliest (--crop-guide 30:
#    docs/detector.md, "Crops where the taught class is"). Base AP50 45.5 -> 60.0 ("Tuning the backbone").
# Interrupted? Run the stage again with RESUME=--resume: it continues from its OUT.resume.
base-model: base-model-stage1 base-model-stage2

base-model-stage1: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --neck fpn --input-size 448 --scales 384 448 512 --iters 1500 --batch 4 --optimizer adamw --lr 0.001 --schedule cosine --semantic 1 --crop 96 --crop-top 30 --threads 2 --out models/base/aquarium-mnv2-fpn-stage1.pt --log-file var/base-model.log $(RESUME)

base-model-stage2: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --neck fpn --init models/base/aquarium-mnv2-fpn-stage1.pt --tune-from 4 --input-size 448 --scales 384 448 512 --color-jitter 0.2 --iters 1500 --batch 4 --optimizer adamw --lr 0.0001 --schedule cosine --semantic 1 --crop 96 --crop-top 30 --crop-guide 30 --threads 2 --out models/base/aquarium-mnv2-fpn.pt --log-file var/base-model.log $(RESUME)

# The single-map model, the default until 2026-12-17 (models/base/aquarium-mnv2-single.pt + .md), in two stages:
# heads on frozen ImageNet features (~13 min on 2 CPU threads), then the last MobileNetV2 stage with them (~21 min).
base-model-single: setup
	mkdir -p var && OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --iters 2400 --batch 4 --optimizer adamw --lr 0.001 --reduce pca --threads 2 --out var/base-stage1.pt
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 .venv/bin/airint train-base --init var/base-stage1.pt --tune-from 14 --schedule cosine --iters 1500 --batch 4 --lr 0.0001 --threads 2 --out models/base/aquarium-mnv2-single.pt
