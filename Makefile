# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.avo-xai-installed

.PHONY: demo test install clean-venv

$(STAMP): pyproject.toml constraints-cpu.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first, pinned to the CPU build, so that nothing below resolves to a CUDA build
	$(PY) -m pip install --quiet -c constraints-cpu.txt torch
	$(PY) -m pip install --quiet -c constraints-cpu.txt -e '.[dev,cluster,segment]'
	# quantus (a test dependency: cross-checks a faithfulness metric) without its declared
	# dependencies: it asks for opencv-python, whose cv2 would replace opencv-python-headless's
	$(PY) -m pip install --quiet --no-deps 'quantus==0.6.0'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/avo-xai demo

test: $(STAMP)
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -n 2 --dist loadgroup tests

clean-venv:
	rm -rf $(VENV)
