# Set-up is part of every target: a fresh machine needs nothing but `make demo` or `make test`.
VENV    := .venv
PYTHON  := $(VENV)/bin/python
STAMP   := $(VENV)/.installed-stamp
DATASETS ?= $(abspath ../shared/datasets)

export MINARI_DATASETS_PATH ?= $(DATASETS)
# One torch thread per process: tests, benchmarks and sweep trials run processes side by side on
# the 2 cores (two 1-thread jobs do more work than one 2-thread job; README, "Training speed and bf16").
export OMP_NUM_THREADS ?= 1

# The one-step student of the DMGDP chain as served, its weights stored as fp16: the chain's score at
# one network pass (models/halfcheetah-medium.md); MODEL=models/halfcheetah-medium-dmgdp.onnx serves the
# chain. SOURCE_MODEL is the fp32 file it was made from (`dmgdp quantize` reads fp32 models only).
MODEL ?= models/halfcheetah-medium-dmgdp-served-fp16.onnx
SOURCE_MODEL ?= models/halfcheetah-medium-dmgdp-served.onnx

.PHONY: setup demo toy test test-fast bench lock clean

setup: $(STAMP)

# The ROS packages install as pip packages too (console scripts policy_node, sim_bridge); `compat` editable
# mode puts their folders on sys.path, so `import dmgdp_ros` finds dmgdp_ros/dmgdp_ros.
# requirements.lock pins every dependency to the versions the suite passed with (`make lock` rewrites it).
$(STAMP): pyproject.toml dmgdp_ros/setup.py sim_bridge/setup.py requirements.lock
	test -x $(PYTHON) || python3 -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --disable-pip-version-check -c requirements.lock -e ".[train,ros,sim,ogbench,dev]"
	$(PYTHON) -m pip install --quiet --disable-pip-version-check -c requirements.lock \
		--config-settings editable_mode=compat -e ./dmgdp_ros -e ./sim_bridge
	touch $(STAMP)

lock: $(STAMP)
	{ echo "# The dependency set the test suite passed with (pip freeze of .venv, editable packages left out)."; \
	  echo "# make installs with it as constraints (pip -c); regenerate after a dependency change: make lock"; \
	  $(PYTHON) -m pip freeze --exclude-editable; } > requirements.lock

# The shipped model served by the ROS 2 node, driving MuJoCo HalfCheetah over topics.
demo: $(STAMP)
	$(VENV)/bin/dmgdp closed-loop --model $(MODEL) --env HalfCheetah-v5 --episodes 3 --mode lockstep --seed 0

# The paper's Figure 1 task: runs/toy/figure1.png
toy: $(STAMP)
	$(VENV)/bin/dmgdp toy --out-dir runs/toy

# Two pytest-xdist workers, a test file each at a time (its fixtures built once): most tests wait on
# processes and DDS, so two share the 2 cores well. Each worker has its own DDS domains (tests/ros_helpers.py).
TEST_WORKERS ?= 2
XDIST := -n $(TEST_WORKERS) --dist loadfile

test: $(STAMP)
	$(VENV)/bin/pytest tests $(XDIST)

# The inner loop: no DDS, no Ray, nothing slow (markers in tests/conftest.py).
test-fast: $(STAMP)
	$(VENV)/bin/pytest tests -m "not ros and not ray and not slow" -q $(XDIST)

bench: $(STAMP)
	$(VENV)/bin/dmgdp bench train-step --algo dmgdp --obs-dim 17 --act-dim 6 --batch 256 --actor-update both
	$(VENV)/bin/dmgdp bench train-step --algo dql --obs-dim 17 --act-dim 6 --batch 256 --actor-update both
	$(VENV)/bin/dmgdp bench train-step --algo dql --obs-dim 17 --act-dim 6 --batch 256 --precision fp32 --compile both
	$(VENV)/bin/dmgdp quantize $(SOURCE_MODEL) --out runs/bench/int8.onnx --skip-check
	$(VENV)/bin/dmgdp bench inference --model $(MODEL) --model $(SOURCE_MODEL) --model runs/bench/int8.onnx
	$(VENV)/bin/dmgdp bench inference --model $(MODEL) --profile
	$(VENV)/bin/dmgdp bench inference --model models/halfcheetah-medium-dmgdp-onestep.onnx --backend native --backend onnxruntime
	$(VENV)/bin/dmgdp bench ros --model $(MODEL)
	$(VENV)/bin/dmgdp bench ros --model $(MODEL) --robots 8 --rate-hz 50
	$(VENV)/bin/dmgdp bench closed-loop --model $(MODEL) --env HalfCheetah-v5 --realtime-episodes 3 --rate-hz 125

clean:
	rm -rf $(VENV) runs build install log
