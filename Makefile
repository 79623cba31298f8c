# posenoise: two commands set everything up.
#   make demo   installs (if needed) and runs the main job on the embedded default data
#   make test   installs (if needed) and runs the fast test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
DATA   ?= data
OUT    ?= runs/demo
PYTEST_ARGS ?=

STAMP := $(VENV)/.installed

.PHONY: install test test-slow demo fig8 fig8-ablation vo-table qa-table gpu-check bench clean

install: $(STAMP)

$(STAMP): pyproject.toml scripts/ensure-system-deps.sh
	@scripts/ensure-system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@$(PY) -c "import open3d, gtsam, filterpy, torch, torchvision, cv2, evo" \
		|| { echo "error: the environment in $(VENV) does not import; run 'make clean install'" >&2; exit 1; }
	@touch $@

# The suite runs on TEST_WORKERS processes (pytest-xdist; a test file stays on one process, so its
# module fixtures are built once), each with one torch / BLAS thread: two threads in each of two
# processes on two cores made the suite several times slower. TEST_WORKERS=0 runs it in this process.
# PYTHONDONTWRITEBYTECODE (set in some containers) is dropped for the suite: without bytecode caches
# every one of its ~25 subprocesses compiles the package again and each worker re-rewrites the test
# modules' assertions (about 0.6 s a process on the 2-core AMD EPYC host).
TEST_WORKERS ?= 2
TEST_RUN = env -u PYTHONDONTWRITEBYTECODE $(if $(filter-out 0 1,$(TEST_WORKERS)),OMP_NUM_THREADS=1 MKL_NUM_THREADS=1) $(PY) -m pytest \
	$(if $(filter-out 0 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile)
test: $(STAMP)
	$(TEST_RUN) $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(TEST_RUN) -m slow $(PYTEST_ARGS)

# The GPU check (docs/scaling.md): the GPU and torch's CUDA build, vo bench, memory bench, a slice of the
# paper profile's VO training with the profile's time estimated from it, torchrun on nccl with two GPUs;
# one JSON (GPU_CHECK_OUT). Exits 2 on a machine without CUDA.
GPU_CHECK_OUT ?= runs/gpu-check.json
gpu-check: $(STAMP)
	PY=$(PY) scripts/gpu-check --out $(GPU_CHECK_OUT)

# The main job: `posenoise reproduce` (the EMQA pose-noise study: Table 2, Fig. 8, the sweep and
# report.md; resumable, so a second `make demo` skips the finished stages; a progress bar per long
# stage, plain progress lines in a log) at PROFILE (quick: about 50 minutes on a quiet 2-core AMD
# EPYC host, 2026-12-22, its seven VO sets 27.6 min of it; CI runs PROFILE=smoke), after the real-data trajectory evaluation (APE/RPE of the TUM RGB-D
# trajectories in $(DATA), the repository's data/ by default, cross-checked against evo); then the Sim2Real check on the
# 30 real fr1_rpy frames (Open3D, the study's learned VO, DVO and zero motion against motion capture;
# memories from GT and noisy poses), a preview picture of a held-out house and the render, VO-training
# and memory benchmarks.
PROFILE ?= quick
# the Sim2Real semantic map needs a learned encoder and mapper: those of `make qa-table`, when it has run
S2R_SEMANTIC = $(if $(wildcard $(QA_OUT)/ego/model.pt),$(if $(wildcard $(QA_OUT)/s0/learned/semmap/model.pt),--ego $(QA_OUT)/ego --mapper $(QA_OUT)/s0/learned/semmap))
demo: $(STAMP)
	$(VENV)/bin/posenoise traj demo --data $(DATA) --out $(OUT)/traj --force
	$(VENV)/bin/posenoise reproduce --profile $(PROFILE) --out $(OUT)/study
	$(VENV)/bin/posenoise sim2real --tum $(DATA)/tum/fr1_rpy_first30 --every 1 --blur 0 --vo $(OUT)/study/vo/emqa \
		--dvo $(DATA)/trajectories/freiburg1_rpy-dvo_first100.txt $(S2R_SEMANTIC) --out $(OUT)/sim2real --force
	$(VENV)/bin/posenoise sim preview $(OUT)/study/data/scenes_test/house_0000.json --tour $(OUT)/study/data/tours_test/house_0000_tour.json --out $(OUT)/preview.png
	$(VENV)/bin/posenoise sim bench --size 128
	$(VENV)/bin/posenoise vo bench --profile quick --pairs 256
	$(VENV)/bin/posenoise memory bench --size 128 --cells 250 --features 64 --memory-dim 256

# Every benchmark three times, with the host, in one table (docs/benchmarks.md)
bench: $(STAMP)
	$(VENV)/bin/posenoise bench --runs 3

# The VO study (quick profile, resumable over sessions through its record; docs/vo.md): EMQA Table 2's
# egomotion rows over VO_SEEDS training seeds, each trained 24 epochs (re-trained under EMQA's protocol,
# ILQR 1x and Proportional 0.5x with sensor noise; the pre-trained stand-in in PointNav-VO's
# challenge2020 set-up, zero-shot; a noiseless sanity row; the ILQR recipe on open-loop pair episodes),
# evaluated on the full tours of 10 held-out houses and their first 233 steps, noiseless and driven
# with ILQR 1x noise, each learned row also with TTA and refined by Open3D; then the ablation (flip, TTA,
# action embedding, input size, epochs, 4x pairs). On 2 cores a Table 2 set takes about 45 minutes with
# its evaluations (13 sets, about 10 hours), the ablation about 7 hours.
VO_OUT ?= runs/vo
VO_SEEDS ?= 3
VO_PART ?= all
# The study keeps its record in git (results/vo: the finished stages without their weights and pair
# shards, and the summary), so it goes on from where the last machine left it; VO_RECORD= (empty)
# runs without it.
VO_RECORD ?= results/vo
vo-table: $(STAMP)
	$(VENV)/bin/posenoise vo study --profile quick --seeds $(VO_SEEDS) --part $(VO_PART) --out $(VO_OUT) \
		$(if $(VO_RECORD),--record $(VO_RECORD)) --quiet

# EMQA's Table 1 (`posenoise qa table`, docs/memory_qa.md): every QA method of the paper (LangOnly,
# EgoSemSeg, SMNetDecoder, the three EgoBuffer models, LingUNet, LingUNet +temporal) on held-out
# houses' short and full tours, in the top-down and the egocentric pixel output spaces, over the
# table1 section's training seeds (3 at quick), with learned features and the oracle upper bound; resumable (a
# stopped run continues from its finished stages). PROFILE=smoke runs every stage at smoke size (CI).
QA_OUT ?= runs/qa
QA_PROFILE ?= $(if $(filter smoke,$(PROFILE)),smoke,quick)
PN := $(VENV)/bin/posenoise
qa-table: $(STAMP)
	$(PN) qa table --profile $(QA_PROFILE) --out $(QA_OUT) --quiet

# EMQA's Fig. 8 at the paper's geometry (2 cm cells, 250-cell crops, learned features, fresh Noise1x
# draws every epoch, early stopping, retraining from scratch (fine-tuning in the ablation), short and
# full tours, 5 seeds with 95 % CIs): `make fig8` runs the headline, `make fig8-ablation` the
# one-factor ablation into the same OUT; both are resumable (a stopped run continues from its finished
# stages and epochs) and write OUT/report.md. PROFILE=smoke runs both parts at smoke size (CI does).
# FIG8_WORKERS processes share the cores (LingUNet's steps barely use a second thread).
FIG8_PROFILE ?= $(if $(filter smoke,$(PROFILE)),smoke,fig8)
FIG8_OUT ?= $(if $(filter runs/demo,$(OUT)),runs/fig8,$(OUT))
FIG8_WORKERS ?= 2
# The fig8 profile keeps its record in git (results/fig8: the finished stages without their weights,
# the summary, report.md and the figures), so a study that outlives a machine goes on in the next one;
# FIG8_RECORD= (empty) runs without it.
FIG8_RECORD ?= $(if $(filter fig8,$(FIG8_PROFILE)),results/fig8)
FIG8_ARGS = --profile $(FIG8_PROFILE) --workers $(FIG8_WORKERS) --out $(FIG8_OUT) $(if $(FIG8_RECORD),--record $(FIG8_RECORD))
# The record was built with AVX2 kernels. On an AVX-512 host a run with the record pins torch, oneDNN,
# MKL and numpy to their AVX2 kernels, so that the weights it rebuilds are the recorded bytes
# (docs/fig8.md, "The record"); FIG8_PIN= (empty) runs the host's own kernels.
AVX2_PIN = ATEN_CPU_CAPABILITY=avx2 DNNL_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
	NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"
FIG8_PIN ?= $(if $(FIG8_RECORD),$(if $(shell grep -m1 -ow avx512f /proc/cpuinfo 2>/dev/null),$(AVX2_PIN)))
fig8: $(STAMP)
	$(FIG8_PIN) $(PN) fig8 $(FIG8_ARGS) --part $(if $(filter smoke,$(FIG8_PROFILE)),all,headline)

fig8-ablation: $(STAMP)
	$(FIG8_PIN) $(PN) fig8 $(FIG8_ARGS) --part ablation

clean:
	rm -rf $(VENV) *.egg-info
