# The coordinator: one replica (it owns the sled store) with a persistent
# volume for its data, behind a stable Service name that workers dial over
# TLS (the certificate: tls.yaml), so the bearer token never crosses the
# cluster network in the clear.
apiVersion: v1
kind: Namespace
metadata:
  name: mergesweep
---
apiVersion: v1
kind: Service
metadata:
  name: coordinator
  namespace: mergesweep
spec:
  selector:
    app: mergesweep-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
# The headless Service a StatefulSet needs for its pods' stable names.
apiVersion: v1
kind: Service
metadata:
  name: coordinator-headless
  namespace: mergesweep
spec:
  clusterIP: None
  selector:
    app: mergesweep-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: coordinator
  namespace: mergesweep
spec:
  serviceName: coordinator-headless
  replicas: 1            # exactly one: the store is single-writer
  selector:
    matchLabels:
      app: mergesweep-coordinator
  template:
    metadata:
      labels:
        app: mergesweep-coordinator
    spec:
      terminationGracePeriodSeconds: 30
      # The image runs as uid 10001; fsGroup lets it write the volume.
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: coordinator
          # Built from deploy/Dockerfile and pushed to your registry.
          image: registry.example.com/mergesweep:0.1.0
          command: [coordinator]
          args:
            - serve
            - --listen=0.0.0.0:50051
            - --data=/data/store
            - --token-file=/secrets/token
            - --tls-cert=/tls/tls.crt
            - --tls-key=/tls/tls.key
            # The names browsers and Prometheus reach the dashboard and
            # /metrics by inside the cluster; any other name is refused
            # (DNS rebinding). IP addresses, localhost (kubectl
            # port-forward) and the pod's own hostname always pass.
            - --allowed-host=coordinator
            - --allowed-host=.mergesweep.svc
            - --allowed-host=.mergesweep.svc.cluster.local
          ports:
            - name: grpc
              containerPort: 50051
          # Kubernetes' own gRPC probes speak plaintext only, and this port
          # serves TLS: probe the socket. (The standard gRPC health service
          # is served too, without a token, for probes that speak TLS.)
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests: { cpu: "1", memory: 2Gi }
            limits: { memory: 8Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: token, mountPath: /secrets, readOnly: true }
            - { name: tls, mountPath: /tls, readOnly: true }
      volumes:
        - name: token
          secret:
            secretName: mergesweep-token
        - name: tls
          secret:
            secretName: mergesweep-tls
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        # Checkpoints of running jobs (about 150 MB each with a full replay
        # buffer) plus results; size for the sweep's concurrency.
        resources:
          requests:
            storage: 50Gi
