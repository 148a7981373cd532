# modattn — the newcomer's commands: `make demo`, `make test` (`make setup` builds .venv alone).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.modattn-setup
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup test demo clean-demo

setup: $(STAMP)

$(STAMP): pyproject.toml plugins/lerobot_policy_modattn/pyproject.toml scripts/find_python.sh
	@set -e; \
	if [ ! -x $(PY) ]; then \
	  base=$$(PYTHON="$(PYTHON)" scripts/find_python.sh); \
	  echo "creating $(VENV) with $$base"; \
	  "$$base" -m venv $(VENV); \
	fi; \
	$(PY) -m pip install --quiet --upgrade pip; \
	$(PY) -m pip install --quiet -e '.[test]'; \
	$(PY) -m pip install --quiet --no-deps -e plugins/lerobot_policy_modattn; \
	if $(PY) -m pip show opencv-python >/dev/null 2>&1; then \
	  $(PY) -m pip uninstall --quiet -y opencv-python; \
	  $(PY) -m pip install --quiet --force-reinstall --no-deps opencv-python-headless; \
	fi; \
	$(PY) -c "import cv2, mujoco, robosuite, pinocchio, lerobot, modattn_data, modattn_train, lerobot_policy_modattn; print('environment ready:', 'lerobot', lerobot.__version__, 'robosuite', robosuite.__version__, 'mujoco', mujoco.__version__)"; \
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(PY) -m modattn_data.demo --out demo_out

clean-demo:
	rm -rf demo_out
