"""Reports: the run report and its sections, the results document written from runs."""
