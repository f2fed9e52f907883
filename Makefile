# Two entry points: `make demo` and `make test`. Each creates .venv if needed and installs orad with the
# pinned versions of requirements.lock (re-installing only when pyproject.toml or the lock change).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-fast check-results bench peer-venv lock clean

install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[test]'
	touch $(STAMP)

# The main job on the embedded default, the `smoke` preset end to end: build hopper-medium-replay from the
# committed zoo (D4RL protocol on Hopper-v5), train TD3+BC without and with each defense (2 seeds, 10k steps,
# one pinned worker per core), attack every run (random, critic, actor at eps 0.05, 0.1 and 0.2), then write the
# report. Resumable: run it again after an interruption and it skips what is done.
DEMO := runs/demo
demo: $(STAMP)
	$(BIN)/orad sweep smoke --store $(DEMO)/results.sqlite
	$(BIN)/orad report $(DEMO)/results.sqlite --out $(DEMO)/report
	@cat $(DEMO)/report/table1.md
	@echo; echo "report: $(DEMO)/report (tables *.md, *.tex; figures *.png; every number in summary.json)"

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not slow"

# Every committed report in docs/results/ regenerated from its committed store alone and compared byte for
# byte (CI runs it after the tests).
check-results: $(STAMP)
	$(BIN)/python docs/results/check_reports.py

bench: $(STAMP) peer-venv
	$(BIN)/python benchmarks/td3bc_speed.py
	$(BIN)/python benchmarks/algo_speed.py
	$(BIN)/python benchmarks/attack_speed.py
	$(BIN)/python benchmarks/data_speed.py
	$(BIN)/python benchmarks/grid_speed.py
	$(BIN)/python benchmarks/memory.py
	$(BIN)/python benchmarks/stats_speed.py

# d3rlpy, the PyTorch peer of the benchmarks, in a virtual environment of its own (it pins gymnasium 1.0).
peer-venv: .venv-d3rlpy/.installed
.venv-d3rlpy/.installed:
	test -x .venv-d3rlpy/bin/python || $(PYTHON) -m venv .venv-d3rlpy
	.venv-d3rlpy/bin/python -m pip install --quiet torch==2.13.0 d3rlpy==2.8.1 onnx==1.23.2 onnxscript==0.7.2
	touch $@

# Refresh the pins after changing dependencies in pyproject.toml.
lock:
	$(BIN)/python -m pip freeze --exclude-editable | grep -v '^orad' > requirements.lock

clean:
	rm -rf $(VENV) runs .pytest_cache
