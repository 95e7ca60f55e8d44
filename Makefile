# patchmon — the two commands a new user runs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# MuJoCo renders offscreen through EGL; its default (GLFW) needs a display.
export MUJOCO_GL ?= egl

.PHONY: setup browser demo test lint bench clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# The browser tests (tests/browser/) drive a system Chromium: Debian's headless shell is
# installed when neither it nor a full chromium is there (Playwright's own download cannot work
# offline). Without apt (not Debian) the browser tests skip and say why.
browser:
	@if [ ! -x /usr/bin/chromium-headless-shell ] && [ ! -x /usr/bin/chromium ]; then \
	  if command -v apt-get >/dev/null; then \
	    echo "installing chromium-headless-shell for the browser tests"; \
	    SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO="sudo"; \
	    DEBIAN_FRONTEND=noninteractive $$SUDO apt-get update -qq >/dev/null && \
	    DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends \
	      chromium-headless-shell >/dev/null; \
	  else echo "no apt-get: the browser tests will skip (install chromium to run them)"; fi; \
	fi

demo: setup
	$(BIN)/patchmon demo

test: setup browser
	$(BIN)/ruff check .
	$(BIN)/pytest -q -n 2 --dist loadgroup

lint: setup
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: setup
	$(BIN)/patchmon bench sim

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
