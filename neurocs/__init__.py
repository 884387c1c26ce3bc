"""neurocs: the shared core, one subpackage per topic, layered bottom to top (docs/DESIGN.md §3; the
layering test checks it):

* ``neurocs.utils``      atomic writes, errors naming their file, seeds, hardware facts, progress bars
* ``neurocs.geometry``   camera / box / NOCS conventions (the package itself), ``iou`` (3D IoU), ``pnp`` (4-DoF PnP);
  ``neurocs.configs``    the typed config sections
* ``neurocs.data``       KITTI / KINS files, the dataset and its crops, the label HDF5, splits, exact NOCS;
  ``neurocs.viz``        pictures (NOCS maps, boxes, grids); ``neurocs.charts`` every chart (matplotlib: PNG + SVG)
* ``neurocs.evaluation`` the KITTI AP evaluator
* ``neurocs.synth``      the synthetic world; ``neurocs.train`` training-run bookkeeping, collectives, TensorBoard
* ``neurocs.run``        configuration, the stage contract, the artifact cache, the pipeline, the CLI, the
  distributed worker, ablations, the launcher
* ``neurocs.reports``    the run report and its sections, the results document written from runs
"""

__version__ = "0.1.0"
