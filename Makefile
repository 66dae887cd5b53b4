PY := .venv/bin/python
VENV_STAMP := .venv/.installed

.PHONY: install test lint bench demo clean

$(VENV_STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(VENV_STAMP)

install: $(VENV_STAMP)

test: $(VENV_STAMP)
	$(PY) -m pytest tests

lint: $(VENV_STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

bench: $(VENV_STAMP)
	$(PY) -m msmar_jax bench env

demo: $(VENV_STAMP)
	$(PY) -m msmar_jax demo --out runs/demo
	$(PY) experiments/train_eval.py --profile quick --out runs/quick

clean:
	rm -rf .venv runs .pytest_cache
