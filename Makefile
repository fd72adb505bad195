# connav: `make help` lists the targets.
PY ?= python
VENV ?= .venv
BIN := $(VENV)/bin

.DEFAULT_GOAL := help

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  %-10s %s\n", $$1, $$2}'

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/python ## create .venv and install the package with every extra (editable)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[rl,render,sweep,dev]"

test: install ## run the whole test suite
	$(BIN)/python -m pytest tests

lint: install ## ruff
	$(BIN)/ruff check .

bench: install ## benchmarks: print a table and write bench/results.json
	$(BIN)/python -m bench.run --out bench/results.json

demo: install ## animated GIF of a scripted team: docs/demo.gif
	$(BIN)/python -m connav_env.demo --out docs/demo.gif

sweep: install ## train the jobs of SWEEP_JOBS into RUNS_DIR, Table III's by default (name both to change; JOBS=2 at a time; resumable)
	JOBS=$(or $(JOBS),2) PYTHON=$(BIN)/python RUNS_DIR=$(RUNS_DIR) experiments/sweep.sh $(SWEEP_JOBS)

ship: install $(filter %_s0.json,$(RUN_EVALS)) ## pack RUNS_DIR/{cpo,trpo_bc,cpo_bc}_n{3,4,5}_s0/policy.pt (evaluated first where stale) into self-describing connav_rl/data/policy_<algo>_n<N>.pt
	$(BIN)/python experiments/ship_policies.py --algo cpo trpo_bc cpo_bc --seed 0 --n-robots 3 4 5 --runs-dir $(RUNS_DIR) --eval-dir $(EVAL_DIR)

# ---- results (docs/RESULTS.md): finished training runs live in $(RUNS_DIR)/<algo>_n<N>_s<seed>/
# (a run directory of python -m connav_rl.train with its policy.pt; see docs/RESULTS.md for the
# training commands). `make results` trains nothing: it evaluates every finished run on the 100
# test maps into $(EVAL_DIR)/<run>.json (again only when the run, the env or the evaluator changed),
# the reference policies into $(REF_DIR)/reference/, the validation-selected policy_best.pt of every
# run that has one into $(EVAL_DIR)/best/<run>.json, and regenerates the tables in $(RESULTS_MD)
# (Table III, its validation-selected twin, the former defaults' table from $(FORMER_EVAL_DIR)/*.json),
# the validation curves (runs of CURVES_N robots),
# Fig. 5a/b (runs of CURVES_N robots), Fig. 5c and the GIF (seed SHOW_SEED, SHOW_N robots).
# Table III: the sweep under the training defaults of 2026-12-24 (docs/DECISIONS.md, section 21).
SWEEP_JOBS ?= experiments/sweep_jobs_lambda2_warm_d002_le01_2m.txt
RUNS_DIR ?= results/runs_lambda2_warm_d002_le01_2m
EVAL_DIR ?= results/eval/lambda2_warm_d002_le01_2m
# the evaluations that belong to no one sweep: reference/, scripted_teacher/, bc_pretrain/
REF_DIR ?= results/eval
# the former defaults' sweep (a fresh actor, lambda_e = 1, d = 0.1 per step, 400k timesteps; experiments/sweep_jobs.txt)
FORMER_RUNS_DIR ?= results/runs
FORMER_EVAL_DIR ?= results/eval
TABLE_CAPTION ?= The training defaults since 2026-12-24 (the DAgger warm start from the lambda2 controller, lambda_e = 0.1, d = 0.02 per step), 2M timesteps; each run's last policy.pt.
ifeq ($(abspath $(EVAL_DIR)),$(abspath $(FORMER_EVAL_DIR)))
$(error EVAL_DIR=$(EVAL_DIR) is FORMER_EVAL_DIR, the former defaults' evaluations: name another EVAL_DIR, or FORMER_EVAL_DIR too)
endif
FIG_DIR ?= docs/results
RESULTS_MD ?= docs/RESULTS.md
CURVES_N ?= 3
SHOW_N ?= 3
SHOW_SEED ?= 0
SHOW_MAP ?= 0
RUNS := $(patsubst $(RUNS_DIR)/%/policy.pt,%,$(wildcard $(RUNS_DIR)/*/policy.pt))
RUN_EVALS := $(RUNS:%=$(EVAL_DIR)/%.json)
BEST_RUNS := $(filter $(RUNS),$(patsubst $(RUNS_DIR)/%/policy_best.pt,%,$(wildcard $(RUNS_DIR)/*/policy_best.pt)))
BEST_EVALS := $(BEST_RUNS:%=$(EVAL_DIR)/best/%.json)
FORMER_RUNS := $(patsubst $(FORMER_RUNS_DIR)/%/policy.pt,%,$(wildcard $(FORMER_RUNS_DIR)/*/policy.pt))
FORMER_EVALS := $(FORMER_RUNS:%=$(FORMER_EVAL_DIR)/%.json)
FORMER_TABLE_EVALS := $(sort $(FORMER_EVALS) $(wildcard $(FORMER_EVAL_DIR)/*.json))
# the experimental runs that clone the scripted controller (expert=scripted, experiments/sweep_jobs_scripted.txt)
SCRIPTED_DIR ?= results/runs_scripted
SCRIPTED_RUNS := $(patsubst $(SCRIPTED_DIR)/%/policy.pt,%,$(wildcard $(SCRIPTED_DIR)/*/policy.pt))
SCRIPTED_EVALS := $(SCRIPTED_RUNS:%=$(REF_DIR)/scripted_teacher/%.json)
SCRIPTED_BEST_EVALS := $(SCRIPTED_RUNS:%=$(REF_DIR)/scripted_teacher/best/%.json)
# the experimental runs with the DAgger warm start (algo.bc_pretrain, experiments/sweep_jobs_bc_pretrain.txt)
WARM_DIR ?= results/runs_bc_pretrain
WARM_RUNS := $(patsubst $(WARM_DIR)/%/policy.pt,%,$(wildcard $(WARM_DIR)/*/policy.pt))
WARM_EVALS := $(WARM_RUNS:%=$(REF_DIR)/bc_pretrain/%.json)
WARM_TABLE_EVALS := $(sort $(WARM_EVALS) $(wildcard $(REF_DIR)/bc_pretrain/*.json))
REF_EVALS := $(foreach p,scripted expert lambda2,$(foreach n,3 4 5,$(REF_DIR)/reference/$(p)_n$(n).json))
EVAL_DEPS := $(wildcard connav_env/*.py connav_env/maps/*.py) connav_rl/evaluate.py connav_rl/policy_eval.py connav_rl/policies.py connav_rl/models.py
# the tables take every evaluation present: git keeps the JSONs, not the runs' weights
TABLE_EVALS := $(sort $(RUN_EVALS) $(wildcard $(EVAL_DIR)/*.json))
BEST_TABLE_EVALS := $(sort $(BEST_EVALS) $(wildcard $(EVAL_DIR)/best/*.json))
# a finished run is one with an evaluation (git keeps a run's text and its evaluation, not its weights)
# and no checkpoint.pt without its policy.pt (a run training again beside its former evaluation)
TRAINING_RUNS := $(filter-out $(RUNS),$(patsubst $(RUNS_DIR)/%/checkpoint.pt,%,$(wildcard $(RUNS_DIR)/*/checkpoint.pt)))
FINISHED_RUNS := $(filter-out $(TRAINING_RUNS),$(notdir $(basename $(TABLE_EVALS))))
CURVE_RUNS := $(wildcard $(foreach r,$(FINISHED_RUNS),$(if $(findstring _n$(CURVES_N)_s,$(r)),$(RUNS_DIR)/$(r)/metrics.jsonl)))
VALIDATION_RUNS := $(wildcard $(CURVE_RUNS:%/metrics.jsonl=%/validation.jsonl))
SHOW_CPO_BC := $(RUNS_DIR)/cpo_bc_n$(SHOW_N)_s$(SHOW_SEED)
SHOW_TRPO_BC := $(RUNS_DIR)/trpo_bc_n$(SHOW_N)_s$(SHOW_SEED)

$(RUN_EVALS): $(EVAL_DIR)/%.json: $(RUNS_DIR)/%/policy.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(RUNS_DIR)/$* out=$@

$(FORMER_EVALS): $(FORMER_EVAL_DIR)/%.json: $(FORMER_RUNS_DIR)/%/policy.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(FORMER_RUNS_DIR)/$* out=$@

$(BEST_EVALS): $(EVAL_DIR)/best/%.json: $(RUNS_DIR)/%/policy_best.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(RUNS_DIR)/$*/policy_best.pt out=$@

$(SCRIPTED_EVALS): $(REF_DIR)/scripted_teacher/%.json: $(SCRIPTED_DIR)/%/policy.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(SCRIPTED_DIR)/$* out=$@

$(SCRIPTED_BEST_EVALS): $(REF_DIR)/scripted_teacher/best/%.json: $(SCRIPTED_DIR)/%/policy_best.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(SCRIPTED_DIR)/$*/policy_best.pt out=$@

$(WARM_EVALS): $(REF_DIR)/bc_pretrain/%.json: $(WARM_DIR)/%/policy.pt $(EVAL_DEPS) | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(WARM_DIR)/$* out=$@

$(REF_DIR)/reference/%.json: $(EVAL_DEPS) connav_rl/data/expert.pt | $(BIN)/python
	$(BIN)/python -m connav_rl.evaluate checkpoint=$(firstword $(subst _n, ,$*)) n_robots=$(lastword $(subst _n, ,$*)) out=$@

results: install $(RUN_EVALS) $(BEST_EVALS) $(FORMER_EVALS) $(SCRIPTED_EVALS) $(SCRIPTED_BEST_EVALS) $(WARM_EVALS) $(REF_EVALS) ## evaluate the runs of RUNS_DIR; tables, Fig. 5a-c, GIF (docs/RESULTS.md)
	$(BIN)/python -m connav_rl.plots table $(TABLE_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --caption "$(TABLE_CAPTION)"
ifneq ($(FORMER_TABLE_EVALS),)
	$(BIN)/python -m connav_rl.plots table $(FORMER_TABLE_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --marker results-table-former \
	    --caption "The former defaults (a fresh actor, lambda_e = 1, d = 0.1 per step), 400k timesteps; each run's last policy.pt."
endif
ifneq ($(BEST_TABLE_EVALS),)
	$(BIN)/python -m connav_rl.plots table $(BEST_TABLE_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --marker results-table-best \
	    --caption "Each run's policy_best.pt: its validation with the highest connected-success rate (100 validation maps, seeds 200000-200099)."
endif
ifneq ($(SCRIPTED_EVALS),)
	$(BIN)/python -m connav_rl.plots table $(SCRIPTED_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --marker results-table-scripted \
	    --caption "Experimental, not the paper's method: BC towards the scripted go-to-goal controller (expert=scripted); each run's last policy.pt."
	$(BIN)/python -m connav_rl.plots table $(SCRIPTED_BEST_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --marker results-table-scripted-best \
	    --caption "Experimental, not the paper's method: BC towards the scripted go-to-goal controller (expert=scripted); each run's policy_best.pt."
	$(BIN)/python -m connav_rl.plots validation $(SCRIPTED_RUNS:%=$(SCRIPTED_DIR)/%) --n-robots $(CURVES_N) --out $(FIG_DIR)/validation_scripted_n$(CURVES_N).png
endif
ifneq ($(WARM_TABLE_EVALS),)
	$(BIN)/python -m connav_rl.plots table $(WARM_TABLE_EVALS) $(REF_EVALS) --into $(RESULTS_MD) --marker results-table-bc-pretrain \
	    --caption "Experimental, not the paper's method: the DAgger warm start of the actor towards pi_E (algo.bc_pretrain.rounds=4 algo.bc_pretrain.teacher=expert, lambda_e = 1, d = 0.1); each run's last policy.pt."
endif
ifneq ($(wildcard $(WARM_DIR)/*_n$(CURVES_N)_s*/validation.jsonl),)
	$(BIN)/python -m connav_rl.plots validation $(dir $(wildcard $(WARM_DIR)/*_n$(CURVES_N)_s*/validation.jsonl)) --out $(FIG_DIR)/validation_bc_pretrain_n$(CURVES_N).png
	$(BIN)/python -m connav_rl.plots curves $(WARM_DIR) --n-robots $(CURVES_N) --out-reward $(FIG_DIR)/fig5a_reward_bc_pretrain.png --out-cost $(FIG_DIR)/fig5b_constraint_bc_pretrain.png
endif
ifneq ($(VALIDATION_RUNS),)
	$(BIN)/python -m connav_rl.plots validation $(dir $(VALIDATION_RUNS)) --out $(FIG_DIR)/validation_n$(CURVES_N).png
endif
ifneq ($(CURVE_RUNS),)
	$(BIN)/python -m connav_rl.plots curves $(dir $(CURVE_RUNS)) --n-robots $(CURVES_N) --out-reward $(FIG_DIR)/fig5a_reward.png --out-cost $(FIG_DIR)/fig5b_constraint.png
else
	@echo "skipped Fig. 5a/b: no evaluated run of $(CURVES_N) robots under $(RUNS_DIR)"
endif
ifneq ($(wildcard $(SHOW_CPO_BC)/policy.pt),)
ifneq ($(wildcard $(SHOW_TRPO_BC)/policy.pt),)
	$(BIN)/python -m connav_rl.plots lambda2 $(SHOW_CPO_BC) $(SHOW_TRPO_BC) --map-index $(SHOW_MAP) --out $(FIG_DIR)/fig5c_lambda2.png
else
	@echo "skipped Fig. 5c: no finished run $(SHOW_TRPO_BC)"
endif
	$(BIN)/python -m connav_rl.plots gif $(SHOW_CPO_BC) --map-index $(SHOW_MAP) --out $(FIG_DIR)/episode.gif
else
	@echo "skipped Fig. 5c and the GIF: no finished run $(SHOW_CPO_BC)"
endif

.PHONY: help install test lint bench demo sweep ship results
