# The two quick-start commands of the README: `make demo` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out
# the main job is the walker's tree; its build does not converge within 10 minutes on a 2-core
# machine, so the demo caps every build there (the tree so far is saved; report.json says
# converged: false) and runs two worker processes (the machine has two cores).  The walker's
# defaults are its fitted funnels (docs/walker.md); `make demo BUILD_ARGS="--time-limit 600
# --workers 2 --funnels riccati --verifier sampling"` builds the paper's S-shaped ones (Table I's
# sampling cell).  The fixed-point systems converge in under a minute.
SYSTEM ?= compass-gait
BUILD_ARGS ?= --time-limit 600 --workers 2

.PHONY: setup demo test test-slow clean

# optional extras to install: `make setup EXTRAS=test,cluster` adds Ray (--executor ray)
EXTRAS ?= test

$(BIN)/lqrtree: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(BIN)/lqrtree

setup: $(BIN)/lqrtree
	@if [ "$(EXTRAS)" != "test" ]; then $(BIN)/pip install --quiet -e ".[$(EXTRAS)]"; fi

demo: setup
	$(BIN)/lqrtree build $(SYSTEM) --out $(OUT)/$(SYSTEM) $(BUILD_ARGS)
	$(BIN)/lqrtree evaluate $(OUT)/$(SYSTEM) --samples 1000 --seed 0 | tee $(OUT)/$(SYSTEM)/evaluate.txt
	$(BIN)/lqrtree plot $(OUT)/$(SYSTEM) --out $(OUT)/$(SYSTEM)/tree.png
	$(BIN)/lqrtree simulate $(OUT)/$(SYSTEM) --x0 $$($(BIN)/python -c "import lqrtree.systems as s; print(','.join(map(str, s.get_system('$(SYSTEM)').demo_x0)))") \
		--noise 0.05 --plot $(OUT)/$(SYSTEM)/simulate.png --animate $(OUT)/$(SYSTEM)/simulate.gif

# two test processes (CI has two cores); tests/conftest.py groups them by module
test: setup
	$(BIN)/python -m pytest -n 2 --dist loadgroup

test-slow: setup
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m slow

clean:
	rm -rf $(OUT)
