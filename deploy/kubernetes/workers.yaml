# Workers: scale with `kubectl -n mergesweep scale deployment/workers
# --replicas=N`. Each pod runs one job per requested CPU. On eviction or
# scale-down, SIGTERM makes running jobs checkpoint, upload and release
# within the grace period; others resume them. --wait keeps idle workers
# polling for the next sweep instead of exiting (a Deployment would restart
# them anyway).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: workers
  namespace: mergesweep
spec:
  replicas: 10
  selector:
    matchLabels:
      app: mergesweep-worker
  template:
    metadata:
      labels:
        app: mergesweep-worker
    spec:
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: registry.example.com/mergesweep:0.1.0
          command: [worker]
          args:
            - join
            # TLS: the token is sent with every call (tls.yaml).
            - --coordinator=https://coordinator.mergesweep.svc.cluster.local:50051
            - --tls-ca=/tls/ca.crt
            - --token-file=/secrets/token
            - --jobs=2
            - --wait
            - --work-dir=/work
          env:
            - { name: RAYON_NUM_THREADS, value: "1" }
          resources:
            requests: { cpu: "2", memory: 4Gi }
            limits: { cpu: "2", memory: 6Gi }
          volumeMounts:
            - { name: work, mountPath: /work }
            - { name: token, mountPath: /secrets, readOnly: true }
            - { name: tls, mountPath: /tls, readOnly: true }
      volumes:
        - name: work
          emptyDir: { sizeLimit: 10Gi }   # scratch: checkpoints live in the coordinator
        - name: token
          secret:
            secretName: mergesweep-token
        - name: tls
          secret:
            secretName: mergesweep-tls
            items:
              - { key: ca.crt, path: ca.crt }   # the CA only: never the key
