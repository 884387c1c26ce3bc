"""Utilities every layer uses: atomic writes, errors naming their file, seeds, hardware facts,
progress bars."""
