# cartpend: see README.md. Every target that needs the workspace runs `setup` first (quick when up to date).
SHELL := /bin/bash
.DEFAULT_GOAL := help
# Hard rule: nothing we start sends ROS discovery traffic off this machine (OFF is allowed too),
# and each run gets its own ROS domain unless the caller chose one.
ifneq ($(ROS_AUTOMATIC_DISCOVERY_RANGE),OFF)
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
endif
export ROS_DOMAIN_ID ?= $(shell echo $$(( 101 + $$PPID % 100 )))
PYTEST_ARGS ?=

.PHONY: help setup demo test lint bench figures clean

help:
	@echo "make setup   create .venv, install the pinned wheels, build ros2_ws (idempotent)"
	@echo "make demo    swing-up and balance over ROS topics, bag + plots + summary in out/"
	@echo "make test    run the whole test suite (PYTEST_ARGS=... to pass options to pytest)"
	@echo "make lint    ruff check over the code (ruff.toml; tests/static/test_lint.py runs the same)"
	@echo "make bench   run the benchmarks in bench/, results in bench/results/latest.json"
	@echo "make figures compute the figures of record into bench/results/figures.json, render the docs' tables"
	@echo "make clean   remove .venv and the ros2_ws build, install and log trees"

setup:
	@bash tools/setup.sh

demo: setup
	. ./env.sh && cartpend demo

test: setup
	. ./env.sh && python -m pytest $(PYTEST_ARGS)

lint: setup
	. ./env.sh && ruff check

bench: setup
	. ./env.sh && python bench/run_all.py

figures: setup
	. ./env.sh && python bench/figures.py && python bench/figures.py --render

clean:
	rm -rf .venv ros2_ws/build ros2_ws/install ros2_ws/log
