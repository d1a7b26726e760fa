# The coordinator: the job API for clients, the work queue for actors. One replica: the job
# store is one SQLite file. A StatefulSet so its volume follows it across restarts.
apiVersion: v1
kind: Service
metadata:
  name: coordinator
spec:
  selector:
    app.kubernetes.io/name: rci-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: coordinator
spec:
  serviceName: coordinator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rci-coordinator
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: rci-coordinator
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: coordinator
          image: rci
          command: ["/usr/local/bin/rci-coordinator"]
          env:
            - {name: RCI_LOG, value: info}
            - {name: RCI_METRICS_LISTEN, value: "0.0.0.0:9464"}
            - {name: RCI_LISTEN, value: "0.0.0.0:50051"}
            - {name: RCI_DATA_DIR, value: /data}
            - {name: RCI_REDISTRIBUTOR, value: "http://redistributor:50053"}
            - {name: RCI_LEARNER, value: "http://learner:50054"}
            # A lost actor's shard is re-issued after this long without a heartbeat.
            - {name: RCI_LEASE_TTL_S, value: "10"}
            - {name: RCI_HEARTBEAT_S, value: "2"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          # gRPC health (grpc.health.v1), served by every RCI service
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: state, mountPath: /data}
            # job outputs, shared with the learner
            - {name: datasets, mountPath: /data/jobs}
      volumes:
        - name: datasets
          persistentVolumeClaim:
            claimName: rci-datasets
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 1Gi
