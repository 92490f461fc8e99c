"""Scrapes the coordinator's /metrics with urllib and parses it with the
OpenMetrics parser of the official Python client (prometheus_client), as
a Prometheus server would: a parse error fails.

Usage: prometheus_text.py URL. Prints one JSON object: each metric family's
type, number of samples, and unlabelled `_count`.
"""

import json
import sys
import urllib.request

from prometheus_client.openmetrics.parser import text_string_to_metric_families


def main():
    with urllib.request.urlopen(sys.argv[1] + "/metrics", timeout=30) as resp:
        text = resp.read().decode("utf-8")
        content_type = resp.headers.get("Content-Type", "")
    families = {}
    for f in text_string_to_metric_families(text):
        counts = [s.value for s in f.samples if s.name == f.name + "_count" and not s.labels]
        families[f.name] = {"type": f.type, "samples": len(f.samples), "count": counts[0] if counts else None}
    print(json.dumps({"content_type": content_type, "families": families}))


if __name__ == "__main__":
    main()
