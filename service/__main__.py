"""`python -m service [--host H] [--port P]`: the same as `planner serve`."""

from __future__ import annotations

import argparse

from service.main import serve

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m service", description="Run the planning service.")
    parser.add_argument("--host", default=None, help="default: PLANNER_HOST or 127.0.0.1")
    parser.add_argument("--port", type=int, default=None, help="default: PLANNER_PORT or 8000")
    args = parser.parse_args()
    serve(args.host, args.port)
