"""Batch work on a Dask cluster: `planner batch` (scenario files to plan files) and the engine under it.

- `engine`: `map_to_files(client, fn, items, out_dir)`, a picklable function over named items, one output
  file each: resumable (existing outputs skipped), atomic writes, failures reported without stopping, a
  progress bar. Any job of that shape uses it (training data generation, for one).
- `cluster`: `connect(address=None, workers=None)`, a client on a local cluster or an existing scheduler,
  single-threaded BLAS in every worker.
- `plans`: the scenarios of a folder refined into the documents `planner solve` writes.

Dask is an optional dependency (the `batch` extra); nothing else in `planner` imports this package.
"""
