# posenoise: two commands set everything up.
#   make demo   installs (if needed) and runs the main job on the embedded default data
#   make test   installs (if needed) and runs the fast test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
DATA   ?= ../shared/data
OUT    ?= runs/demo
PYTEST_ARGS ?=

STAMP := $(VENV)/.installed

.PHONY: install test test-slow demo clean

install: $(STAMP)

$(STAMP): pyproject.toml scripts/ensure-system-deps.sh
	@scripts/ensure-system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@$(PY) -c "import open3d, gtsam, filterpy, torch, torchvision, cv2, evo" \
		|| { echo "error: the environment in $(VENV) does not import; run 'make clean install'" >&2; exit 1; }
	@touch $@

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

# Until the noise/VO/memory pipeline exists, the main job is: the trajectory evaluation
# (APE/RPE, cross-checked against evo) of the real TUM RGB-D trajectories in $(DATA), and the
# embedded simulator: three houses, their guided tours, a preview picture, EMQA's Table 2 noise rows
# on those tours (the full 20-tour table: posenoise noise table --out DIR) and the render benchmark.
demo: $(STAMP)
	$(VENV)/bin/posenoise traj demo --data $(DATA) --out $(OUT)/traj --force
	$(VENV)/bin/posenoise scenes make --count 3 --seed 0 --out $(OUT)/scenes --force
	$(VENV)/bin/posenoise tours make --scenes $(OUT)/scenes --spec emqa --out $(OUT)/tours --force
	$(VENV)/bin/posenoise sim preview $(OUT)/scenes/house_0000.json --tour $(OUT)/tours/house_0000_tour.json --out $(OUT)/preview.png
	$(VENV)/bin/posenoise noise table --tours $(OUT)/tours --multipliers 0.5,1 --out $(OUT)/noise_table --force
	$(VENV)/bin/posenoise sim bench --size 128

clean:
	rm -rf $(VENV) *.egg-info
