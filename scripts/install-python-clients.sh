#!/usr/bin/env bash
# Installs the Python clients that the interoperability tests drive into
# .venv-clients at the workspace root: grpcio with its reflection and
# health clients (tests/python/grpc_clients.py), and safetensors with numpy
# (tests/python/load_nets.py), and kubernetes-validate, whose offline
# schemas check deploy/kubernetes/ (tests/deploy.rs), and moocore, the oracle
# of the front statistics (tests/oracle.rs). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! .venv-clients/bin/python -c 'import grpc, grpc_reflection, grpc_health, safetensors, numpy, prometheus_client, kubernetes_validate, moocore' 2>/dev/null; then
  python3 -m venv .venv-clients
  .venv-clients/bin/pip install --quiet --disable-pip-version-check \
    'grpcio==1.*' 'grpcio-reflection==1.*' 'grpcio-health-checking==1.*' 'safetensors==0.*' 'numpy==2.*' 'prometheus-client==0.*' 'kubernetes-validate==1.*' 'moocore==0.*'
fi
.venv-clients/bin/python -c 'import grpc, safetensors, numpy; print("clients: grpcio", grpc.__version__, "safetensors", safetensors.__version__, "numpy", numpy.__version__)'
