# The redistributor: batched LSTM inference over the actors' shards. Bulk data arrives over
# gRPC here (RCI_BULK_PATH=grpc): pods on different nodes share no /dev/shm.
apiVersion: v1
kind: Service
metadata:
  name: redistributor
spec:
  selector:
    app.kubernetes.io/name: rci-redistributor
  ports:
    - name: grpc
      port: 50053
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: redistributor
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rci-redistributor
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: rci-redistributor
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: redistributor
          image: rci
          command: ["/usr/local/bin/rci-redistributor"]
          env:
            - {name: RCI_LOG, value: info}
            - {name: RCI_METRICS_LISTEN, value: "0.0.0.0:9464"}
            # libtorch threads = the CPU request (its default is one per node core, far above
            # the pod's quota), sleeping rather than spinning at barriers
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OMP_WAIT_POLICY, value: PASSIVE}
            # oneDNN keeps one primitive per LSTM/GEMM shape (1024 by default): RSS grew ~1 MiB
            # per RCI job of new lengths (chaos soak); 16 holds a fit's shapes at the same speed
            - {name: ONEDNN_PRIMITIVE_CACHE_CAPACITY, value: "16"}
            - {name: MALLOC_ARENA_MAX, value: "2"}
            - {name: RCI_LISTEN, value: "0.0.0.0:50053"}
            - {name: RCI_SPOOL_DIR, value: /spool}
            - {name: RCI_BULK_PATH, value: grpc}
          ports:
            - {name: grpc, containerPort: 50053}
            - {name: metrics, containerPort: 9464}
          readinessProbe:
            grpc: {port: 50053}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50053}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "4", memory: 8Gi}
          volumeMounts:
            - {name: spool, mountPath: /spool}
      volumes:
        # uploads in flight; a restarted redistributor gets the shards again from the actors
        - name: spool
          emptyDir:
            sizeLimit: 10Gi
