# The rollout actor fleet: the replica count is the fleet size
# (`kubectl -n rci scale deployment/actor --replicas=8`). Actors pull shards from the
# coordinator and push them to the redistributor over gRPC; each registers under its pod's
# name, so a replaced pod is a new actor and its predecessor's lease simply expires.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: rci-actor
  template:
    metadata:
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
      labels:
        app.kubernetes.io/name: rci-actor
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: actor
          image: rci
          command: ["/usr/local/bin/rci-actor"]
          env:
            - {name: RCI_LOG, value: info}
            - {name: RCI_METRICS_LISTEN, value: "0.0.0.0:9464"}
            - {name: RCI_LISTEN, value: "0.0.0.0:50052"}
            - {name: RCI_COORDINATOR, value: "http://coordinator:50051"}
            - {name: RCI_REDISTRIBUTOR, value: "http://redistributor:50053"}
            - name: RCI_NAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
            # rollout threads: match the CPU limit
            - {name: RCI_THREADS, value: "2"}
            - {name: RCI_BULK_PATH, value: grpc}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9464}
          readinessProbe:
            grpc: {port: 50052}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50052}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {cpu: "2", memory: 2Gi}
