"""stage1_shape stage package."""
