# The coordinator's TLS certificate, as the Secret `mergesweep-tls` with
# keys tls.crt, tls.key and ca.crt (the CA that signed it, which workers
# trust with --tls-ca). Workers send the bearer token on every call, so the
# manifests serve TLS rather than plaintext gRPC.
#
# With cert-manager, this Certificate (signed by an Issuer you name, e.g. a
# private CA Issuer) makes and renews that Secret; restart the coordinator
# after a renewal (it reads the certificate at start):
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: coordinator
  namespace: mergesweep
spec:
  secretName: mergesweep-tls
  dnsNames:
    - coordinator.mergesweep.svc.cluster.local
    - coordinator.mergesweep.svc
  issuerRef:
    name: mergesweep-ca          # your Issuer
    kind: Issuer
# Without cert-manager, make a private CA and a leaf signed by it (rustls
# refuses a self-signed certificate used as its own CA), then the Secret:
#   openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj /CN=mergesweep-ca -keyout ca.key -out ca.crt
#   openssl req -newkey rsa:2048 -nodes -subj /CN=coordinator -keyout tls.key -out tls.csr
#   printf 'subjectAltName=DNS:coordinator.mergesweep.svc.cluster.local,DNS:coordinator.mergesweep.svc\n' > ext
#   openssl x509 -req -days 365 -in tls.csr -CA ca.crt -CAkey ca.key -CAcreateserial -out tls.crt -extfile ext
#   kubectl -n mergesweep create secret generic mergesweep-tls \
#     --from-file=tls.crt --from-file=tls.key --from-file=ca.crt
# and skip this Certificate (`kubectl apply` the other files only).
