# HPC via dask-jobqueue: each SLURM job is one Dask worker with one GPU.
# Needs: pip install dask-jobqueue; the cluster's nodes must see the repository and the storage
# root (a shared file system or an fsspec URL in catalog.yaml) and run the same environment.
kind: slurm
options:
  queue: gpu
  account: my-reef-project
  cores: 8
  processes: 1
  memory: 64GB
  walltime: "04:00:00"
  job_extra_directives: ["--gres=gpu:1"]
  worker_extra_args: ["--resources", "GPU=1"]
  python: .venv/bin/python
  scheduler_options: {port: 8786}
scale: 4
