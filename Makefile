# Two commands do all the set-up on a fresh machine (Python >= 3.11 with venv and pip):
#   make run    the main job: the whole stack as processes over an embedded Zenoh router,
#               the camera rendering frames and finding the robots' markers in the pixels,
#               driving the paper's Fig. 5 fleet into formation, then a report
#   make test   the test suite
# Both create ./.venv and install skyherd into it (editable) on first use.

VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: run test up status down simulate bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

run: $(STAMP)
	$(BIN)/skyherd run fig5 --duration 40 --vision

up: $(STAMP)
	$(BIN)/skyherd up fig5

status: $(STAMP)
	$(BIN)/skyherd status

down: $(STAMP)
	$(BIN)/skyherd down

simulate: $(STAMP)
	$(BIN)/skyherd simulate fig5 --plot out/fig5.png

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/skyherd bench controller
	$(BIN)/skyherd bench codec
	$(BIN)/skyherd bench vision
	$(BIN)/skyherd bench telemetry
	$(BIN)/skyherd bench latency
	$(BIN)/skyherd bench formation --assignment
	$(BIN)/skyherd bench robustness
	$(BIN)/skyherd bench scale --methods cbf,gyroscopic

clean:
	rm -rf $(VENV) out .pytest_cache .skyherd
