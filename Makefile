# minimotovla: every target creates .venv and installs the package first.
SHELL := /bin/bash
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: install lint test demo lab exercises bench browser lerobot-check clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)  ## create .venv and install the package with its pinned dependencies (and the linter)

lint: install  ## ruff, configured in pyproject.toml (make test runs it first)
	$(VENV)/bin/ruff check .

# Headless Chromium for the viewer's screenshot test (Debian package; skipped
# quietly where apt is not usable, and the test then says why it skipped).
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	  || echo "note: chromium not installed; the viewer screenshot test will be skipped"; }

test: install lint browser  ## lint, then unit tests + every notebook, in the smoke preset
	MINIMOTOVLA_SMOKE=1 $(PY) -m pytest -q tests --nbmake notebooks

demo: install  ## the project's main job; prints where its outputs went
	$(PY) -m minimotovla demo

# JupyterLab refuses root (containers, many classroom machines) unless told --allow-root.
LAB_UID ?= $(shell id -u)
LAB_ROOT_FLAG := $(if $(filter 0,$(LAB_UID)),--allow-root)

# make lab LAB_DIR=student opens the student copies of make exercises instead
LAB_DIR ?= notebooks

lab: install  ## JupyterLab on 127.0.0.1 (with its token; --allow-root when run as root); LAB_DIR=student for the copies
	$(PY) -m jupyter lab --ServerApp.ip=127.0.0.1 --notebook-dir=$(LAB_DIR) $(LAB_ROOT_FLAG)

exercises: install  ## student copies of the notebooks (solutions replaced by stubs) in student/ (never overwritten: FORCE=1 to redo)
	$(PY) -m minimotovla exercises --out student $(if $(FORCE),--force)

bench: install  ## speed figures (JSON + table)
	$(PY) -m minimotovla bench

# LeRobot's own loader on an export (not part of `make test`): lerobot pins an older torch than ours, so it gets a
# virtual environment of its own (several GB: a CUDA build of torch; `rm -rf .venv-lerobot` to install again).
# torchvision 0.24 still decodes video with PyAV, which the check uses (torchcodec needs FFmpeg's libraries).
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_PY   := $(LEROBOT_VENV)/bin/python
LEROBOT_PINS ?= lerobot==0.4.4 torch==2.9.1 torchvision==0.24.1
LEROBOT_EPISODES ?= 3

$(LEROBOT_VENV)/.installed:
	@test -x $(LEROBOT_PY) || $(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_PY) -m pip install --quiet --upgrade pip
	$(LEROBOT_PY) -m pip install --quiet $(LEROBOT_PINS)
	@touch $@

lerobot-check: install $(LEROBOT_VENV)/.installed  ## export a few smoke-preset labeled demos and load them with LeRobot's LeRobotDataset
	$(PY) -m minimotovla generate --preset smoke --datasets labeled --workers 1
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && set -e && \
	  $(PY) -m minimotovla export --format lerobot labeled "$$tmp/lerobot" --preset smoke \
	    --episodes $(LEROBOT_EPISODES) --require-actions && \
	  HF_HUB_OFFLINE=1 HF_HOME="$$tmp/hf" $(LEROBOT_PY) scripts/lerobot_check.py "$$tmp/lerobot"

clean:
	rm -rf outputs student .pytest_cache
