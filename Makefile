# make test  : create .venv if missing, install torch, then the package (editable, dev extra), run tests
# make demo  : the main job: fixed s_max vs TDHD execution of the shipped tracked-state policies
#              on both suites, printed as the paper's Table I / Table II (runs/demo/tables.md)
# make demo-image : the same for the shipped image policy on the needle suite (runs/demo_image)
# make demo-tissue  : fixed-horizon vs TDHD of the shipped tissue image policy (runs/demo_tissue)
# make train-demo : the recorded command that produced the shipped image checkpoint and its thresholds
# make train-tissue : the same for the tissue suite (checkpoints/pi0_tissue.pt, tdhd_pi0_tissue)
# make reproduce  : collection -> training -> calibration -> evaluation sweep, from nothing, for
#                   both suites (runs/reproduce/needle, runs/reproduce/tissue)
# make demo-mock  : the TDHD gate on the mock dual-arm env (seconds)
# make train-needle-state / train-tissue-state : the recorded commands of the tracked-state
#                   policies (checkpoints/needle_state.pt, tissue_state.pt and their TDHD strategies)
# make train-needle-octo / train-needle-rdt / train-tissue-octo / train-tissue-rdt : the diffusion baselines on the state recipes'
#                   data and training (checkpoints/<suite>_<family>.pt, tdhd_<suite>_<family>)
# make train-needle-image : the needle image policy in the estimated object frame, from nothing
#                   (checkpoints/needle_image.pt and its TDHD strategy tdhd_needle_image; docs/results.md)
# make train-tissue-image : the same for the tissue suite, with one round of demonstrations from the policy's
#                   own states (checkpoints/tissue_image.pt and tdhd_tissue_image; docs/results.md)
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.tdhd_rl-installed

# the demo checkpoint (docs/results.md): data seed 0, training seed 0, 6000 steps of batch 64
DEMO_DATA ?= data/needle
DEMO_RUN ?= runs/pi0_needle
DEMO_CKPT ?= checkpoints/pi0_needle.pt
DEMO_STRATEGY ?= tdhd_pi0_needle
DEMO_EPISODES ?= 50
NEEDLE_STATE_CKPT ?= checkpoints/needle_state.pt
TISSUE_STATE_CKPT ?= checkpoints/tissue_state.pt
TISSUE_DATA ?= data/tissue
TISSUE_RUN ?= runs/pi0_tissue
TISSUE_CKPT ?= checkpoints/pi0_tissue.pt
TISSUE_STRATEGY ?= tdhd_pi0_tissue
REPRO ?= runs/reproduce
NEEDLE_STATE_EPISODES ?= 1000
TISSUE_STATE_EPISODES ?= 400
# the state recipes' collections (collect keeps the episodes already on disk)
NEEDLE_STATE_COLLECT = $(BIN)/python -m tdhd_rl.collect 'tasks=[needle]' observation=state out_dir=data/needle_suite episodes_per_task=$(NEEDLE_STATE_EPISODES) seed=20000
TISSUE_STATE_COLLECT = $(BIN)/python -m tdhd_rl.collect suite=tissue 'tasks=[tissue]' observation=state out_dir=data/tissue_suite episodes_per_task=$(TISSUE_STATE_EPISODES) seed=20000

.PHONY: install test test-slow demo demo-image demo-tissue demo-mock train-demo train-tissue train-needle-state train-tissue-state train-needle-octo train-needle-rdt train-tissue-octo train-tissue-rdt train-needle-image train-tissue-image reproduce reproduce-needle reproduce-tissue clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -e ".[dev,hardware,cluster]"
	touch $@

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

demo: $(STAMP)
	rm -rf runs/demo
	$(BIN)/python -m tdhd_rl.evaluate --multirun env=needle checkpoint=$(NEEDLE_STATE_CKPT) strategy=fixed,tdhd_needle_state \
		episodes=$(DEMO_EPISODES) video.episodes=0 hydra.sweep.dir=runs/demo/needle hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.evaluate --multirun env=tissue checkpoint=$(TISSUE_STATE_CKPT) strategy=fixed,tdhd_tissue_state \
		episodes=$(DEMO_EPISODES) video.episodes=0 hydra.sweep.dir=runs/demo/tissue hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.summarize runs/demo --out runs/demo/tables.md --plot runs/demo/sweep.png

demo-image: $(STAMP)
	rm -rf runs/demo_image
	$(BIN)/python -m tdhd_rl.evaluate --multirun checkpoint=$(DEMO_CKPT) strategy=fixed,$(DEMO_STRATEGY) \
		episodes=$(DEMO_EPISODES) hydra.sweep.dir=runs/demo_image hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.summarize runs/demo_image --out runs/demo_image/tables.md --plot runs/demo_image/sweep.png

demo-tissue: $(STAMP)
	rm -rf runs/demo_tissue
	$(BIN)/python -m tdhd_rl.evaluate --multirun env=tissue checkpoint=$(TISSUE_CKPT) strategy=fixed,$(TISSUE_STRATEGY) \
		episodes=$(DEMO_EPISODES) hydra.sweep.dir=runs/demo_tissue hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.summarize runs/demo_tissue --out runs/demo_tissue/tables.md --plot runs/demo_tissue/sweep.png

demo-mock: $(STAMP)
	$(BIN)/python -m tdhd_rl.demo

train-demo: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect out_dir=$(DEMO_DATA) seed=0
	$(BIN)/python -m tdhd_rl.train policy=pi0 data_dir=$(DEMO_DATA) out_dir=$(DEMO_RUN) seed=0 steps=6000 augment_shift=4
	$(BIN)/python -m tdhd_rl.calibrate checkpoint=$(DEMO_RUN)/policy.pt data_dir=$(DEMO_DATA) \
		out=conf/strategy/$(DEMO_STRATEGY).yaml report_dir=docs/calibration
	mkdir -p $(dir $(DEMO_CKPT)) && cp $(DEMO_RUN)/policy.pt $(DEMO_CKPT)

train-tissue: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect suite=tissue out_dir=$(TISSUE_DATA) seed=0
	$(BIN)/python -m tdhd_rl.train suite=tissue policy=pi0 data_dir=$(TISSUE_DATA) out_dir=$(TISSUE_RUN) seed=0 steps=6000 augment_shift=4
	$(BIN)/python -m tdhd_rl.calibrate suite=tissue checkpoint=$(TISSUE_RUN)/policy.pt data_dir=$(TISSUE_DATA) \
		out=conf/strategy/$(TISSUE_STRATEGY).yaml report_dir=docs/calibration
	mkdir -p $(dir $(TISSUE_CKPT)) && cp $(TISSUE_RUN)/policy.pt $(TISSUE_CKPT)

# the tracked-state policies (docs/results.md, "Tracked-state policies"): state-only collections
# (nothing rendered). The needle policy: 1000 whole-suite episodes (one episode runs reach, pick
# and regrasp), data seed 20000; pi0_object (TCP targets in the object frame) with chunks of
# H = 25 steps, a sample (clean-chunk) head and an action expert of width 96, training seed 0,
# 15000 steps of batch 64 on one thread
train-needle-state: $(STAMP)
	$(NEEDLE_STATE_COLLECT)
	$(BIN)/python -m tdhd_rl.train policy=pi0_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25 policy.prediction=sample \
		policy.expert_width=96 out_dir=runs/needle_state seed=0 steps=15000 threads=1
	$(BIN)/python -m tdhd_rl.calibrate checkpoint=runs/needle_state/policy.pt data_dir=data/needle_suite 'tasks=[needle]' \
		out=conf/strategy/tdhd_needle_state.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp runs/needle_state/policy.pt $(NEEDLE_STATE_CKPT)

# the tissue policy: 400 whole-suite episodes (one episode runs reach, lift and resection), data
# seed 20000; pi0_object_staged (per-stage action statistics), stage-balanced batches, chunks of
# H = 25 steps and a sample (clean-chunk) head (docs/policy.md, "Sample prediction"), 20000 steps
train-tissue-state: $(STAMP)
	$(TISSUE_STATE_COLLECT)
	$(BIN)/python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=pi0_object_staged balance=stage data_dir=data/tissue_suite \
		policy.horizon=25 policy.prediction=sample out_dir=runs/tissue_state seed=0 steps=20000 threads=1
	$(BIN)/python -m tdhd_rl.calibrate suite=tissue checkpoint=runs/tissue_state/policy.pt data_dir=data/tissue_suite 'tasks=[tissue]' \
		out=conf/strategy/tdhd_tissue_state.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp runs/tissue_state/policy.pt $(TISSUE_STATE_CKPT)

# the paper's diffusion baselines (docs/results.md, "The paper's diffusion baselines"): the needle state
# policy's collection (collect keeps the episodes already on disk) and its training recipe (H = 25,
# expert width 96, 15000 steps of batch 64, one thread) with family octo / rdt: DDPM
# noise-prediction training, deterministic DDIM sampling; TDHD calibrated as for the flow policy
train-needle-octo train-needle-rdt: train-needle-%: $(STAMP)
	$(NEEDLE_STATE_COLLECT)
	$(BIN)/python -m tdhd_rl.train policy=$*_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25 \
		policy.expert_width=96 out_dir=runs/needle_$* seed=0 steps=15000 threads=1
	$(BIN)/python -m tdhd_rl.calibrate checkpoint=runs/needle_$*/policy.pt data_dir=data/needle_suite 'tasks=[needle]' \
		out=conf/strategy/tdhd_needle_$*.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp runs/needle_$*/policy.pt checkpoints/needle_$*.pt

# the same baselines on the tissue state recipe (its collection, per-stage action statistics
# through the *_object_staged configs, stage-balanced batches, H = 25, 20000 steps of batch 64, one thread)
train-tissue-octo train-tissue-rdt: train-tissue-%: $(STAMP)
	$(TISSUE_STATE_COLLECT)
	$(BIN)/python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=$*_object_staged balance=stage data_dir=data/tissue_suite \
		policy.horizon=25 out_dir=runs/tissue_$* seed=0 steps=20000 threads=1
	$(BIN)/python -m tdhd_rl.calibrate suite=tissue checkpoint=runs/tissue_$*/policy.pt data_dir=data/tissue_suite 'tasks=[tissue]' \
		out=conf/strategy/tdhd_tissue_$*.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp runs/tissue_$*/policy.pt checkpoints/tissue_$*.pt

# the image policy in the estimated object frame (docs/results.md, "In the estimated object frame"):
# 600 labelled whole-suite episodes with the three views (data seed 20000), the width-128 stem
# pretrained on 12,849 labelled expert frames (python -m tdhd_rl.pretrain), pi0_localize_estimate
# (the reference from the left wrist's estimate) with the state recipe's action settings, 10000 steps
# of batch 64 on two threads (the test split's loss every 2500 steps: it does not change the weights trained), TDHD
# calibrated on its test split; each stage resumes where it stopped
NEEDLE_IMAGE_RUN ?= runs/image/needle_est
train-needle-image: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect 'tasks=[needle]' out_dir=data/needle_img_suite episodes_per_task=600 seed=20000
	$(BIN)/python -m tdhd_rl.pretrain policy.width=128 policy.depth=3 out_dir=runs/image/pretrain_needle_w128
	$(BIN)/python -m tdhd_rl.train policy=pi0_localize_estimate 'policy.estimate_cameras=[left_wrist]' policy.width=128 \
		policy.depth=3 policy.horizon=25 policy.prediction=sample policy.expert_width=96 'tasks=[needle]' data_dir=data/needle_img_suite \
		init_stem=runs/image/pretrain_needle_w128/stem.pt out_dir=$(NEEDLE_IMAGE_RUN) seed=0 steps=10000 augment_shift=4 \
		'augment_cameras=[exterior]' threads=2 eval_every=2500
	$(BIN)/python -m tdhd_rl.calibrate checkpoint=$(NEEDLE_IMAGE_RUN)/policy.pt data_dir=data/needle_img_suite 'tasks=[needle]' \
		out=conf/strategy/tdhd_needle_image.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp $(NEEDLE_IMAGE_RUN)/policy.pt checkpoints/needle_image.pt

# the tissue image policy, the needle recipe with the tissue state recipe's action settings: 600
# labelled whole-suite episodes with the three views (data seed 20000), the width-128 stem pretrained
# on the tissue subtasks' labelled expert frames, pi0_localize_estimate_staged (the left arm's targets
# from the left wrist view's estimate of the lesion point, the right arm's from its estimate of the
# cut target: the view the pretrained head locates both best from; per-stage action statistics),
# stage-balanced batches, H = 25, the sample head, 10000 steps of batch 64 on two threads; then one round of
# demonstrations from that policy's own states (200 whole-suite episodes, data seed 70000: it drives the first
# k steps, k uniform in [0, 120], 25 actions a chunk, the expert the rest) and the policy fine-tuned on them and
# the 600, 3000 steps at lr 1e-4. Evaluated with jaw_hold=6 (docs/results.md)
TISSUE_IMAGE_RUN ?= runs/image/tissue_est
train-tissue-image: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect suite=tissue 'tasks=[tissue]' out_dir=data/tissue_img_suite episodes_per_task=600 seed=20000
	$(BIN)/python -m tdhd_rl.pretrain suite=tissue policy.width=128 policy.depth=3 out_dir=runs/image/pretrain_tissue_w128
	$(BIN)/python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=pi0_localize_estimate_staged 'policy.estimate_cameras=[left_wrist]' \
		balance=stage policy.width=128 policy.depth=3 policy.horizon=25 policy.prediction=sample data_dir=data/tissue_img_suite \
		init_stem=runs/image/pretrain_tissue_w128/stem.pt out_dir=$(TISSUE_IMAGE_RUN) seed=0 steps=10000 augment_shift=4 \
		'augment_cameras=[exterior]' threads=2
	$(BIN)/python -m tdhd_rl.collect suite=tissue 'tasks=[tissue]' out_dir=data/tissue_img_takeover seed=70000 episodes_per_task=200 \
		takeover.checkpoint=$(TISSUE_IMAGE_RUN)/policy.pt takeover.max_step=120 takeover.execute=25
	$(BIN)/python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=pi0_localize_estimate_staged 'policy.estimate_cameras=[left_wrist]' \
		balance=stage policy.width=128 policy.depth=3 policy.horizon=25 policy.prediction=sample \
		'data_dir=[data/tissue_img_suite,data/tissue_img_takeover]' init_from=$(TISSUE_IMAGE_RUN)/policy.pt out_dir=$(TISSUE_IMAGE_RUN)_to1 \
		seed=0 steps=3000 lr=1e-4 warmup_steps=100 augment_shift=4 'augment_cameras=[exterior]' threads=2
	$(BIN)/python -m tdhd_rl.calibrate suite=tissue checkpoint=$(TISSUE_IMAGE_RUN)_to1/policy.pt data_dir=data/tissue_img_suite 'tasks=[tissue]' \
		out=conf/strategy/tdhd_tissue_image.yaml report_dir=docs/calibration
	mkdir -p checkpoints && cp $(TISSUE_IMAGE_RUN)_to1/policy.pt checkpoints/tissue_image.pt

reproduce: reproduce-needle reproduce-tissue

reproduce-needle: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect out_dir=$(REPRO)/needle/data seed=0
	$(BIN)/python -m tdhd_rl.train policy=pi0 data_dir=$(REPRO)/needle/data out_dir=$(REPRO)/needle/pi0 seed=0 steps=6000 augment_shift=4
	$(BIN)/python -m tdhd_rl.calibrate checkpoint=$(REPRO)/needle/pi0/policy.pt data_dir=$(REPRO)/needle/data \
		out=$(REPRO)/needle/conf/strategy/tdhd_calibrated.yaml
	$(BIN)/python -m tdhd_rl.evaluate +experiment=ablation checkpoint=$(REPRO)/needle/pi0/policy.pt \
		hydra.sweep.dir=$(REPRO)/needle/eval/fixed hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.evaluate checkpoint=$(REPRO)/needle/pi0/policy.pt \
		'hydra.searchpath=[file://$(abspath $(REPRO))/needle/conf]' strategy=tdhd_calibrated hydra.run.dir=$(REPRO)/needle/eval/tdhd threads=1
	$(BIN)/python -m tdhd_rl.summarize $(REPRO)/needle/eval --out $(REPRO)/needle/tables.md --plot $(REPRO)/needle/sweep.png

reproduce-tissue: $(STAMP)
	$(BIN)/python -m tdhd_rl.collect suite=tissue out_dir=$(REPRO)/tissue/data seed=0
	$(BIN)/python -m tdhd_rl.train suite=tissue policy=pi0 data_dir=$(REPRO)/tissue/data out_dir=$(REPRO)/tissue/pi0 seed=0 steps=6000 augment_shift=4
	$(BIN)/python -m tdhd_rl.calibrate suite=tissue checkpoint=$(REPRO)/tissue/pi0/policy.pt data_dir=$(REPRO)/tissue/data \
		out=$(REPRO)/tissue/conf/strategy/tdhd_calibrated.yaml
	$(BIN)/python -m tdhd_rl.evaluate +experiment=tissue_ablation checkpoint=$(REPRO)/tissue/pi0/policy.pt \
		hydra.sweep.dir=$(REPRO)/tissue/eval/fixed hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1
	$(BIN)/python -m tdhd_rl.evaluate env=tissue checkpoint=$(REPRO)/tissue/pi0/policy.pt \
		'hydra.searchpath=[file://$(abspath $(REPRO))/tissue/conf]' strategy=tdhd_calibrated hydra.run.dir=$(REPRO)/tissue/eval/tdhd threads=1
	$(BIN)/python -m tdhd_rl.summarize $(REPRO)/tissue/eval --out $(REPRO)/tissue/tables.md --plot $(REPRO)/tissue/sweep.png

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis outputs multirun runs/demo
