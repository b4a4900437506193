# Two commands: `make demo` (set up, then run the main job) and `make test` (set up, then test).
# Set-up is idempotent and quick once done: a stamp file records that the venv matches pyproject.toml.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.setup-stamp

.PHONY: setup demo test test-unit bench clean lerobot-env test-baselines

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_system.sh scripts/setup_venv.sh
	bash scripts/setup_system.sh
	PYTHON=$(PYTHON) bash scripts/setup_venv.sh $(VENV)
	touch $(STAMP)

# The main job on its embedded default (about 10 minutes on 2 cores, set-up included): `scvla pipeline` runs
# demonstrations -> Stage I SPI -> evaluation -> Stage II OAR -> evaluation -> report, on PlaceSphere-v1.
# Every stage is cached: re-running resumes an interrupted run and skips what is done.
DEMO_OUT := outputs/demo
demo: setup
	$(BIN)/scvla pipeline --out $(DEMO_OUT)

# Both cores: two pytest-xdist workers sharing the session fixtures (the shipped demos, one tiny base, one residual
# run); the longest tests start first (tests/conftest.py) and work stealing keeps both workers busy to the end. A
# third worker was slower here (8 min 19 s against 8 min 10 s). The 20 slowest tests are listed at the end, so every
# CI log shows where the suite's time goes.
TEST_WORKERS ?= 2
test: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal --durations=20

# The fast loop while editing: no simulator, no training (under a minute). Tiers: unit, sim, e2e (pyproject.toml).
test-unit: setup
	$(BIN)/python -m pytest -q -m unit

# LeRobot baselines live in their own venv (LeRobot 0.4.4 pins torch < 2.11; scvla pins 2.13.0).
lerobot-env:
	bash scripts/setup_lerobot_env.sh .venv-lerobot

test-baselines: setup lerobot-env
	$(BIN)/python -m pytest -q tests/test_lerobot_export.py tests/test_lerobot_baselines.py

bench: setup
	$(BIN)/scvla bench env

clean:
	rm -rf $(VENV) outputs
