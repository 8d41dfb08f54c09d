# lobby-sim: `make demo` (set-up plus the main job, end to end) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EXTRAS := $(VENV)/.installed-extras
BENCH := $(VENV)/.installed-bench

.PHONY: demo picture pretrained test test-slow lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first, pinned: this version is the CPU wheel; an open range would pull a CUDA build.
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev]"
	touch $(STAMP)

# The tests also cover the optional extras (Ray on a local 2-CPU cluster, Minari export,
# TensorBoard logs of finetune).
$(EXTRAS): $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev,ray,minari,tensorboard]"
	touch $(EXTRAS)

demo: $(STAMP)
	PYTHONHASHSEED=0 $(VENV)/bin/lobby-sim demo --out demo_out

# The README's picture, docs/lobby.png: the demo's lobby.png (the same world, seed and size).
picture: $(STAMP)
	PYTHONHASHSEED=0 $(PY) -c "from policies.experiments.demo import save_lobby_picture; \
	save_lobby_picture('docs/lobby.png')"

# Re-make the shipped pretrained TFVT (policies/weights/, docs/pretrained.md) from nothing,
# seeded: about 100 minutes on 2 CPU cores.
pretrained: $(STAMP)
	PYTHONHASHSEED=0 $(VENV)/bin/lobby-sim make-pretrained --out pretrained_out --install

test: $(EXTRAS)
	PYTHONHASHSEED=0 $(PY) -m pytest -q

test-slow: $(EXTRAS)
	PYTHONHASHSEED=0 $(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check lobby_sim envs policies tests benchmarks

# The env suite times PySocialForce (the bench extra) beside the lobby.
$(BENCH): $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[bench]"
	touch $(BENCH)

bench: $(BENCH)
	$(VENV)/bin/lobby-sim bench all

clean:
	rm -rf $(VENV) demo_out pretrained_out build *.egg-info
