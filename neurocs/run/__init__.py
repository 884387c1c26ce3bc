"""The run machinery: configuration, the stage contract, the artifact cache, the pipeline, the CLI, the
distributed worker, ablations and the launcher. The core frame names no stage: stages are found through
entry points."""
