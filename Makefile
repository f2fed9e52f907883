# Two entry points: `make demo` and `make test`. Each creates .venv if needed and installs orad with the
# pinned versions of requirements.lock (re-installing only when pyproject.toml or the lock change).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-fast bench peer-venv lock clean

install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[test]'
	touch $(STAMP)

# The main job on the embedded default: build hopper-medium-replay from the committed zoo (D4RL protocol on
# Hopper-v5), train TD3+BC with and without the actor defense (2 seeds each), evaluate, then attack both with
# the random, critic and actor attacks at two radii; each step prints a result table.
demo: $(STAMP)
	$(BIN)/orad data build hopper-medium-replay
	$(BIN)/orad train --dataset hopper-medium-replay --steps 10000 --seeds 0,1 --out runs/demo/td3bc
	$(BIN)/orad train --dataset hopper-medium-replay --steps 10000 --seeds 0,1 --defense actor --lam 1 \
		--out runs/demo/td3bc-actor-defense
	$(BIN)/orad eval runs/demo/td3bc --episodes 10
	$(BIN)/orad attack runs/demo/td3bc --attacks clean,random,critic,actor --eps 0.05,0.2 --step-size 0.04 --episodes 5
	$(BIN)/orad attack runs/demo/td3bc-actor-defense --attacks clean,random,critic,actor --eps 0.05,0.2 \
		--step-size 0.04 --episodes 5

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP) peer-venv
	$(BIN)/python benchmarks/td3bc_speed.py
	$(BIN)/python benchmarks/algo_speed.py
	$(BIN)/python benchmarks/attack_speed.py
	$(BIN)/python benchmarks/data_speed.py

# d3rlpy, the PyTorch peer of the benchmarks, in a virtual environment of its own (it pins gymnasium 1.0).
peer-venv: .venv-d3rlpy/.installed
.venv-d3rlpy/.installed:
	test -x .venv-d3rlpy/bin/python || $(PYTHON) -m venv .venv-d3rlpy
	.venv-d3rlpy/bin/python -m pip install --quiet torch==2.13.0 d3rlpy==2.8.1
	touch $@

# Refresh the pins after changing dependencies in pyproject.toml.
lock:
	$(BIN)/python -m pip freeze --exclude-editable | grep -v '^orad' > requirements.lock

clean:
	rm -rf $(VENV) runs .pytest_cache
