# unidex-bench: every target does its own set-up on a fresh Debian bookworm machine.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.unidex-installed

.PHONY: setup demo test bench clean-cache

setup: $(STAMP)

# Re-run the installs only when the pins change; the system step is idempotent and quick.
$(STAMP): setup.cfg pyproject.toml scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test,ray]"
	touch $(STAMP)

demo: setup
	$(PY) -m unidex_bench.cli demo --out outputs/demo

# Two pytest workers, one per core (most tests spend their time in one simulation process); a test
# module runs on one worker, beside its module-scoped fixtures.
test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15 tests

bench: setup
	$(PY) benchmarks/bench_robot.py
	$(PY) benchmarks/bench_tasks.py
	$(PY) benchmarks/bench_physics.py
	$(PY) benchmarks/bench_evaluate.py
	$(PY) benchmarks/bench_ray.py
	$(PY) benchmarks/bench_pipeline.py
	$(PY) benchmarks/bench_worker_start.py
