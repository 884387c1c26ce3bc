# The default run: the embedded synthetic KITTI-format world, sized for a 2-core CPU.
# Every key is documented in `neurocs-pipeline config --docs`; override any with --set KEY=VALUE.
run:
  name: synthetic
  runs_dir: runs            # relative paths resolve against this file's folder
  device: auto              # CUDA when present, else CPU
  seed: 0
  num_threads: 2

dataset:
  kind: synthetic           # generated on first use under <root>/<identity>/
  root: data/synthetic
  train_split: train
  val_split: val

synth:
  frames: 200
  seed: 0

stage1:
  variant: M                # M | ML | MC | MLC
  num_bases: 16             # paper: 64 (configs/kitti.yaml)
  levels: [8, 16, 32]
  steps: 800                # x 16 instances x 128 rays x 32 samples: ~2-3 min on 2 idle cores

stage2:
  splits: [train]           # add val for analysis (quality on val, student val metrics against labels)

stage3:
  backbone: resnet18        # paper: resnet50 (configs/kitti.yaml)
  backbone_width: 32        # half of torchvision's width, layer4 left out, a 32-channel decoder: 0.37 vs 1.51 GFLOP
  backbone_stages: 3        #   per crop, more steps in the same seconds (bench/bench_student.py, docs/RESULTS.md)
  decoder_channels: 32
  crop_size: 64
  enlarge: 1.5              # the crop 1.5x the box, with some context (paper: 1.0, configs/kitti.yaml): pnp, the paper's
                            #   fusion and the student's error better than at 1.0 and at 2.0 on 2 worlds x 3 seeds (docs/RESULTS.md)
  epochs: 50                # stage 3 176 s in float32 at 316 GFLOP/s (2 cores): ~5.8 min scaled to 160 GFLOP/s
  lr: 0.004
  nocs_bins: 32             # the NOCS paper's binned head (32 bins per axis, two-hot cross-entropy) instead of L1 regression:
                            #   it follows one mode where a crop does not tell front from back (docs/DESIGN.md §1.3)
  mask_loss: bce            # with the binned head the mask needs BCE and 3x its weight to keep up (bench_student r8)
  w_mask: 3.0
  nocs_loss: l1             # the regression's loss where nocs_bins is 0 (paper's head: configs/kitti.yaml)
  holdout_fraction: 0.15    # train frames kept out of training: stage 4 calibrates pnp_fusion_ivw on them
  val_every: 10
  bf16: auto                # bf16 only where the CPU (or GPU) has native bf16: 1.25x here at the same error (README)

stage4:
  nocs_source: student
  fusion: true
  primary: pnp_fusion_ivw   # the published results/; pnp, pnp_fusion (the paper's 50/50) and the rest beside it
  splits: [val]
