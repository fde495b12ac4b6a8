# One worker per GPU (dask-cuda pins each worker to its own device via CUDA_VISIBLE_DEVICES).
# The GPU resource lets the flows annotate engine work with resources={"GPU": 1}.
# Needs: pip install dask-cuda
kind: local-cuda
options:
  scheduler_port: 8786
  dashboard_address: ":8787"
  resources: {GPU: 1}
