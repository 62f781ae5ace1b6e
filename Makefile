# `make demo` and `make test` set up everything on a fresh machine (scripts/bootstrap.sh) and
# skip what is done on a second run: the venv stamp is rebuilt only when pyproject.toml or the
# set-up scripts change.
VENV := .venv
STAMP := $(VENV)/.bootstrapped
PY := $(VENV)/bin/python
DEMO_OUT := outputs/demo
# 1: the demo pretrains its own agents even where shipped ones exist.
FROM_SCRATCH ?= 0
comma := ,
# jemalloc with decay off: measured 1.6-2.2x faster large-tensor updates than glibc malloc here (PPO updates).
JEMALLOC := $(wildcard /usr/lib/x86_64-linux-gnu/libjemalloc.so.2)
RUN_ENV := $(if $(JEMALLOC),LD_PRELOAD=$(JEMALLOC) MALLOC_CONF=dirty_decay_ms:-1$(comma)muzzy_decay_ms:-1)

.PHONY: setup lint test test-fast demo bench clean docs-pictures

$(STAMP): pyproject.toml scripts/bootstrap.sh scripts/system-deps.sh scripts/vulkan-deps.sh
	bash scripts/bootstrap.sh
	touch $@

setup: $(STAMP)
	@bash scripts/system-deps.sh

# Seconds: style, format, the import layers (pyproject's [tool.importlinter]) and types.
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy

# loadscope: a module's tests share one worker, so its module-scoped fixtures (a smoke pretrain,
# a killed sweep) run once, not once per worker. --durations: the slowest tests, where the time goes.
test: lint
	$(RUN_ENV) $(PY) -m pytest -q -n 2 --dist loadscope --durations=20

# The pure units (no simulator, no training run): under a minute.
test-fast: setup
	$(PY) -m pytest -q -n 2 -m fast

demo: setup
	$(RUN_ENV) $(VENV)/bin/transfer render --domain pybullet-houses --split val --house 3 --out $(DEMO_OUT)/expert-episode
	$(RUN_ENV) DEMO_OUT=$(DEMO_OUT) FROM_SCRATCH=$(FROM_SCRATCH) bash scripts/demo.sh

bench: setup
	$(PY) benchmarks/env_throughput.py --domain pybullet-houses --resolution 64 --json
	$(PY) benchmarks/env_throughput.py --domain pybullet-houses --resolution 128 --json

clean:
	rm -rf $(VENV) outputs .pytest_cache

# The pictures README shows: the demo's episode, rendered again into docs/.
docs-pictures: setup
	$(VENV)/bin/transfer render --domain pybullet-houses --split val --house 3 --out outputs/docs-render
	cp outputs/docs-render/topdown.png docs/demo-topdown.png
	cp outputs/docs-render/frames.png docs/demo-frames.png
