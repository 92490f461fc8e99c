"""Opens a run's downloaded networks as a PyTorch user would, without torch:
safetensors' numpy loader, the nn.Sequential names and [out, in] weights,
and a forward pass written as nn.Linear computes it (y = x W^T + b).

Usage: load_nets.py DIR X_JSON U. Prints one JSON object: each file's
tensor names, shapes and metadata, and actor(x) and critic([x, u]) for the
actor and the critic. The Rust test (tests/clients.rs) checks it against
the worker's own nets.
"""

import json
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file


def forward(tensors, x, tanh):
    h = np.asarray(x, dtype=np.float32)
    for k, layer in enumerate(("0", "2", "4")):
        h = h @ tensors[f"{layer}.weight"].T + tensors[f"{layer}.bias"]
        if k < 2:
            h = np.maximum(h, 0.0)
    return float(np.tanh(h)[0] if tanh else h[0])


def main():
    out_dir, x, u = sys.argv[1], json.loads(sys.argv[2]), float(sys.argv[3])
    report = {"files": {}}
    for net in ("actor", "critic", "actor_target", "critic_target"):
        path = f"{out_dir}/{net}.safetensors"
        tensors = load_file(path)
        with safe_open(path, framework="numpy") as f:
            metadata = f.metadata()
        report["files"][net] = {
            "tensors": {name: list(t.shape) for name, t in sorted(tensors.items())},
            "dtypes": sorted({str(t.dtype) for t in tensors.values()}),
            "metadata": metadata,
        }
        if net == "actor":
            report["actor"] = forward(tensors, x, tanh=True)
        if net == "critic":
            report["critic"] = forward(tensors, x + [u], tanh=False)
    with open(f"{out_dir}/metrics.json") as f:
        report["metrics"] = json.load(f)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
