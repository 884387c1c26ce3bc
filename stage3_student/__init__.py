"""stage3_student stage package."""
