"""stage4_localize stage package."""
