# A longer synthetic run (issue 14's "longer configuration"): 3x the world and 2x the student's epochs,
# bf16 only where the CPU has native bf16 (stage3.bf16: auto). Estimated from the measured per-step costs
# of the default run: ~30-40 min on 2 AMX cores (world ~4 min, stage 1 ~6, stage 2 ~5, stage 3 ~16-25,
# stage 4 ~2), about 2x that on a CPU without AMX; minutes on one GPU.
# NOT YET MEASURED end to end: its AP figures are not in README until a run has produced them.
#   neurocs-pipeline --config configs/synthetic_long.yaml run --stages all
# Relative paths resolve against this folder.
run:
  name: synthetic_long
  runs_dir: ../runs
  device: auto
  seed: 0
  num_threads: 2

dataset:
  kind: synthetic
  root: ../data/synthetic
  train_split: train
  val_split: val

synth:
  frames: 600               # 300 train / 300 val frames (~1,750 / ~1,640 cars)
  seed: 0

stage1:
  variant: M
  num_bases: 16
  levels: [8, 16, 32]
  steps: 1600

stage2:
  splits: [train]

stage3:
  backbone: resnet18
  crop_size: 64
  epochs: 64                # ~3,000 steps on the 85 % of the train frames not held out (the default: 48 epochs, 720)
  lr: 0.002
  nocs_loss: l1
  val_every: 8
  bf16: auto

stage4:
  nocs_source: student
  fusion: true
  primary: pnp_fusion_ivw   # as pipeline.yaml; pnp and pnp_fusion (the paper's) are written and tabled beside it
  splits: [val]
