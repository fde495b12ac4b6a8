# Kubernetes via the dask-kubernetes operator: `kubectl apply -f deploy/clusters/kubernetes.yaml`
# (install the operator first: helm install dask-operator dask/dask-kubernetes-operator).
# The image must contain this repository installed (`pip install .`); storage.root in the
# catalog must be an object-store URL (s3://, gs://, az://) that every pod can reach.
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: plas
spec:
  worker:
    replicas: 4
    spec:
      containers:
        - name: worker
          image: registry.example.org/plas:latest
          args: [dask, worker, --name, $(DASK_WORKER_NAME), --nthreads, "1",
                 --resources, GPU=1, --dashboard-address, "8788"]
          resources:
            limits: {nvidia.com/gpu: 1}
          ports:
            - {name: http-dashboard, containerPort: 8788, protocol: TCP}
  scheduler:
    spec:
      containers:
        - name: scheduler
          image: registry.example.org/plas:latest
          args: [dask, scheduler]
          ports:
            - {name: tcp-comm, containerPort: 8786, protocol: TCP}
            - {name: http-dashboard, containerPort: 8787, protocol: TCP}
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: plas
        dask.org/component: scheduler
      ports:
        - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
        - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
