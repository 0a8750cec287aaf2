"""Container HEALTHCHECK: exit 0 when GET /health/ready answers 200 on the service's own port (stdlib only)."""

import os
import sys
import urllib.request

port = os.environ.get("MMP_PORT", "8000")
try:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/health/ready", timeout=2.0) as resp:  # noqa: S310
        sys.exit(0 if resp.status == 200 else 1)
except Exception as exc:  # 503 while warming up or draining, refused while starting
    print(f"not ready: {exc}", file=sys.stderr)
    sys.exit(1)
