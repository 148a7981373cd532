# modattn — the newcomer's commands: `make demo`, `make test` (`make setup` builds .venv alone).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.modattn-setup
# `make test` runs on these versions (LeRobot 0.6.1); `make lock` rewrites the file from .venv.
LOCK := requirements/lock-lerobot-0.6.1.txt
# `make test-latest`: a second environment with the newest LeRobot that pyproject.toml allows.
VENV_LATEST := .venv-latest
STAMP_LATEST := $(VENV_LATEST)/.modattn-setup
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup test demo clean-demo setup-latest test-latest lock

setup: $(STAMP)

$(STAMP): pyproject.toml $(LOCK) plugins/lerobot_policy_modattn/pyproject.toml scripts/find_python.sh scripts/setup_venv.sh
	PYTHON="$(PYTHON)" scripts/setup_venv.sh $(VENV) $(LOCK)
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(PY) -m modattn_data.demo --out demo_out

clean-demo:
	rm -rf demo_out

setup-latest: $(STAMP_LATEST)

$(STAMP_LATEST): pyproject.toml plugins/lerobot_policy_modattn/pyproject.toml scripts/find_python.sh scripts/setup_venv.sh
	rm -rf $(VENV_LATEST)
	PYTHON="$(PYTHON)" scripts/setup_venv.sh $(VENV_LATEST)
	touch $(STAMP_LATEST)

test-latest: $(STAMP_LATEST)
	$(VENV_LATEST)/bin/python -m pytest -q -p no:cacheprovider tests

lock: $(STAMP)
	{ echo "# Versions \`make setup\` / \`make test\` install with (pip constraints: pip install -e '.[test]' -c THIS)."; \
	  echo "# Regenerate from a working .venv: make lock"; \
	  $(PY) -m pip freeze --exclude-editable | grep -v -E '^(#|-e )'; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)
