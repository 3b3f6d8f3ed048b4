# Two entry points for a fresh machine with Python 3.11 and make:
#   make demo   set up .venv and run the main job on the built-in emulator
#   make test   set up .venv and run the test suite
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/servoflow demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/follower.py
	$(BIN)/python bench/tick.py
	$(BIN)/python bench/bus.py
	$(BIN)/python bench/scan.py
	$(BIN)/python bench/loop.py
	$(BIN)/python bench/soak.py --seconds 60   # a short soak; bench/README.md figures come from longer runs

# Rewrite the tables of docs/reference/config.md from the settings table (config/settings.py).
.PHONY: config-reference
config-reference: $(STAMP)
	$(BIN)/python -c 'from servoflow.config.reference import update_page; update_page("docs/reference/config.md")'

clean:
	rm -rf $(VENV) build *.egg-info
