# labelfactory — make targets. The CLI owns the DAG and freshness (content hashes); make only
# triggers it: a stage target is `labelfactory run --until <stage>` on CONFIG into RUN.
SHELL := /bin/bash
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help

VENV    ?= .venv
PY      := $(VENV)/bin/python
LF      := $(VENV)/bin/labelfactory
CONFIG  ?= configs/demo.toml
RUN     ?= runs/demo
ARGS    ?=
LFRUN    = $(LF) $(1) --config $(CONFIG) --set 'run.dir="$(RUN)"' $(ARGS)
STAMP   := $(VENV)/.installed
STAGES  := $(filter-out __init__,$(basename $(notdir $(wildcard stages/[a-z]*.py))))  # stage modules

.PHONY: help setup demo test bench clean status viz report eval pool ablation ablation-sweeps lifting real-lifting $(STAGES)

help:  ## [instant] list targets with their rough cost on 2 cores
	@grep -E '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-16s %s\n", $$1, $$2}'
	@echo "stage targets (labelfactory run --until STAGE, on CONFIG into RUN):"
	@if test -x $(PY); then $(PY) -c 'from labelfactory.stages import all_stages; \
	  [print(f"  {n:<16} {s.description}") for n, s in all_stages().items()]'; \
	else echo "  $(STAGES)  (descriptions after make setup)"; fi

setup: $(STAMP)  ## [minutes, once] create .venv, install system libs open3d needs, pip install -e .[test]

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq libusb-1.0-0; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0; fi; \
	fi
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

test: $(STAMP)  ## [~3 min] run the test suite
	$(PY) -m pytest -q

demo: $(STAMP)  ## [~2-3 min] synthetic dataset -> every stage -> reports; ends with the held-out table
	$(call LFRUN,run)
	$(call LFRUN,report proposals --stage gbs)
	$(call LFRUN,report proposals --stage fuse)
	$(call LFRUN,viz --stage fuse --frames 2)
	$(call LFRUN,eval --stage predict --frames heldout)
	$(call LFRUN,report heldout)
	@echo "demo done: see $(RUN)/reports/ and $(RUN)/viz/"

status: $(STAMP)  ## [seconds] per-stage shard status of RUN
	$(call LFRUN,status)

# ---- one target per registered stage: `make <stage>` = `labelfactory run --until <stage>` ------
# The CLI owns the DAG and the freshness of every shard; make restates neither. A stage module
# under stages/ is a target as soon as it exists (`make help` lists them with their descriptions).

$(STAGES): $(STAMP)
	$(call LFRUN,run --until $@)

report: gbs  ## [seconds after gbs] proposal-quality report of RUN's gbs stage
	$(call LFRUN,report proposals --stage gbs)

eval: predict  ## [seconds after predict] nuScenes mAP/NDS, AP seen/unseen of the student on the held-out scenes
	$(call LFRUN,eval --stage predict --frames heldout)

viz: $(STAMP)  ## [seconds] BEV + camera PNGs of the first frames of RUN
	$(call LFRUN,viz --stage fuse --frames 4)

pool: CONFIG = configs/novel4.toml
pool: RUN = runs/novel4
pool: $(STAMP)  ## [~15 min] label-pool measurement: GBS vs local vs global vs fused (synthetic novel4, ~300 frames)
	$(call LFRUN,run --until fuse)
	$(call LFRUN,report pool)

ablation: CONFIG = configs/novel4.toml
ablation: RUN = runs/novel4
ablation: $(STAMP)  ## [~15 min after pool] the open-world ablation (a)-(e) on synthetic novel4
	$(call LFRUN,experiment ablation)

ablation-sweeps: CONFIG = configs/novel4-sweeps.toml
ablation-sweeps: RUN = runs/novel4-sweeps
ablation-sweeps: $(STAMP)  ## [~90 min, 2 cores] the ablation with 10-sweep LiDAR and the student's velocity head (novel4's keyframes)
	$(call LFRUN,experiment ablation)

lifting: $(STAMP)  ## [minutes] fnp vs default vs discovery on 200 synthetic novel4 frames
	$(PY) tools/compare_lifting.py --frames 200 --out runs/lifting

real-lifting: $(STAMP)  ## [~1 min] lifting yardsticks on the real nuScenes / KITTI frames
	$(PY) tools/measure_real_lifting.py

# ---- example configs on the real frames in tests/fixtures (docs/real-data.md) -------------------
.PHONY: example-kitti example-nuscenes
example-kitti: $(STAMP)  ## [~1 min] KITTI example (2 real frames, COCO detections) through fuse into runs/example-kitti
	$(LF) run --until fuse --config configs/examples/kitti.toml $(ARGS)

example-nuscenes: $(STAMP)  ## [~1 min] nuScenes-info example (1 real keyframe, SAM3 detections) through fuse
	$(LF) run --until fuse --config configs/examples/nuscenes.toml $(ARGS)

bench: $(STAMP)  ## [minutes] benchmark tables (bench/*.py)
	for b in bench/*.py; do echo "== $$b"; OMP_NUM_THREADS=1 $(PY) $$b || exit 1; done

.PHONY: bench-scale bench-dask
bench-scale: $(STAMP)  ## [~30 min] every stage at nuScenes size (bench/scale.py; options in ARGS, e.g. ARGS="--frames 8")
	OMP_NUM_THREADS=1 $(PY) bench/scale.py $(ARGS)

bench-dask: $(STAMP)  ## [~15 min, quiet machine] map stages serial vs 2 warm dask workers, 200 frames (docs/scaling.md)
	OMP_NUM_THREADS=1 $(PY) bench/scale.py --frames 200 --scenes 8 --shard-size 25 --workers 2 --train-steps 20 --no-models $(ARGS)

clean:  ## [instant] remove RUN
	rm -rf $(RUN)

.PHONY: export
export: $(STAMP)  ## [seconds] STAGE (fuse) of RUN as FORMAT (kitti, nuscenes-submission, nuscenes-annotations, mmdet3d, openpcdet) into RUN/export/FORMAT
	$(call LFRUN,export --stage $(or $(STAGE),fuse) --format $(or $(FORMAT),kitti))
