"""stage2_labels stage package."""
