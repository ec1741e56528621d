"""`python -m tests.service.slow_server [--host H] [--port P]`: `python -m service` with the slow test job."""

from __future__ import annotations

import argparse

from service.main import serve
from tests.service.slow import refine_or_sleep

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m tests.service.slow_server")
    parser.add_argument("--host", default=None)
    parser.add_argument("--port", type=int, default=None)
    args = parser.parse_args()
    serve(args.host, args.port, refine_job=refine_or_sleep)
