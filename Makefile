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

.PHONY: help setup demo test test-fast bench clean status ingest detect2d gbs discovery report viz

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

demo: $(STAMP)  ## synthetic dataset -> every stage -> reports (see README)
	$(call LFRUN,run)
	$(call LFRUN,report proposals)
	@echo "demo done: see $(RUN)/reports/"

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

ingest: $(RUN)/ingest/_SUCCESS  ## frame index from the dataset
detect2d: $(RUN)/detect2d/_SUCCESS  ## 2D open-vocabulary detections
gbs: $(RUN)/gbs/_SUCCESS  ## Greedy Box Seeker 3D proposals
discovery: $(RUN)/discovery/_SUCCESS  ## class-agnostic multi-scale discovery

report: gbs  ## proposal-quality report of RUN
	$(call LFRUN,report proposals)

bench: $(STAMP)  ## benchmark tables (bench/*.py)
	for b in bench/*.py; do echo "== $$b"; OMP_NUM_THREADS=1 $(PY) $$b || exit 1; done

clean:  ## remove RUN
	rm -rf $(RUN)
