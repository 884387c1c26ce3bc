"""The embedded default data: a synthetic KITTI-format world with exact NOCS, and a simulated detector.

Layout written by :func:`generate_world`::

    <root>/training/image_2/NNNNNN.png      1242x375 RGB (ray-cast, shaded, blurred, noisy)
    <root>/training/label_2/NNNNNN.txt      KITTI label rows (Car, Pedestrian, Misc), near to far
    <root>/training/calib/NNNNNN.txt        KITTI's real calibration (neurocs.synth.calib)
    <root>/training/velodyne/NNNNNN.bin     float32 x4, Lidar frame, 64 beams, +-50 deg azimuth
    <root>/training/depth_dense/NNNNNN.png  uint16 m*256 simulated depth completion
    <root>/training/instance_2/NNNNNN.png   uint16: 0 background, k = label row k + 1 (visible pixels)
    <root>/training/kins/instances.json     KINS-style COCO json (i_segm visible, a_segm amodal; label_row,
                                            layer_order = rank by distance = label row)
    <root>/ImageSets/train.txt, val.txt
    <root>/exact/NNNNNN.npz                 exact NOCS, instance ids, depth, amodal masks (read_exact)
    <root>/detections/{train,val}/NNNNNN.txt  simulated base-detector results (16 columns), detector.json
                                            (its config and identity; other detector configs of the same
                                            world: detections-<identity>/, made by ensure_detections)
    <root>/world.json                       config, identity, counts -- written last
"""
from neurocs.synth.detector import detect_frame, detector_identity, ensure_detections, simulate_detections
from neurocs.synth.preview import write_preview
from neurocs.data.exact import ExactFrame, read_exact
from neurocs.synth.world import GENERATOR_VERSION, OCCLUSION_THRESHOLDS, generate_world, is_complete, split_ids, world_identity

__all__ = ["ExactFrame", "GENERATOR_VERSION", "OCCLUSION_THRESHOLDS", "detect_frame", "detector_identity",
           "ensure_detections", "generate_world", "is_complete",
           "read_exact", "simulate_detections", "split_ids", "world_identity", "write_preview"]
