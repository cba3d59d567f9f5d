# Two entry points (README): `make run` and `make test`. Both build .venv on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# open3d links these at import time; Debian package names. chromium: the session viewer's
# test draws the page in a real headless browser (tests/service/test_viewer.py).
OS_LIBS := libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libgomp1 chromium
HOST    ?= 0.0.0.0
PORT    ?= 8000

.PHONY: run test os-deps venv bench clean

os-deps:
	@missing=""; for p in $(OS_LIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing OS packages (open3d libraries, chromium for the viewer test):$$missing"; \
	    (apt-get install -y --no-install-recommends $$missing >/dev/null 2>&1 || \
	     (apt-get update >/dev/null && apt-get install -y --no-install-recommends $$missing >/dev/null)) || \
	     { echo "ERROR: could not apt-get install$$missing"; exit 1; }; \
	  else \
	    echo "ERROR: missing OS packages (open3d libraries, chromium for the viewer test):$$missing"; \
	    echo "       install them as root: apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) os-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/equigq serve --host $(HOST) --port $(PORT)

test: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	$(BIN)/equigq bench model

clean:
	rm -rf $(VENV) build *.egg-info
