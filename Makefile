# The commands a person types. `make run` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
# CPU wheel by default; set e.g. TORCH_VERSION=2.9.1 or TORCH_SPEC="torch --index-url ..." for another build.
TORCH_VERSION ?= 2.13.0
TORCH_SPEC ?= torch==$(TORCH_VERSION)
EXTRAS ?= tests,notebooks,docs
RUN_DIR ?= runs/achgn_dyna
PYTEST_ARGS ?=
# Test processes (pytest-xdist); 0 runs the suite in this process.
PYTEST_WORKERS ?= 2

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(TORCH_VERSION)

.PHONY: install system-deps test-deps run test docs lint format bench bench-supervised clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Torch first, pinned, so that the package's `torch>=2.8` is already met and pip downloads no CUDA build.
$(STAMP): $(BIN)/python setup.cfg pyproject.toml
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $(STAMP)

# MuJoCo renders headless through EGL; Mesa's libEGL does it on the CPU (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri).
system-deps:
	@if ! ldconfig -p | grep -q libEGL_mesa; then \
		if [ "$$(id -u)" = 0 ]; then \
			echo "Installing Mesa EGL for headless MuJoCo rendering"; \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri; \
		else \
			echo "Headless rendering needs Mesa EGL: sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"; \
		fi; \
	fi

install: $(STAMP) system-deps

# The tuner's PostgreSQL tests start a throwaway server on loopback from Debian's postgresql package; without it
# they skip, saying why. Installing it takes about 15 s; the package's own cluster is not used.
test-deps:
	@if ! command -v initdb >/dev/null && ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			echo "Installing PostgreSQL for the tuner's storage tests"; \
			(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
				postgresql) || echo "Could not install PostgreSQL; its tests will skip"; \
		else \
			echo "The tuner's PostgreSQL tests need PostgreSQL (sudo apt-get install postgresql); they skip without it"; \
		fi; \
	fi

run: install
	$(BIN)/python -m sb3_achgn.dyna --env Pendulum-v1 --eval-freq 100 --output $(RUN_DIR)

test: install test-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

# The documentation site (mkdocs-material, strict: a broken link or anchor fails), then a check that the API
# reference lists every public name.
docs: install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site
	$(BIN)/python tools/check_api_reference.py site

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: install
	$(BIN)/python -m sb3_achgn.benchmarks.speed

# The paper's Table 2 on this machine's budget (about an hour on 2 cores).
bench-supervised: install
	$(BIN)/python -m sb3_achgn.benchmarks.supervised --preset cpu --systems all --models all --jobs 2

clean:
	rm -rf $(VENV) build dist site *.egg-info .pytest_cache .ruff_cache
