"""The routers by resource: plans, synchronous calls and discovery under /v1 (API key when set), and
operations (no key)."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.routes import discovery, ops, plans, sync, ui

ROUTERS: tuple[APIRouter, ...] = (plans.router, sync.router, discovery.router, ops.router, ui.router)
