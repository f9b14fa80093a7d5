# Both targets do all set-up on a fresh machine, then run.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Debian packages the tests need (chromium, libosmesa6, iproute2) install as root, or through passwordless sudo.
APT    := $(shell command -v apt-get >/dev/null 2>&1 && { [ "$$(id -u)" = 0 ] && echo apt-get || \
            { sudo -n true 2>/dev/null && echo "sudo -n apt-get"; }; })

# Small linear-algebra problems run far slower with OpenBLAS threads fighting over 2 cores.
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1

.PHONY: demo test lint install install-train bench soak clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ros2,sim,onnx,plots]'
	@# The simulator renders headless with EGL; OSMesa (Debian: libosmesa6) is its fallback. Never fatal.
	@ldconfig -p 2>/dev/null | grep -q libOSMesa || { [ -n "$(APT)" ] && \
		{ $(APT) install -y -qq libosmesa6 >/dev/null 2>&1 || { $(APT) update -qq >/dev/null 2>&1 && \
		$(APT) install -y -qq libosmesa6 >/dev/null 2>&1; }; } || echo "note: libosmesa6 not installed (needed only without EGL)"; }
	@# report.html is tested in headless Chromium (Debian: chromium); the test fails without it.
	@command -v chromium >/dev/null 2>&1 || { [ -n "$(APT)" ] && \
		{ $(APT) install -y -qq chromium >/dev/null 2>&1 || { $(APT) update -qq >/dev/null 2>&1 && \
		$(APT) install -y -qq chromium >/dev/null 2>&1; }; } || echo "note: chromium not installed (tests/test_report.py needs it)"; }
	@# The Ray cluster test runs its nodes in a network namespace of their own (ip netns: iproute2, and root).
	@command -v ip >/dev/null 2>&1 || { [ -n "$(APT)" ] && \
		{ $(APT) install -y -qq iproute2 >/dev/null 2>&1 || { $(APT) update -qq >/dev/null 2>&1 && \
		$(APT) install -y -qq iproute2 >/dev/null 2>&1; }; } || echo "note: iproute2 not installed (tests/test_ray_cluster.py needs it)"; }
	@touch $(STAMP)

install: $(STAMP)

# The train extra (ultralytics, torch): ultralytics pulls opencv-python, which would shadow the contrib build
# (cv2.legacy, cv2.aruco); put contrib back and check it.
install-train: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[train]'
	$(BIN)/python -m pip uninstall --quiet -y opencv-python opencv-python-headless 2>/dev/null || true
	$(BIN)/python -m pip install --quiet --force-reinstall --no-deps \
		"opencv-contrib-python-headless==$$($(BIN)/python -c 'import importlib.metadata as m; print(m.version("opencv-contrib-python-headless"))')"
	$(BIN)/python -c "import cv2; cv2.legacy.TrackerMedianFlow_create(); cv2.aruco.getPredefinedDictionary(0); print('OpenCV', cv2.__version__, 'with contrib')"

demo: $(STAMP)
	$(BIN)/microinspect run --scene tree --out runs/demo --force

test: $(STAMP) lint
	$(BIN)/python -m pytest

# pycodestyle, pyflakes, bugbear, pyupgrade and import order (pyproject.toml [tool.ruff]); part of make test.
lint: $(STAMP)
	$(BIN)/ruff check src tests

bench: $(STAMP)
	$(BIN)/microinspect bench partition

# Not in CI: one simulated hour of inspections under faults (about an hour of wall time or more; exit 1 unless flat).
soak: $(STAMP)
	$(BIN)/microinspect bench soak --sim-hours 1 --out runs/soak --force

clean:
	rm -rf $(VENV) runs build src/*.egg-info .pytest_cache
