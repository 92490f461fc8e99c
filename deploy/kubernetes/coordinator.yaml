# The coordinator: one replica (it owns the sled store) with a persistent
# volume for its data, behind a stable Service name that workers dial.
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
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: coordinator
  namespace: mergesweep
spec:
  serviceName: coordinator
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
      containers:
        - name: coordinator
          image: mergesweep:0.1.0        # built from deploy/Dockerfile
          command: [coordinator]
          args:
            - serve
            - --listen=0.0.0.0:50051
            - --data=/data/store
            - --token-file=/secrets/token
          ports:
            - name: grpc
              containerPort: 50051
          # The standard gRPC health service needs no token.
          readinessProbe:
            grpc:
              port: 50051
              service: mergesweep.v1.Coordinator
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
              service: mergesweep.v1.Coordinator
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests: { cpu: "1", memory: 2Gi }
            limits: { memory: 8Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: token, mountPath: /secrets, readOnly: true }
      volumes:
        - name: token
          secret:
            secretName: mergesweep-token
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
