# Two entry points (README): `make run` and `make test`. Both build .venv on first use.
# The reliability suite (service/README.md, bench/RESULTS.md) is `make fuzz` and `make soak`: long
# runs against a live server, kept out of `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# open3d links these at import time; Debian package names. chromium: the session viewer's
# test draws the page in a real headless browser (tests/service/test_viewer.py). redis-server: the
# Redis session store's tests start a real one on a free port (tests/service/test_redis_store.py).
OS_LIBS := libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libgomp1 chromium redis-server
HOST    ?= 0.0.0.0
PORT    ?= 8000

.PHONY: run test os-deps venv bench clean fuzz soak train-v2

os-deps:
	@missing=""; for p in $(OS_LIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing OS packages (open3d libraries, chromium for the viewer test, redis-server for the store tests):$$missing"; \
	    (apt-get install -y --no-install-recommends $$missing >/dev/null 2>&1 || \
	     (apt-get update >/dev/null && apt-get install -y --no-install-recommends $$missing >/dev/null)) || \
	     { echo "ERROR: could not apt-get install$$missing"; exit 1; }; \
	  else \
	    echo "ERROR: missing OS packages (open3d libraries, chromium for the viewer test, redis-server for the store tests):$$missing"; \
	    echo "       install them as root: apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) os-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,scale]'
	@touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/equigq serve --host $(HOST) --port $(PORT)

test: $(STAMP)
	$(BIN)/python -m pytest tests

# schemathesis and hypothesis: only the reliability suite needs them
REL_STAMP := $(VENV)/.installed-reliability
REL_OUT   ?= bench/out/reliability
NICE      ?=
FUZZ_CASES ?= 12000
SOAK_SESSIONS ?= 5000
SOAK_ROBOT_S ?= 90

$(REL_STAMP): $(STAMP) pyproject.toml
	$(BIN)/pip install -q -e '.[test,reliability]'
	@touch $(REL_STAMP)

# schemathesis (JSON + msgpack, every operation) then the hand-made bad-body battery (~8 min + 40 s here)
fuzz: $(REL_STAMP)
	$(NICE) $(BIN)/python -m bench.reliability.fuzz --cases $(FUZZ_CASES) --out $(REL_OUT)/fuzz.json
	$(NICE) $(BIN)/python -m bench.reliability.battery --out $(REL_OUT)/battery.json

# session churn + RSS, slow-loris, kill -9 + restart under SDK load, 20 robots (~12 min here);
# one part alone: .venv/bin/python -m bench.reliability.soak --part churn|slowloris|restart|robots
soak: $(REL_STAMP)
	$(NICE) $(BIN)/python -m bench.reliability.soak --part all --sessions $(SOAK_SESSIONS) \
	  --duration $(SOAK_ROBOT_S) --out $(REL_OUT)/soak.json

bench: $(STAMP)
	$(BIN)/equigq bench model

# evaluator v2 (issue 13): freeze data v2, train the five models, select by the cell, Table III,
# map, cell suites; ~20 core-hours on this CPU, resumable (rerun it); one step: STEPS="select table"
train-v2: $(STAMP)
	model/weights/train_v2.sh $(STEPS)

clean:
	rm -rf $(VENV) build *.egg-info
