"""What one running service holds: its settings and metrics, and the runtime parts `app_context` starts."""

from __future__ import annotations

from dataclasses import dataclass

from service.core.config import Settings
from service.guess_adapter import LoadedModels
from service.jobs import JobManager, RefineJob
from service.metrics import ServiceMetrics
from service.pool import RefinePool
from service.store import JobStore


@dataclass
class ServiceState:
    settings: Settings
    metrics: ServiceMetrics
    refine_job: RefineJob  # what a worker runs for a plan (tests inject a slow one)
    store: JobStore | None = None
    pool: RefinePool | None = None
    jobs: JobManager | None = None
    models: LoadedModels | None = None
    models_error: str | None = None
    running: bool = False
