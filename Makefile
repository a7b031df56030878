# prosip — every target builds its own .venv from nothing when needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.13.0
# setuptools' one notice for every editable install of a package-dir layout ("Editable installation … be careful
# with folders … of the same name"): nothing in pyproject.toml removes it, so the install hides that one message.
EDITABLE_QUIET := PYTHONWARNINGS='ignore:Editable installation:UserWarning'

.PHONY: run test lint bench soak fuzz venv clean caches model commercial-model translation-model results

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIN)
	$(EDITABLE_QUIET) $(BIN)/python -m pip install --quiet -e '.[train,viewer,dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/python -m prosip.tools.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m prosip.tools.bench --out runs/bench/default.json
	$(BIN)/python -m prosip.tools.bench --paper-size --skip daemon,options --out runs/bench/paper.json

soak: $(STAMP)
	$(BIN)/python -m prosip.tools.soak

fuzz: $(STAMP)
	$(BIN)/python -m prosip.tools.fuzz

# --- the default model (docs/RESULTS.md, "Pose quality"): hours of CPU, never part of the tests ---------
V1 := e86e9d1
V5 := d7d337f
V6 := 763551a
V7 := d4f1a1b
V8 := 69afe70
COMMERCIAL_V1 := b459197
DATASETS := cmu hdm05 reactidle bandai
CACHES := $(DATASETS:%=cache/%.npz)

cache/%.npz: | $(STAMP)
	$(BIN)/prosip-prepare ../shared/data/$* -o $@ --mirror --still $(if $(filter cmu,$*),--speeds 0.8$(comma)1.25) --jobs 2

# CMU's training clips easing into a held crouch (stage 9, docs/DATA.md "Held crouches").
cache/cmu_crouch.npz: | $(STAMP)
	$(BIN)/prosip-prepare ../shared/data/cmu -o $@ --mirror --crouch --jobs 2

comma := ,

caches: $(CACHES)

runs/v1/default_v1.pt runs/v1/default_v1.onnx:
	mkdir -p runs/v1
	git show $(V1):models/default.pt > runs/v1/default_v1.pt
	git show $(V1):models/default.onnx > runs/v1/default_v1.onnx

runs/v5/default_v5.onnx:
	mkdir -p runs/v5
	git show $(V5):models/default.onnx > runs/v5/default_v5.onnx

runs/v6/default_v6.onnx:
	mkdir -p runs/v6
	git show $(V6):models/default.onnx > runs/v6/default_v6.onnx

runs/v7/default_v7.onnx:
	mkdir -p runs/v7
	git show $(V7):models/default.onnx > runs/v7/default_v7.onnx

runs/v8/default_v8.onnx:
	mkdir -p runs/v8
	git show $(V8):models/default.onnx > runs/v8/default_v8.onnx

runs/commercial_v1/commercial_v1.onnx:
	mkdir -p runs/commercial_v1
	git show $(COMMERCIAL_V1):models/commercial.onnx > runs/commercial_v1/commercial_v1.onnx

# Fine-tunes the previous default (v1) on all four datasets in seven stages (models/configs/default_stage1.toml,
# default.toml, then default_stage3.toml and default_stage4.toml: the rest stances, default_stage5.toml: the
# joint-position term, default_stage6.toml and default_stage7.toml: dropout), widens the result to the paper's
# widths computing the same function and trains that (default_stage8.toml), fine-tunes that with held crouches
# (default_stage9.toml), then on the daemon's streaming schedule (default_stage10.toml), and exports its last
# checkpoint as the streaming graph with the sensored bones' anchor filtered over five frames (docs/RESULTS.md,
# "v9"); resumable: run it again after a stop.
# One resumable training stage: $(call train_stage,CONFIG,RUN_DIR[,INIT_CHECKPOINT]) resumes RUN_DIR/last.pt
# when a stop left one, else starts (from INIT_CHECKPOINT when given).
train_stage = if [ -f $(2)/last.pt ]; then $(BIN)/prosip-train --config $(1) --resume --threads 1; \
	else $(BIN)/prosip-train --config $(1) $(if $(3),--init $(3)) --threads 1; fi

model: $(CACHES) cache/cmu_crouch.npz runs/v1/default_v1.pt
	$(call train_stage,models/configs/default_stage1.toml,runs/default_stage1,runs/v1/default_v1.pt)
	$(call train_stage,models/configs/default.toml,runs/default,runs/default_stage1/best.pt)
	$(call train_stage,models/configs/default_stage3.toml,runs/default_stage3,runs/default/best.pt)
	$(call train_stage,models/configs/default_stage4.toml,runs/default_stage4,runs/default_stage3/best.pt)
	$(call train_stage,models/configs/default_stage5.toml,runs/default_stage5,runs/default_stage4/best.pt)
	$(call train_stage,models/configs/default_stage6.toml,runs/default_stage6,runs/default_stage5/best.pt)
	$(call train_stage,models/configs/default_stage7.toml,runs/default_stage7,runs/default_stage6/best.pt)
	[ -f runs/default_stage8_init.pt ] || $(BIN)/python -m prosip.tools.widen_checkpoint runs/default_stage7/best.pt \
	  -o runs/default_stage8_init.pt --width 256 --lstm-hidden 128 --latent 1024
	$(call train_stage,models/configs/default_stage8.toml,runs/default_stage8,runs/default_stage8_init.pt)
	$(call train_stage,models/configs/default_stage9.toml,runs/default_stage9,runs/default_stage8/best.pt)
	$(call train_stage,models/configs/default_stage10.toml,runs/default_stage10,runs/default_stage9/step1000.pt)
	$(BIN)/prosip-export runs/default_stage10/last.pt -o models/default.onnx --weights models/default.pt \
	  --anchor-smoothing 2 --graph stream

# The same network on the commercially usable sources only (CMU, HDM05, ReActIdle): models/commercial.onnx.
# Two stages: the paper's losses from scratch (models/configs/commercial.toml), then what the default's stages
# 3-7 added, in one fine-tune (commercial_stage2.toml: rest stances, the inference path, joints, dropout).
commercial-model: cache/cmu.npz cache/hdm05.npz cache/reactidle.npz
	$(call train_stage,models/configs/commercial.toml,runs/commercial)
	$(call train_stage,models/configs/commercial_stage2.toml,runs/commercial_v2,runs/commercial/best.pt)
	$(BIN)/prosip-export runs/commercial_v2/best.pt -o models/commercial.onnx --weights models/commercial.pt --anchor-smoothing 2

# The translation stage's network (models/translation.onnx, docs/TRANSLATION.md) on the commercially usable
# sources (CMU, HDM05, ReActIdle), validated on their own validation splits; resumable.
translation-model: cache/cmu.npz cache/hdm05.npz cache/reactidle.npz
	$(BIN)/prosip-train-translation cache/cmu.npz cache/hdm05.npz cache/reactidle.npz --val-split val \
	  --weights 0.6,0.2,0.2 -o runs/translation --steps 6000 --threads 1 $(if $(wildcard runs/translation/last.pt),--resume) \
	  --export models/translation.onnx

# Every table of docs/RESULTS.md "Pose quality" (prepares the evaluation caches it needs).
results: $(STAMP) runs/v1/default_v1.onnx runs/v8/default_v8.onnx runs/commercial_v1/commercial_v1.onnx
	$(BIN)/python -m prosip.tools.results --model default=models/default.onnx --model commercial=models/commercial.onnx \
	  --model v8=runs/v8/default_v8.onnx --model commercial_v1=runs/commercial_v1/commercial_v1.onnx \
	  --model v1=runs/v1/default_v1.onnx \
	  --out docs/results --threads 2

clean:
	rm -rf $(VENV) build *.egg-info
