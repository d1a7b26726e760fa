# The learner: BCQ-Lagrangian on a job's dataset, read from the shared datasets volume.
# A StatefulSet so that it scales (`kubectl -n rci scale statefulset/learner --replicas=4`)
# with a ReadWriteOnce checkpoint volume per replica: a restarted replica resumes its runs.
# `learner` balances the coordinator's calls over the replicas; `learner-pods` (headless)
# names each one, learner-<i>.learner-pods.rci.svc:50054, for `rci sweep|protocol --cluster`.
# The learner uses CUDA where libtorch_cuda is present, but deploy/build-image.sh copies only
# the CPU libraries: a GPU learner needs an image with them and `nvidia.com/gpu: 1` in its
# limits.
apiVersion: v1
kind: Service
metadata:
  name: learner
spec:
  selector:
    app.kubernetes.io/name: rci-learner
  ports:
    - name: grpc
      port: 50054
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: v1
kind: Service
metadata:
  name: learner-pods
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: rci-learner
  ports:
    - name: grpc
      port: 50054
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  replicas: 1
  serviceName: learner-pods
  # replicas are interchangeable: start and stop them all at once
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: rci-learner
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: rci-learner
    spec:
      # SIGTERM makes a training save its checkpoint before the pod goes
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: rci
          command: ["/usr/local/bin/rci-learner"]
          env:
            - {name: RCI_LOG, value: info}
            - {name: RCI_METRICS_LISTEN, value: "0.0.0.0:9464"}
            # libtorch threads = the CPU request (its default is one per node core, far above
            # the pod's quota), sleeping rather than spinning at barriers
            - {name: OMP_NUM_THREADS, value: "2"}
            - {name: OMP_WAIT_POLICY, value: PASSIVE}
            # oneDNN keeps one primitive per LSTM/GEMM shape (1024 by default): RSS grew ~1 MiB
            # per RCI job of new lengths (chaos soak); 16 holds a fit's shapes at the same speed
            - {name: ONEDNN_PRIMITIVE_CACHE_CAPACITY, value: "16"}
            - {name: MALLOC_ARENA_MAX, value: "2"}
            - {name: RCI_LISTEN, value: "0.0.0.0:50054"}
            - {name: RCI_DATA_DIR, value: /learner}
            # datasets the learner may read: the coordinator's job outputs
            - {name: RCI_DATASET_ROOT, value: /data/jobs}
          ports:
            - {name: grpc, containerPort: 50054}
            - {name: metrics, containerPort: 9464}
          readinessProbe:
            grpc: {port: 50054}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50054}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {cpu: "8", memory: 32Gi}
          volumeMounts:
            - {name: learner, mountPath: /learner}
            - {name: datasets, mountPath: /data/jobs, readOnly: true}
      volumes:
        - name: datasets
          persistentVolumeClaim:
            claimName: rci-datasets
            readOnly: true
  # each replica's run records and checkpoints (runs/<id>/) and the datasets clients sent it
  volumeClaimTemplates:
    - metadata:
        name: learner
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 10Gi
