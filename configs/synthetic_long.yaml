# A longer synthetic run (issue 14's "longer configuration"): 3x the world, 4x the student's steps (64 epochs on
# 3x the cars), the default's binned NOCS head, bf16 only where the CPU has native bf16 (stage3.bf16: auto).
# Measured (seed 0, the default's student: binned head, crop 1.5x the box; 2-core Sapphire-Rapids-class Xeon
# with AMX, float32 matmul 309 GFLOP/s at its report, bf16 auto, alone): stage 3 630 s, stage 4 32 s, peak RSS
# 1.92 GB with stages 1-2 from the cache (their first run: stage 1 1,155 s shared with a CI run, not a timing
# claim, stage 2 76 s, peak RSS 2.56 GB). AP40 3D Moderate on its val split (docs/RESULTS.md): base 12.38, pnp
# 36.30 (2.93x), pnp_fusion 52.66 (4.25x), pnp_fusion_ivw 45.32 (3.66x), oracle 49.60; student 9.2 cm against
# the exact NOCS (labels 5.4), mask IoU 0.866 (the regression head: pnp 25.30, student 10.6 cm, IoU 0.849).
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
  enlarge: 1.5
  epochs: 64                # ~2,900 steps on the 85 % of the train frames not held out (the default: 50 epochs, ~750)
  lr: 0.004
  nocs_bins: 32             # the default's binned NOCS head, BCE mask at 3x weight (pipeline.yaml)
  mask_loss: bce
  w_mask: 3.0
  nocs_loss: l1
  val_every: 8
  bf16: auto

stage4:
  nocs_source: student
  fusion: true
  primary: pnp_fusion_ivw   # as pipeline.yaml; pnp and pnp_fusion (the paper's) are written and tabled beside it
  splits: [val]
