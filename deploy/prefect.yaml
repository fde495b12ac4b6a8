# Prefect deployments for PLAS. Deploy from the repository root (the flows' entrypoints and the
# default catalog path are relative to it; the process worker runs flows in that folder):
#
#   prefect work-pool create plas-process --type process
#   prefect deploy --prefect-file deploy/prefect.yaml --all
#
# See deploy/README.md for starting the server and a worker, and for pointing the flows at a
# real Dask cluster (the catalog's compute.scheduler_address or PLAS_DASK_SCHEDULER).
name: plas
prefect-version: 3.9.0

# No build or push: a process worker runs the code in the checkout it was deployed from.
build: null
push: null

definitions:
  work_pool: &process_pool
    name: plas-process
    work_queue_name: default
    job_variables: {}

deployments:
  - name: nightly
    description: >-
      Nightly reprocessing of the whole archive: ingest new images, propagate masks for what
      changed (everything else is a cache hit), consolidate the store, retrain and evaluate.
    entrypoint: flows/reprocess.py:reprocess_archive
    parameters:
      params:
        catalog: catalog.yaml
        train: true
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    work_pool: *process_pool
    tags: [plas, nightly]

  - name: bulk-dataset
    description: >-
      On-demand dataset creation: ingest and propagate the named surveys (all by default) into
      the Zarr mask store, without training. Run with
      `prefect deployment run reprocess-archive/bulk-dataset --params '{"params": {...}}'`.
    entrypoint: flows/reprocess.py:reprocess_archive
    parameters:
      params:
        catalog: catalog.yaml
        train: false
    work_pool: *process_pool
    tags: [plas, dataset]

  - name: train-evaluate
    description: >-
      Train DeepLabv3+ on the propagated masks of the catalog's training surveys and evaluate it
      (cached by dataset, parameters and code version; resumes from the last checkpoint).
    entrypoint: flows/train.py:train_and_evaluate
    parameters:
      params:
        catalog: catalog.yaml
    work_pool: *process_pool
    tags: [plas, training]

  - name: points
    description: >-
      Train Stage One's SSN encoder on the point labels alone of the catalog's training surveys
      (points held out of the assignment are reconstructed from the others); set
      config.labels to dense for surveys with dense masks. Cached by data, parameters and code
      version; resumes from its checkpoint. Point propagation.engine.weights at the weights.
    entrypoint: flows/encoder.py:train_encoder
    parameters:
      params:
        catalog: catalog.yaml
        config: {labels: points}
    work_pool: *process_pool
    tags: [plas, training, encoder]
