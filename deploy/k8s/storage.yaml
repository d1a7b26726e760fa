# Job outputs (jobs/<id>/dataset.parquet) are written by the coordinator and read by the
# learner, on different pods and possibly different nodes: a ReadWriteMany volume (NFS,
# CephFS, EFS, Filestore...). The coordinator's SQLite job store stays on its own
# ReadWriteOnce volume (its StatefulSet's claim), never on network storage.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: rci-datasets
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
