"""The life of a plan job (`planner.status.JobStatus`, shared with the client) and the one label of the
service's metrics that is not a job status."""

from __future__ import annotations

from planner.status import TERMINAL, UNFINISHED, JobStatus

__all__ = ["REJECTED", "TERMINAL", "UNFINISHED", "JobStatus"]

REJECTED = "rejected"  # label of planner_jobs_total for plans refused with 429 (never a job's status)
