# Two commands do all the set-up on a fresh machine (Python >= 3.11 with venv and pip):
#   make run    the main job: the full closed loop on the paper's Fig. 5 scenario, with a figure
#   make test   the test suite
# Both create ./.venv and install skyherd into it (editable) on first use.

VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: run test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

run: $(STAMP)
	$(BIN)/skyherd simulate fig5 --plot out/fig5.png

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/skyherd bench controller

clean:
	rm -rf $(VENV) out .pytest_cache
