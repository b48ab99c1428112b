VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The packages mypy checks (those of pyproject's packages list that exist).
PACKAGES := $(wildcard fieldbus drives master twin emulator servonetd cli campaign)

.PHONY: demo test wire lint bench clean

$(PY):
	python3 -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/servonet demo

test: $(STAMP)
	$(VENV)/bin/pytest -q

wire: $(STAMP)
	$(VENV)/bin/pytest -q -m wire tests/wire

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy $(PACKAGES)

bench: $(STAMP)
	$(PY) -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
