# microgeo: `make demo` and `make test` do all the set-up on a fresh Debian machine.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYSSTAMP := $(VENV)/.system-packages
# MediaPipe's face-landmark model, taken from its 0.10.21 wheel (services/landmarks.py).
FACE_MODEL := $(VENV)/share/microgeo/face_landmark.tflite
PYTEST_ARGS ?=

.PHONY: setup demo test bench lint clean system-packages

setup: $(STAMP) $(FACE_MODEL)

# System packages only where a wheel cannot do it: redis-server (tests' private broker),
# libusb (pyusb's backend on the rig PC), binutils (PoCL links kernels with ld), chromium
# (the dashboard's browser tests); libllvm19 where no LLVM 16+ is installed (Mitsuba's JIT
# variant for face renders, services/render/llvm.py; optional: scalar_rgb without it).
$(SYSSTAMP):
	@mkdir -p $(VENV)
	@need=""; \
	command -v redis-server >/dev/null || need="$$need redis-server"; \
	ldconfig -p 2>/dev/null | grep -q libusb-1.0 || need="$$need libusb-1.0-0"; \
	command -v ld >/dev/null || need="$$need binutils"; \
	command -v chromium >/dev/null || need="$$need chromium"; \
	if [ -n "$$need" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing system packages:$$need"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$need) >/dev/null \
	      || { echo "apt-get install$$need failed"; exit 1; }; \
	  else echo "warning: please install$$need (tests that need them will skip)"; fi; \
	fi
	@if ! ls /usr/lib/*/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so* 2>/dev/null \
	    | grep -Eq 'libLLVM(-|\.so\.)(1[6-9]|[2-9][0-9])'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libllvm19 (Mitsuba's llvm_ad_rgb; LLVM 15 aborts on the face's BSDF)"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libllvm19) >/dev/null \
	      || echo "warning: libllvm19 not installed: face renders use scalar_rgb"; \
	  else echo "warning: no LLVM 16 or later: face renders use scalar_rgb (install libllvm19)"; fi; \
	fi
	@touch $@

$(STAMP): pyproject.toml $(SYSSTAMP)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip >/dev/null
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $@

$(FACE_MODEL): | $(STAMP)
	$(BIN)/python -m services.landmarks install-model $@

demo: setup
	$(BIN)/microgeo demo

# The suite runs in TEST_WORKERS processes (pytest-xdist), whole files to a process so
# module fixtures are built once; schemathesis' generated operations are reported as
# sub-tests, which xdist does not carry, so that file runs on its own afterwards.
# PYTEST_ARGS (e.g. -k ...) runs one plain pytest instead.
TEST_WORKERS ?= 2
SERIAL_TESTS := tests/test_api_schemathesis.py
test: setup
ifeq ($(strip $(PYTEST_ARGS)),)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=25 --ignore=$(SERIAL_TESTS)
	$(BIN)/python -m pytest -q $(SERIAL_TESTS)
else
	$(BIN)/python -m pytest -q --durations=25 $(PYTEST_ARGS)
endif

bench: setup
	$(BIN)/microgeo bench --json

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache demo-out
