# pd_teleop — set-up and entry points.
#   make test                 lint (ruff) and the test suite, every skip with its reason
#                             (creates .venv on first use)
#   make demo [OUT=dir]       the two sites as two processes over DDS, MuJoCo arms, real time
#   make experiment OUT=dir   replicate the paper's Section IV (no DDS, deterministic)
#   make docs                 regenerate the parameter tables of docs/nodes.md
#   make bench                servo loop cost and steadiness against baselines (< 5 min):
#                             prints a table, writes bench.json and docs/performance.md,
#                             appends benchmarks/history.jsonl
#   make bench-smoke [OUT=dir]  every bench part briefly (CI): bench.json only
#
# The venv uses Python 3.12: `python3.12` if it runs, else `python3` if it is 3.12
# (Ubuntu 24.04), else pyenv's 3.12. Where a ROS 2 Jazzy install is sourced
# (ROS_DISTRO=jazzy and rclpy importable) the venv sees it (--system-site-packages) and
# the ROS wheels are not installed.

SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
OUT   ?=

define find_python
for c in python3.12 python3 $$(ls -d $$(pyenv root 2>/dev/null)/versions/3.12.*/bin/python3.12 2>/dev/null | sort -V | tail -n 1); do \
  if "$$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' >/dev/null 2>&1; then echo "$$c"; exit 0; fi; \
done; echo "error: no Python 3.12 found (tried python3.12, python3, pyenv 3.12.*)" >&2; exit 1
endef

.PHONY: venv test lint demo experiment bench bench-smoke clean

venv: $(VENV)/.installed

# With a sourced ROS 2 Jazzy (ROS_DISTRO=jazzy and rclpy importable by the chosen Python)
# the venv sees the system packages and keeps the system numpy (ROS's compiled packages
# are built against it); pin comes from PyPI only if the ROS install has no pinocchio.
$(VENV)/.installed: requirements.txt requirements-ros.txt setup.py package.xml
	@set -e; py=$$($(find_python)); echo "using $$py ($$($$py --version))"; \
	if [ "$$ROS_DISTRO" = jazzy ] && $$py -c 'import rclpy' >/dev/null 2>&1; then \
	  echo "ROS 2 Jazzy is sourced: using its rclpy, messages and numpy"; \
	  $$py -m venv --system-site-packages $(VENV); \
	  skip='numpy'; $$py -c 'import pinocchio' >/dev/null 2>&1 && skip='numpy|pin'; \
	  grep -vE "^($$skip)==" requirements.txt > $(VENV)/requirements-with-ros.txt; \
	  $(PY) -m pip install -q -r $(VENV)/requirements-with-ros.txt; \
	else \
	  $$py -m venv $(VENV); \
	  $(PY) -m pip install -q -r requirements.txt -r requirements-ros.txt; \
	fi; \
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .; \
	touch $@

test: venv lint
	$(PY) -m pytest -q -rs

# ruff (pinned in requirements.txt), configured in ruff.toml
lint: venv
	$(PY) -m ruff check .

experiment: venv
	$(PY) -m pd_teleop.experiment $(if $(OUT),--out $(OUT),)

demo: venv
	$(PY) -m pd_teleop.nodes.demo $(if $(OUT),--out $(OUT),)

bench: venv
	$(PY) benchmarks/bench.py

bench-smoke: venv
	$(PY) benchmarks/bench.py --smoke --out $(if $(OUT),$(OUT),build/bench-smoke)

clean:
	rm -rf $(VENV) build install log

# The parameter tables of docs/nodes.md, regenerated from the nodes' Param rows.
.PHONY: docs
docs: venv
	$(PY) tools/gen_docs.py
