"""Image slimming, run in the build stage: check the installed service, then delete the bytecode (.pyc) of the
modules it never imports.

Two runs decide what the service imports: in this process, a guess, refinements (a convex and a
collision-avoiding family) and a PNG plot; and a real `planner serve` (with its worker), started, asked
for /readyz, a guess and a plan (with its plot), and stopped, its imports read from PYTHONPROFILEIMPORTTIME.
Every module imported along the way keeps its .pyc, so start-up is unchanged; the rest (mostly unused
parts of scipy, numpy and matplotlib) lose theirs and, if ever imported, are compiled in memory on first
import. Sources stay. Fails (and so fails the build) if any check fails.

    python prune_bytecode.py [--dry-run]
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import subprocess
import sys
import sysconfig
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

MB = 1e6
PORT = 8765
READY_TIMEOUT_S = 120.0
POLL_S = 0.2
PLAN_WAIT_S = 30


def exercise() -> None:
    """Run what the service's processes run, in this process; fail loudly if the slimmed venv cannot."""
    import planner.cli  # noqa: F401  (the `planner` command's module)
    from planner import guess, refine, sample
    from planner.plotting import save_plan_png

    g = guess(sample("di2d-10", 0))
    assert g.source == "mlp", g.message
    assert refine(sample("di2d-10", 0), g.states, g.controls).metrics.feasible
    r = refine(sample("pro-1", 0))
    assert r.metrics.feasible
    png = io.BytesIO()
    save_plan_png(png, sample("pro-1", 0), r.states)
    assert png.getvalue()[:4] == b"\x89PNG"
    assert "torch" not in sys.modules, "the service must not import torch"


def _call(method: str, path: str, body: dict | None = None) -> tuple[int, bytes]:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(f"http://127.0.0.1:{PORT}{path}", data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=PLAN_WAIT_S + 10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
    except OSError:
        return 0, b""


def _requests() -> None:
    """A guess (must be a network's) and a plan with its plot (best effort: only their imports matter here)."""
    from planner import sample

    scenario = sample("di2d-10", 0).model_dump(mode="json")
    status, raw = _call("POST", "/v1/guess", {"scenario": scenario})
    assert status == 200 and json.loads(raw)["guess"]["source"] == "mlp", (status, raw[:300])
    status, raw = _call("POST", "/v1/plans", {"scenario": scenario})
    plan_id = json.loads(raw).get("id") if status == 202 else None
    if plan_id:
        _call("GET", f"/v1/plans/{plan_id}?wait={PLAN_WAIT_S}")
        _call("GET", f"/v1/plans/{plan_id}/plot")


def served_modules() -> set[str]:
    """Names of the modules a real server and its worker import from start to a guess and a plan."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "PYTHONPROFILEIMPORTTIME": "1", "PLANNER_WORKERS": "1",
               "PLANNER_STORE_PATH": f"{tmp}/jobs.sqlite", "MPLCONFIGDIR": f"{tmp}/matplotlib"}
        log = Path(tmp) / "imports.log"
        with log.open("w") as err:
            proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "serve", "--host", "127.0.0.1",
                                     "--port", str(PORT)], stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=tmp)
        try:
            t0 = time.monotonic()
            while _call("GET", "/readyz")[0] != 200:
                assert proc.poll() is None, "the server exited: " + log.read_text()[-2000:]
                assert time.monotonic() - t0 < READY_TIMEOUT_S, "the server did not become ready"
                time.sleep(POLL_S)
            _requests()
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        names = set()
        for line in log.read_text().splitlines():
            if line.startswith("import time:") and line.count("|") == 2:
                name = line.rsplit("|", 1)[1].strip()
                if name and name != "imported package":
                    names.add(name)
    return names


def _cached(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return Path(spec.cached).resolve() if spec is not None and spec.cached else None


def main(argv: list[str] | None = None) -> int:
    dry_run = "--dry-run" in (sys.argv[1:] if argv is None else argv)
    exercise()
    used = {Path(m.__cached__).resolve() for m in list(sys.modules.values()) if getattr(m, "__cached__", None)}
    used |= {p for p in map(_cached, sorted(served_modules())) if p is not None}
    site = Path(sysconfig.get_paths()["purelib"])
    removed = kept = size = 0
    for pyc in site.rglob("__pycache__/*.pyc"):
        if pyc.resolve() in used:
            kept += 1
            continue
        size += pyc.stat().st_size
        removed += 1
        if not dry_run:
            pyc.unlink()
    verb = "would remove" if dry_run else "removed"
    print(f"prune_bytecode: service checks passed; kept {kept} .pyc files, {verb} {removed} ({size / MB:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
