# dynagrasp: the two commands of the README. Both do all set-up themselves (scripts/setup.sh).
export MUJOCO_GL := egl
VENV := .venv/bin
OUT ?= outputs/demo

.PHONY: setup demo test test-fast lint bench

setup:
	@bash scripts/setup.sh

## The main job on the embedded default: list the 32 tasks, render a 3-view preview and a short rollout.
demo: setup
	$(VENV)/dynagrasp tasks
	$(VENV)/dynagrasp render --task obstacle-2 --seed 0 --out $(OUT)/obstacle-2.png
	$(VENV)/dynagrasp render --task obstacle-2 --seed 0 --steps 90 --out $(OUT)/obstacle-2.mp4
	@echo "demo: wrote $(OUT)/obstacle-2.png and $(OUT)/obstacle-2.mp4"

## The test suite (slow end-to-end checks included; `make test-fast` skips them).
test: setup
	$(VENV)/python -m pytest -q

test-fast: setup
	$(VENV)/python -m pytest -q -m "not slow"

lint: setup
	$(VENV)/ruff check .

bench: setup
	taskset -c 0 $(VENV)/python bench/bench_env.py
