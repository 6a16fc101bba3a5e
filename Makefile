# Quick start: `make demo` (install + main job) and `make test` (install + whole test suite).
# Both install only what is missing, so they are safe to re-run.
PYTHON ?= python3
# A CPU build of torch: on this project's machines `torch==2.13.0` resolves to a local CPU wheel;
# an unpinned `torch` would pull a multi-GB CUDA build. Override for your platform, e.g.
#   make install TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cpu"
TORCH_SPEC ?= torch==2.13.0

.PHONY: install system-deps torch demo test test-fast lint docs

install: system-deps torch .installed .node/installed

# The editable installs are redone only when pyproject.toml changes (delete the stamp to force it):
# .installed holds every extra and the test tools, .installed-base only what the demo needs.
.installed: pyproject.toml
	$(PYTHON) -m pip install --quiet -e ".[test,docs]"
	touch $@ .installed-base

.installed-base: pyproject.toml
	$(PYTHON) -m pip install --quiet -e .
	touch $@

# The Khronos glTF-Validator and three.js for the GLB tests, when npm is there (the tests skip without them).
NODE_PACKAGES = gltf-validator@2.0.0-dev.3.10 three@0.188.0
.node/installed: Makefile
	@if command -v npm >/dev/null; then npm install --silent --no-audit --no-fund --prefix .node $(NODE_PACKAGES) && touch $@; \
	else echo "npm is missing: the glTF-Validator and GLB rendering tests will skip"; fi

# open3d needs libusb at import time; recon-app's browser tests drive Debian's Chromium.
system-deps:
	@missing=; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	if [ -n "$$missing" ]; then \
		echo "installing$$missing (open3d needs libusb; the browser tests need chromium)"; \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $$missing; \
	fi

torch:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PYTHON) -m pip install --quiet $(TORCH_SPEC)

# The main job on the built-in example, with the base install only (no torch, open3d or browser): its rendered
# cues are meshed (GeoWizard predicts them instead once `pip install -e ".[predict]"` and its checkpoint are there).
demo: .installed-base
	mkdir -p demo
	$(PYTHON) -m recon mesh --example demo/example.glb --save-cues demo/cues

# TEST_JOBS=auto runs the suite on every core (pytest-xdist). On 2 cores it is slower than one process (16.5 against
# 14 min: the suite is CPU-bound, and clusters and browsers compete), so one process is the default here.
TEST_JOBS ?= 0

test: install
	$(PYTHON) -m pytest -q -n $(TEST_JOBS) --dist loadgroup --durations=15

# The quick tier: everything but the tests marked slow (end-to-end runs, real data).
test-fast: install
	$(PYTHON) -m pytest -q -n $(TEST_JOBS) --dist loadgroup -m "not slow"

# The linter and the formatter, as CI and the pre-commit hooks run them (`ruff format .` fixes the format).
lint: install
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .

# The documentation site (MkDocs, Material, mkdocstrings) into site/; --strict: a broken link or reference fails.
docs: install
	NO_MKDOCS_2_WARNING=1 $(PYTHON) -m mkdocs build --strict --quiet
