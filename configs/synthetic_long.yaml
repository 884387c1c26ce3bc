# A longer synthetic run (issue 14's "longer configuration"): 3x the world, 4x the student's steps (64 epochs on
# 3x the cars), L1 NOCS loss, bf16 only where the CPU has native bf16 (stage3.bf16: auto).
# Measured (seed 0, 2-core Sapphire-Rapids-class Xeon with AMX, float32 matmul 272 GFLOP/s): ~43 min
# (world ~3.5 min, stage 1 670 s, stage 2 297 s, stage 3 1,321 s, stage 4 44 s), peak RSS 2.16 GB; about
# 1.25x the stage-3 time on a CPU without native bf16. AP40 3D Moderate: base 15.66, pnp 15.24 (0.97x),
# pnp_fusion 25.64 (1.64x), pnp_fusion_ivw 31.00 (1.98x), oracle 39.13; student 9.4 cm (README).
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
  backbone: resnet18        # the default's student (pipeline.yaml): half width, three stages, 32-channel decoder
  backbone_width: 32
  backbone_stages: 3
  decoder_channels: 32
  crop_size: 64
  enlarge: 2.0
  epochs: 64                # ~2,900 steps on the 85 % of the train frames not held out (the default: 50 epochs, ~750)
  lr: 0.004
  nocs_loss: l1
  val_every: 8
  bf16: auto

stage4:
  nocs_source: student
  fusion: true
  primary: pnp_fusion_ivw   # as pipeline.yaml; pnp and pnp_fusion (the paper's) are written and tabled beside it
  splits: [val]
