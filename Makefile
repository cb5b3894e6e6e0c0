# Two commands do all the set-up on a fresh machine with Python 3.11 and the package registries:
#   make demo   - virtual environment, pinned dependencies, a synthetic scene mapped to out/demo
#   make test   - the same environment, then the whole test suite
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# DDS stays on this machine: every process started from here that may start rclpy
# discovers only on localhost, in a random domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import random; print(random.randint(1, 100))')
export AMENT_PREFIX_PATH := $(abspath $(VENV))
unexport _ROS_WHEELS_BOOTSTRAP_COMPLETE

.PHONY: demo test venv clean bench bench-peer gpu-check weights seg-weights material-ablation seg-cross-family

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt 2>$(VENV)/pip.log \
		|| { cat $(VENV)/pip.log; exit 1; }
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . 2>$(VENV)/pip.log \
		|| { cat $(VENV)/pip.log; exit 1; }
	$(PY) -c "import torch, rclpy, skimage, trimesh, rosbags, jointfusion_ros"
	test -x $(VENV)/bin/jointfusion
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/jointfusion demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider test

bench: $(STAMP)
	$(VENV)/bin/jointfusion bench integrate

# The map core against Open3D on the same frames (Open3D is a benchmark-only extra, never a
# runtime dependency); the figures in the README and docs/benchmarks/integrate.md.
bench-peer: $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check open3d-cpu==0.19.0
	$(VENV)/bin/jointfusion bench integrate --peer open3d --eager --out docs/benchmarks

# On a machine with a CUDA GPU only (under 8 minutes): the CUDA tests and the GPU timings, one table.
gpu-check: $(STAMP)
	$(PY) test/benchmarks/gpu_check.py --out out/gpu_check

# The recipe of the shipped fusion weights (jointfusion_ros/models/weights/): four online runs on
# generated scenes 0-99, run side by side on 2 CPU cores (about 30 minutes; v3 runs its 600 steps to the
# end, 23 min beside one other run in session 29, longer beside three); resumable with --resume.
WEIGHTS_DIR := jointfusion_ros/models/weights
TRAIN := $(VENV)/bin/jointfusion train-fusion --accumulate 2 --threads 1 --checkpoint-every 50 --quiet
weights: $(STAMP)
	$(TRAIN) --out runs/v1_scalar --variant v1 --semantics scalar --steps 900 --tail 9 & \
	$(TRAIN) --out runs/v1_none --variant v1 --semantics none --steps 900 --tail 9 & \
	$(TRAIN) --out runs/v2_none --variant v2 --semantics none --steps 700 --tail 7 --max-minutes 30 & \
	$(TRAIN) --out runs/v3_scalar --variant v3 --semantics scalar --steps 600 --tail 9 --max-minutes 60 & \
	wait
	cp runs/v1_scalar/fusion_v1.safetensors $(WEIGHTS_DIR)/fusion_v1.safetensors
	cp runs/v1_none/fusion_v1.safetensors $(WEIGHTS_DIR)/fusion_v1_nosem.safetensors
	cp runs/v2_none/fusion_v2.safetensors $(WEIGHTS_DIR)/fusion_v2.safetensors
	cp runs/v3_scalar/fusion_v3.safetensors $(WEIGHTS_DIR)/fusion_v3.safetensors

# The recipe of the shipped light segmentation weights: two unimodal stages (96x96 renders of
# scenes 0-99, SGD with Nesterov momentum as published), then the fused model (128x128 renders,
# AdamW, which from scratch converges faster than SGD; see the README), then two fine-tuning
# stages of the whole fused model at lower learning rates on fresh samples (--seed), then the
# gravity-aware stages: the depth encoder widened to the HHA-style input, scenes of both families,
# appearance randomisation and class-balanced losses, then a second stage at a lower rate, then a
# third that draws family B twice as often as A with a stronger class balance (session 21). About
# 5 h 25 min on 1 core (the three gravity-aware stages took 59, 23 and 95 min here, beside other runs).
# --prefetch renders the batches on the second core (the same batches; with session 31's culled
# renders a step of the third stage's recipe took 0.72-0.86 s against 3.1 s).
SEG := $(VENV)/bin/jointfusion train-seg --batch 8 --threads 1 --prefetch --quiet
seg-weights: $(STAMP)
	$(SEG) --out runs/seg_rgb --modality rgb --steps 400 --val-every 100 --image-size 96
	$(SEG) --out runs/seg_depth --modality depth --steps 400 --val-every 100 --image-size 96
	$(SEG) --out runs/seg_light --modality rgbd --steps 4000 --val-every 250 --image-size 128 \
		--optimizer adamw --lr 2e-3 --weight-decay 1e-2 \
		--init-rgb runs/seg_rgb/state.pt --init-depth runs/seg_depth/state.pt
	$(SEG) --out runs/seg_light_ft --modality rgbd --steps 4000 --val-every 500 --image-size 128 \
		--optimizer adamw --lr 1e-3 --weight-decay 1e-2 --seed 1 --init runs/seg_light/state.pt
	$(SEG) --out runs/seg_light_ft2 --modality rgbd --steps 3000 --val-every 500 --image-size 128 \
		--optimizer adamw --lr 7e-4 --weight-decay 1e-2 --seed 2 --init runs/seg_light_ft/state.pt
	$(SEG) --out runs/seg_light_hha --modality rgbd --depth-input hha --families a b --appearance --class-balance \
		--init runs/seg_light_ft2/seg_light_rgbd.safetensors --optimizer adamw --lr 7e-4 --weight-decay 1e-2 \
		--seed 3 --steps 2000 --val-every 250 --image-size 128
	$(SEG) --out runs/seg_light_hha2 --modality rgbd --depth-input hha --families a b --appearance --class-balance \
		--init runs/seg_light_hha/seg_light_rgbd.safetensors --optimizer adamw --lr 5e-4 --weight-decay 1e-2 \
		--seed 4 --steps 1000 --val-every 250 --image-size 128
	$(SEG) --out runs/seg_light_hha3 --modality rgbd --depth-input hha --families a b --family-weights 1 2 \
		--appearance --class-balance --balance-power 0.75 --init runs/seg_light_hha2/seg_light_rgbd.safetensors \
		--optimizer adamw --lr 5e-4 --weight-decay 1e-2 --seed 6 --steps 1800 --val-every 300 --image-size 128
	cp runs/seg_light_hha3/seg_light_rgbd.safetensors $(WEIGHTS_DIR)/seg_light.safetensors

# The fusion ablation under the material noise (README, "Semantics and fusion"): v1 trained on
# that preset without semantics and with the scalar, one-hot and embedding semantic inputs (the
# same frames in each run), then the benchmark on the test scenes with the same noise, then the
# same without and with the scalar input on 2400 frames; about 2 x 13 + 35 min of training and
# 26 + 10 min of benchmark on 2 cores. Not shipped weights.
MAT := runs/material_weights
MAT_METHODS := tsdf+gt tsdf+net v1+net v1@$(MAT)/fusion_v1_mat_none.safetensors \
	$(foreach s,scalar onehot embedding,v1+gt@$(MAT)/fusion_v1_mat_$(s).safetensors v1+net@$(MAT)/fusion_v1_mat_$(s).safetensors)
MAT_BENCH := --seeds 100 101 102 103 104 --frames 24 --size 256 --max-depth 4 --jobs 2 --sweep 2 \
	--samples 30000 --fps-sizes 128 --fps-frames 3
material-ablation: $(STAMP)
	$(TRAIN) --out runs/mat_v1_none --variant v1 --semantics none --steps 900 --tail 9 --noise material & \
	$(TRAIN) --out runs/mat_v1_scalar --variant v1 --semantics scalar --steps 900 --tail 9 --noise material & \
	wait
	$(TRAIN) --out runs/mat_v1_onehot --variant v1 --semantics onehot --steps 900 --tail 9 --noise material & \
	$(TRAIN) --out runs/mat_v1_embedding --variant v1 --semantics embedding --steps 900 --tail 9 --noise material & \
	wait
	mkdir -p $(MAT)
	for s in none scalar onehot embedding; do \
		cp runs/mat_v1_$$s/fusion_v1.safetensors $(MAT)/fusion_v1_mat_$$s.safetensors; done
	$(VENV)/bin/jointfusion bench accuracy --out runs/bench_material --noise material --methods $(MAT_METHODS) \
		$(MAT_BENCH)
	$(TRAIN) --out runs/mat2400_v1_none --variant v1 --semantics none --steps 2400 --tail 9 --noise material & \
	$(TRAIN) --out runs/mat2400_v1_scalar --variant v1 --semantics scalar --steps 2400 --tail 9 --noise material & \
	wait
	for s in none scalar; do \
		cp runs/mat2400_v1_$$s/fusion_v1.safetensors $(MAT)/fusion_v1_mat2400_$$s.safetensors; done
	$(VENV)/bin/jointfusion bench accuracy --out runs/bench_material2400 --noise material \
		--methods v1@$(MAT)/fusion_v1_mat2400_none.safetensors v1+gt@$(MAT)/fusion_v1_mat2400_scalar.safetensors \
		v1+net@$(MAT)/fusion_v1_mat2400_scalar.safetensors \
		$(MAT_BENCH)

# The cross-family protocol of the segmenter in both directions (README, "Semantics"): the same
# short recipe (the fused net from scratch, gravity-aware depth, appearance randomisation, class
# balance; 800 steps: 13 min on family A, 43 min on family B, whose scenes render slower) trained
# on family A alone and on family B alone, then each scored on both families in 2D (bench seg)
# and in 3D (bench accuracy, classic geometry, with the ground-truth upper bound). Not shipped.
XF_TRAIN := $(SEG) --modality rgbd --depth-input hha --appearance --class-balance --optimizer adamw --lr 2e-3 \
	--weight-decay 1e-2 --steps 800 --val-every 200 --image-size 128 --seed 11
XF_BENCH := --methods tsdf+gt tsdf+net --seeds 100 101 102 --frames 24 --size 256 --max-depth 4 --sweep 2 \
	--samples 30000 --noise tof --fps-frames 0
seg-cross-family: $(STAMP)
	$(XF_TRAIN) --out runs/seg_x800_a --families a & $(XF_TRAIN) --out runs/seg_x800_b --families b & wait
	$(VENV)/bin/jointfusion bench seg --nets runs/seg_x800_a/seg_light_rgbd.safetensors \
		runs/seg_x800_b/seg_light_rgbd.safetensors --image-sizes 128 --per-scene 6 --families a b --out runs/bench_seg_x
	for n in a b; do for f in a b; do \
		$(VENV)/bin/jointfusion bench accuracy --out runs/bench_x800_$$n$$f --family $$f \
			--seg-weights runs/seg_x800_$$n/seg_light_rgbd.safetensors $(XF_BENCH) || exit 1; done; done

clean:
	rm -rf $(VENV) out build install log
