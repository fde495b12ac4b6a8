# CPU workstation: worker processes with one task slot each (torch uses the remaining cores).
kind: local
options:
  n_workers: 2
  threads_per_worker: 1
  processes: true
  scheduler_port: 8786
  dashboard_address: ":8787"
