# Real KITTI with the paper's settings. Point dataset.root at a KITTI object root:
#   <root>/training/{image_2,label_2,calib,velodyne}/  <root>/training/depth_dense/ (PENet, optional)
#   <root>/training/kins/instances.json (KINS masks)   <root>/ImageSets/{train,val}.txt
# and dataset.detections at a folder of base-detector result files: <detections>/{train,val}/NNNNNN.txt
# (e.g. DID-M3D outputs; their z column is the direct depth used by scale fusion).
run:
  name: kitti
  runs_dir: ../runs
  device: auto
  seed: 0
  num_threads: 0

dataset:
  kind: kitti
  root: /data/kitti/object
  detections: /data/kitti/did_m3d_results
  instance_format: kins
  kins_json: kins/instances.json
  depth_dir: depth_dense
  train_split: train
  val_split: val

stage1:
  variant: M                # M | ML | MC | MLC (MC / MLC need depth_dir)
  num_bases: 64             # paper
  levels: [16, 32, 64, 128]
  feat_dim: 4
  hidden: 64
  crop_size: 64             # encoder input (the in-memory bank holds N x 4 x S x S floats)
  ray_max_side: 64          # ray grid per instance: ~15k KITTI train cars x <= 64 x 64 px fits in ~6 GB
  n_samples: 64
  rays_per_instance: 256
  instances_per_batch: 64
  steps: 60000
  checkpoint_every: 1000
  log_every: 100
  hq_min_height: 40.0       # paper: bases from instances >= 40 px tall and not occluded
  hq_max_occlusion: 0
  kl: true
  dense_prior: true

stage2:
  splits: [train, val]
  map_size: 128
  n_samples: 96

stage3:
  backbone: resnet50        # paper
  crop_size: 128
  epochs: 60
  batch_size: 64

stage4:
  nocs_source: student
  fusion: true
  splits: [val]
