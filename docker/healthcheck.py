"""Container health check: d2t2 imports, and the MLflow server of $MLFLOW_TRACKING_URI is up.

Exit 0 when healthy, 1 otherwise (Docker's HEALTHCHECK contract). Deliberately light: no torch,
no mlflow import, so it costs well under a second every interval.
"""

import os
import sys
import urllib.request


def main() -> int:
    import d2t2  # noqa: F401  (the package and its gymnasium envs import)

    uri = os.environ.get("MLFLOW_TRACKING_URI", "")
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as response:
                if response.status != 200:
                    print(f"MLflow {uri} answered {response.status}", file=sys.stderr)
                    return 1
        except OSError as err:
            print(f"MLflow {uri} unreachable: {err}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
