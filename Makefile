# labelfactory — make targets per stage. The CLI owns freshness (content hashes); make only
# triggers: each stage target writes runs/<name>/<stage>/_SUCCESS through the CLI.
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

.PHONY: help setup demo test bench clean status viz report eval pool ablation lifting real-lifting \
        ingest detect2d gbs discovery match teacher refine teacher_heatmaps fuse student predict

help:  ## list targets
	@grep -E '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

setup: $(STAMP)  ## create .venv, install system libs open3d needs, pip install -e .[test]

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

test: $(STAMP)  ## run the test suite
	$(PY) -m pytest -q

demo: $(STAMP)  ## synthetic dataset -> every stage -> reports and an eval table (see README)
	$(call LFRUN,run)
	$(call LFRUN,report proposals --stage gbs)
	$(call LFRUN,report proposals --stage fuse)
	$(call LFRUN,viz --stage fuse --frames 2)
	$(call LFRUN,eval --stage predict)
	@echo "demo done: see $(RUN)/reports/ and $(RUN)/viz/"

status: $(STAMP)  ## per-stage shard status of RUN
	$(call LFRUN,status)

# ---- one target per stage, with sentinels ----------------------------------------------
$(RUN)/ingest/_SUCCESS: $(CONFIG) $(STAMP)
	$(call LFRUN,ingest)
$(RUN)/detect2d/_SUCCESS: $(RUN)/ingest/_SUCCESS
	$(call LFRUN,detect2d)
$(RUN)/gbs/_SUCCESS: $(RUN)/detect2d/_SUCCESS
	$(call LFRUN,gbs)
$(RUN)/discovery/_SUCCESS: $(RUN)/detect2d/_SUCCESS
	$(call LFRUN,discovery)
$(RUN)/match/_SUCCESS: $(RUN)/gbs/_SUCCESS
	$(call LFRUN,match)
$(RUN)/teacher/_SUCCESS: $(RUN)/match/_SUCCESS
	$(call LFRUN,teacher)
$(RUN)/refine/_SUCCESS: $(RUN)/teacher/_SUCCESS
	$(call LFRUN,refine)
$(RUN)/teacher_heatmaps/_SUCCESS: $(RUN)/teacher/_SUCCESS
	$(call LFRUN,teacher_heatmaps)
$(RUN)/fuse/_SUCCESS: $(RUN)/refine/_SUCCESS
	$(call LFRUN,fuse)
$(RUN)/student/_SUCCESS: $(RUN)/fuse/_SUCCESS $(RUN)/teacher_heatmaps/_SUCCESS
	$(call LFRUN,student)
$(RUN)/predict/_SUCCESS: $(RUN)/student/_SUCCESS
	$(call LFRUN,predict)

ingest: $(RUN)/ingest/_SUCCESS  ## frame index from the dataset
detect2d: $(RUN)/detect2d/_SUCCESS  ## 2D open-vocabulary detections
gbs: $(RUN)/gbs/_SUCCESS  ## Greedy Box Seeker 3D proposals
discovery: $(RUN)/discovery/_SUCCESS  ## class-agnostic multi-scale discovery
match: $(RUN)/match/_SUCCESS  ## Hungarian matching of seen GT to detections
teacher: $(RUN)/teacher/_SUCCESS  ## train the BEV teacher (fit stage)
refine: $(RUN)/refine/_SUCCESS  ## teacher-refined (local) and global unseen proposals
teacher_heatmaps: $(RUN)/teacher_heatmaps/_SUCCESS  ## teacher heatmap proposals for distillation
fuse: $(RUN)/fuse/_SUCCESS  ## the label pool (class-agnostic NMS over three sources)
student: $(RUN)/student/_SUCCESS  ## train the LiDAR-only student (fit stage)
predict: $(RUN)/predict/_SUCCESS  ## student predictions on every frame

report: gbs  ## proposal-quality report of RUN's gbs stage
	$(call LFRUN,report proposals --stage gbs)

eval: predict  ## nuScenes mAP/NDS, AP seen/unseen of the student
	$(call LFRUN,eval --stage predict)

viz: $(STAMP)  ## BEV + camera PNGs of the first frames of RUN
	$(call LFRUN,viz --stage fuse --frames 4)

pool: CONFIG = configs/novel4.toml
pool: RUN = runs/novel4
pool: $(STAMP)  ## label-pool measurement: GBS vs local vs global vs fused (synthetic novel4, ~300 frames)
	$(call LFRUN,run --until fuse)
	$(call LFRUN,report pool)

ablation: CONFIG = configs/novel4.toml
ablation: RUN = runs/novel4
ablation: $(STAMP)  ## the open-world ablation (a)-(d) on synthetic novel4
	$(call LFRUN,experiment ablation)

lifting: $(STAMP)  ## fnp vs default vs discovery on 200 synthetic novel4 frames
	$(PY) tools/compare_lifting.py --frames 200 --out runs/lifting

real-lifting: $(STAMP)  ## lifting yardsticks on the real nuScenes / KITTI frames
	$(PY) tools/measure_real_lifting.py

bench: $(STAMP)  ## benchmark tables (bench/*.py)
	for b in bench/*.py; do echo "== $$b"; OMP_NUM_THREADS=1 $(PY) $$b || exit 1; done

clean:  ## remove RUN
	rm -rf $(RUN)
