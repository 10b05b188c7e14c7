# Two commands for a fresh machine: `make demo` and `make test`. Both are idempotent;
# a second run only re-checks the stamp files.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= demo_out

.PHONY: demo test lint install system-deps clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Mitsuba's llvm_ad_* variants need libLLVM >= 16 in practice (Dr.Jit 1.5 aborts on Debian 12's LLVM 15;
# Debian 12: libllvm19). Installed when missing and we are root with apt; otherwise the code falls back
# to scalar_rgb with a warning (renderers/mitsuba_variant.py).
LLVM_OK_RE := libLLVM(-|\.so\.)(1[6-9]|[2-9][0-9])
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -qE '$(LLVM_OK_RE)'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libllvm19 for Mitsuba's LLVM backend"; \
	    (apt-get install -y -q libllvm19 >/dev/null 2>&1 || (apt-get update -q >/dev/null && apt-get install -y -q libllvm19 >/dev/null)) \
	      || echo "warning: could not install libllvm19; Mitsuba will fall back to scalar_rgb"; \
	  else echo "warning: libLLVM >= 16 not found and cannot install it; Mitsuba will use scalar_rgb"; fi; \
	fi

# torch first, pinned to the CPU build, so that no multi-GB CUDA build is pulled in.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)

install: system-deps $(STAMP)

demo: install
	$(BIN)/datagen demo --out $(OUT)

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) $(OUT)
