# dynagrasp: the two commands of the README. Both do all set-up themselves (scripts/setup.sh).
export MUJOCO_GL := egl
VENV := .venv/bin
OUT ?= outputs/demo

.PHONY: setup demo test test-fast lint bench

setup:
	@bash scripts/setup.sh

## The main job on the embedded default, at smoke scale: collect -> finetune-base -> cache-chunks -> train ->
## eval (both arms) -> report, on 2 tasks with a few episodes (~10-15 min on 2 cores; see scripts/demo.sh).
demo: setup
	OUT=$(OUT) bash scripts/demo.sh

## The test suite (slow end-to-end checks included; `make test-fast` skips them), one pytest-xdist worker per core
## (TEST_JOBS=0: one process); a test file stays on one worker, so its module fixtures are built once. The cores are
## the ones this process may run on (nproc: cpusets and taskset count; OMP_NUM_THREADS, which nproc also obeys, not).
TEST_JOBS ?= $(shell env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo auto)
test: setup
	$(VENV)/lint-imports --no-cache
	$(VENV)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile

test-fast: setup
	$(VENV)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile -m "not slow"

lint: setup
	$(VENV)/ruff check .
	$(VENV)/lint-imports --no-cache

bench: setup
	taskset -c 0 $(VENV)/python bench/bench_env.py
	$(VENV)/python bench/bench_collect.py
	$(VENV)/python bench/bench_cache.py
	$(VENV)/python bench/bench_model.py
	$(VENV)/python bench/bench_train.py
	$(VENV)/python bench/bench_fastpath.py
	$(VENV)/python bench/bench_base_cost.py
	LP_NUM_THREADS=1 taskset -c 0 $(VENV)/python bench/bench_eval.py
	OMP_NUM_THREADS=1 $(VENV)/python bench/bench_paper_size.py
