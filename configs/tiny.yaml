# A seconds-to-a-minute CPU run of the whole pipeline: the end-to-end and quality-floor tests use it.
# Relative paths resolve against this folder; tests override run.runs_dir and dataset.root.
run:
  name: tiny
  runs_dir: ../runs
  device: cpu
  seed: 0
  num_threads: 2

dataset:
  kind: synthetic
  root: ../data/synthetic

synth:
  frames: 8
  seed: 3

stage1:
  levels: [8, 16]
  num_bases: 4
  steps: 60
  instances_per_batch: 8
  rays_per_instance: 96
  n_samples: 16
  ray_max_side: 32
  checkpoint_every: 20
  log_every: 10
  preview_instances: 2
  mesh_instances: 1
  mesh_resolution: 24
  eval_instances: 16
  eval_n_samples: 16

stage2:
  splits: [train, val]
  map_size: 32
  n_samples: 24
  batch_instances: 16
  panels: 2

stage3:
  crop_size: 32
  epochs: 40
  val_every: 40
  lr: 0.003
  batch_size: 16
  bf16: false
  decoder_channels: 32
  score_channels: 32
  pnp_proposals: 16
  pnp_iter: 6

stage4:
  splits: [val]
  num_proposals: 32
  pictures: 1
