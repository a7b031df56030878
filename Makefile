# prosip — every target builds its own .venv from nothing when needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.13.0
# setuptools' one notice for every editable install of a package-dir layout ("Editable installation … be careful
# with folders … of the same name"): nothing in pyproject.toml removes it, so the install hides that one message.
EDITABLE_QUIET := PYTHONWARNINGS='ignore:Editable installation:UserWarning'

.PHONY: run test lint bench soak fuzz venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIN)
	$(EDITABLE_QUIET) $(BIN)/python -m pip install --quiet -e '.[train,viewer,dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/python -m prosip.tools.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m prosip.tools.bench --out runs/bench/default.json
	$(BIN)/python -m prosip.tools.bench --paper-size --skip daemon,options --out runs/bench/paper.json

soak: $(STAMP)
	$(BIN)/python -m prosip.tools.soak

fuzz: $(STAMP)
	$(BIN)/python -m prosip.tools.fuzz

clean:
	rm -rf $(VENV) build *.egg-info
