"""Training runs: their bookkeeping (checkpoints, metrics), collectives across workers, TensorBoard."""
