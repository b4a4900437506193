# Two commands: `make demo` (set up, then run the main job) and `make test` (set up, then test).
# Set-up is idempotent and quick once done: a stamp file records that the venv matches pyproject.toml.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.setup-stamp

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_system.sh scripts/setup_venv.sh
	bash scripts/setup_system.sh
	PYTHON=$(PYTHON) bash scripts/setup_venv.sh $(VENV)
	touch $(STAMP)

# The main job on an embedded default (about 10 minutes on 2 cores): demonstrations ->
# Stage I SPI training (a short budget) -> 20-episode evaluation. Re-running resumes/skips.
DEMO_OUT := outputs/demo
demo: setup
	$(BIN)/scvla demos --task PlaceSphere-v1 --num 30 --out $(DEMO_OUT)/demos/PlaceSphere-v1
	$(BIN)/scvla train-base --task PlaceSphere-v1 --data-root $(DEMO_OUT)/demos --out $(DEMO_OUT)/base \
	  --budget cpu --steps 3000
	$(BIN)/scvla eval --checkpoint $(DEMO_OUT)/base/checkpoint --task PlaceSphere-v1 --episodes 20 \
	  --out $(DEMO_OUT)/eval.json

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/scvla bench env

clean:
	rm -rf $(VENV) outputs
