# Two commands do all the setup on a fresh machine:
#   make example   # simulate a scenario and run the pipeline on it (installs first)
#   make test      # type-check src (mypy), then run the test suite (installs first)
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: example test test-fast typecheck lint bench clean system-deps

system-deps:
	@# open3d imports only with libusb present (Debian package libusb-1.0-0).
	@if command -v dpkg >/dev/null 2>&1 && ! dpkg -s libusb-1.0-0 >/dev/null 2>&1; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test,cluster]"
	touch $(STAMP)

example: $(STAMP)
	bash examples/quickstart.sh

test: $(STAMP)
	$(BIN)/mypy src
	@# exit code 5 = "no tests collected": not a failure of the code under test.
	$(BIN)/python -m pytest -n 2 -q; rc=$$?; if [ $$rc -eq 5 ]; then exit 0; else exit $$rc; fi

test-fast: $(STAMP)
	@# the edit-test loop: all but the tests marked slow (end-to-end runs); `make test` runs those too.
	$(BIN)/python -m pytest -n 2 -q -m "not slow"; rc=$$?; if [ $$rc -eq 5 ]; then exit 0; else exit $$rc; fi

typecheck: $(STAMP)
	$(BIN)/mypy src

lint: $(STAMP)
	$(BIN)/ruff check src tests bench scripts
	$(BIN)/ruff format --check src tests bench scripts
	$(BIN)/mypy src

clean:
	rm -rf $(VENV) build *.egg-info
