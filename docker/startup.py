#!/usr/bin/env python3
"""Image size and start-up time to /readyz of one or more service images (podman), written to a results file.

    python docker/startup.py IMAGE [IMAGE ...] [--runs 5] [--port 8013] [--out bench/results/container.json]
                             [--describe IMAGE=TEXT ...]

Each run starts a fresh container (`podman run -d`), polls GET /readyz every 0.1 s until it answers 200, and
removes the container. Runs interleave the images (A B A B ...), so a drift in the machine's load touches
all of them alike. Reports every run and the median per image. Uses CONTAINERS_CONF=docker/containers.conf
unless it is set (see docker/README-container.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
POLL_S = 0.1
MB = 1e6


def _podman(*args: str) -> str:
    return subprocess.run(["podman", *args], check=True, capture_output=True, text=True).stdout.strip()


def _ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError):
        return False


def time_to_ready(image: str, port: int, timeout_s: float) -> float:
    """Seconds from `podman run` to the first 200 from /readyz."""
    name = f"startup-{os.getpid()}-{port}"
    t0 = time.perf_counter()
    _podman("run", "-d", "--name", name, "--no-healthcheck", "-p", f"127.0.0.1:{port}:8000", image)
    try:
        while time.perf_counter() - t0 < timeout_s:
            if _ready(f"http://127.0.0.1:{port}/readyz"):
                return time.perf_counter() - t0
            time.sleep(POLL_S)
        raise SystemExit(f"startup: {image} not ready within {timeout_s} s")
    finally:
        subprocess.run(["podman", "rm", "-f", "-v", name], capture_output=True)


def _machine() -> str:
    sys.path.insert(0, str(ROOT))
    from planner.sysinfo import cpu_model

    return f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="startup", description=__doc__.splitlines()[0])
    ap.add_argument("images", nargs="+")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--port", type=int, default=8013)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "container.json"))
    ap.add_argument("--describe", action="append", default=[], metavar="IMAGE=TEXT", help="what an image is")
    args = ap.parse_args(argv)
    os.environ.setdefault("CONTAINERS_CONF", str(HERE / "containers.conf"))
    load = os.getloadavg()[0]
    runs: dict[str, list[float]] = {image: [] for image in args.images}
    for _ in range(args.runs):
        for image in args.images:
            runs[image].append(round(time_to_ready(image, args.port, args.timeout), 2))
    about = dict(d.split("=", 1) for d in args.describe)
    images = {}
    for image, secs in runs.items():
        size = int(_podman("image", "inspect", "--format", "{{.Size}}", image))
        images[image] = {"description": about.get(image, ""), "size_bytes": size, "size_mb": round(size / MB, 1),
                         "readyz_s": secs, "readyz_median_s": statistics.median(secs)}
        print(f"{image}: {size / MB:.1f} MB, /readyz after {statistics.median(secs):.2f} s (median of {len(secs)})")
    result = {"machine": _machine(), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "load_average_at_start": round(load, 2), "runs": args.runs,
              "measure": "podman run -d to the first 200 from GET /readyz, polled every 0.1 s", "images": images}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
