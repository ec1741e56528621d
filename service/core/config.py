"""Service settings, read from environment variables with the prefix ``PLANNER_`` (pydantic-settings).

Each default's reason is in its field's description.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from planner import Limits, Scenario
from planner.guesses import DEFAULT_MODEL_DIR

_DEFAULT_LIMITS = Limits()
APP_NAME = "swarm-planner"  # the service's folder in the user's data directory
STORE_FILE = "jobs.sqlite"


def default_data_dir() -> Path:
    """The XDG base-directory convention's user data folder for the service: $XDG_DATA_HOME/swarm-planner,
    else ~/.local/share/swarm-planner; absolute, so it never depends on the directory the service starts in."""
    base = os.environ.get("XDG_DATA_HOME")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "share"
    return root / APP_NAME


def admitted(scenario: dict) -> Scenario:
    """A scenario the service has already admitted (checked against its own limits when it was posted, which
    may exceed the library's defaults): validated again without size limits. Every reading of a stored scenario
    (the worker, plot.png, the jobs) goes through here, never through the library's default limits."""
    return Scenario.model_validate(scenario, context={"limits": Limits.unlimited()})


class Settings(BaseSettings):
    """Every field is read from ``PLANNER_<NAME>`` (e.g. ``PLANNER_WORKERS=2``)."""

    model_config = SettingsConfigDict(env_prefix="PLANNER_", extra="ignore")

    host: str = Field("127.0.0.1", description="address uvicorn binds to; loopback unless deployed behind a proxy")
    port: int = Field(8000, ge=0, le=65535, description="uvicorn's conventional port")
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1, le=256,
                         description="refinement worker processes; one per core, since each solve is single-threaded")
    blas_threads: int = Field(1, ge=0, description="BLAS threads of the service process, which runs the guesses "
                              "(small matrix products: one thread is fastest); 0 leaves the library default")
    worker_nice: int = Field(10, ge=0, le=19, description="CPU niceness of the workers, so refinements never slow "
                             "the instant answers of the event loop (0: same as the API)")
    queue_size: int = Field(64, ge=1, description="most plans in flight (queued + running); more answer 429, "
                            "so a burst is refused at once instead of waiting minutes")
    data_dir: Path = Field(default_factory=default_data_dir, description="folder of the service's own files, created "
                           "on start: the user's data folder by default, so every run finds the plans of the last")
    store_path: str = Field("", description="SQLite file holding plan jobs and results (empty: jobs.sqlite in "
                            "data_dir; a volume in the container); a relative path is taken from where the service "
                            "starts, and resolved then")
    result_ttl_s: float = Field(3600.0, gt=0, description="finished plans are deleted this long after they end: "
                                "long enough for a client to fetch them, short enough to bound the store")
    max_agents: int = Field(_DEFAULT_LIMITS.max_agents, ge=1, description="most agents of a scenario, 422 beyond: "
                            "the library's default, the largest swarm the refiner is built for")
    max_horizon: int = Field(_DEFAULT_LIMITS.max_horizon, ge=1, description="most steps T of a scenario, 422 beyond: "
                             "the library's default")
    max_obstacles: int = Field(_DEFAULT_LIMITS.max_obstacles, ge=0, description="most obstacles of a scenario, "
                               "422 beyond: the library's default")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="larger request bodies answer 413: a bound on "
                                "the memory and parsing time one request can take")
    model_dir: str = Field(str(DEFAULT_MODEL_DIR), description="folder with the trained guess models; the models "
                           "shipped inside the package, wherever the service is started from")
    api_key: SecretStr | None = Field(None, description="when set, every /v1 call needs it (X-API-Key or Bearer); "
                                      "unset on a loopback development server")
    job_timeout_s: float = Field(120.0, gt=0, description="default and largest per-plan refinement timeout: a "
                                 "bound on any one plan's worker time")
    max_wait_s: float = Field(30.0, ge=0, description="cap on GET /v1/plans/{id}?wait=, below common proxy "
                              "idle timeouts")
    log_level: str = Field("info", description="uvicorn's default: startup, worker restarts and errors")
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Host header values answered, comma-separated ('*': any); empty: "
        "127.0.0.1, localhost and the bind host, so a web page cannot reach a loopback service by DNS rebinding")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="browser origins allowed to call the API cross-site, comma-separated; "
        "empty: none (no CORS headers), since a mission tool in a browser is the exception")
    plot_renders: int = Field(2, ge=1, description="plot.png renders running or waiting at once; more answer 429: "
                              "matplotlib draws one figure at a time and each takes seconds of CPU")

    @field_validator("api_key")
    @classmethod
    def _empty_key_is_none(cls, v: SecretStr | None) -> SecretStr | None:
        return v if v is not None and v.get_secret_value() else None

    @field_validator("allowed_hosts", "cors_origins", mode="before")
    @classmethod
    def _comma_separated(cls, v: object) -> object:
        return [item.strip() for item in v.split(",") if item.strip()] if isinstance(v, str) else v

    @property
    def trusted_hosts(self) -> list[str]:
        """The Host header values answered: `allowed_hosts`, or the loopback names and the bind host."""
        return self.allowed_hosts or list(dict.fromkeys(["127.0.0.1", "localhost", self.host]))

    @property
    def limits(self) -> Limits:
        """The scenario size limits of every request (`validation_context`); the one `Limits` of the service."""
        return Limits(max_agents=self.max_agents, max_horizon=self.max_horizon, max_obstacles=self.max_obstacles)

    @model_validator(mode="after")
    def _absolute_store(self) -> Settings:
        """The store file as an absolute path, so it names one file wherever the service later runs."""
        if self.store_path != ":memory:":
            self.store_path = str(Path(self.store_path or self.data_dir / STORE_FILE).expanduser().resolve())
        return self

    @property
    def validation_context(self) -> dict:
        """The pydantic validation context of request bodies: the scenario limits and the job timeout."""
        return {"limits": self.limits, "job_timeout_s": self.job_timeout_s}
