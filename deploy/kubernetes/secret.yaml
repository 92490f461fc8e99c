# The bearer token shared by the coordinator and its workers. Create it from
# a random value rather than committing one:
#   kubectl -n mergesweep create secret generic mergesweep-token \
#     --from-literal=token="$(openssl rand -hex 32)"
# This manifest is the equivalent, for reference; replace the value.
apiVersion: v1
kind: Secret
metadata:
  name: mergesweep-token
  namespace: mergesweep
type: Opaque
stringData:
  token: replace-with-a-random-secret
