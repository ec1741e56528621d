"""JSON encoding for responses and the store: orjson when installed (numpy-aware, pre-encoded fragments),
the standard library otherwise."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised by whichever is installed
    import orjson

    _OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
    _Fragment = getattr(orjson, "Fragment", None)
except ImportError:  # pragma: no cover
    orjson = None
    _Fragment = None

JSONDecodeError = orjson.JSONDecodeError if orjson is not None else json.JSONDecodeError


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, _StdFragment):
        return json.loads(obj.text)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


class _StdFragment:
    __slots__ = ("text",)

    def __init__(self, text: str | bytes):
        self.text = text


def dumps(obj: Any) -> bytes:
    """Encode to UTF-8 JSON bytes; numpy arrays become nested lists, NaN and infinities become null."""
    if orjson is not None:
        return orjson.dumps(obj, option=_OPTS, default=_default)
    return json.dumps(_finite(obj), default=_default, separators=(",", ":"), allow_nan=False).encode()


def loads(data: str | bytes) -> Any:
    if orjson is not None:
        return orjson.loads(data)
    return json.loads(data)


def fragment(text: str | bytes) -> Any:
    """Already-encoded JSON to embed as-is in a document passed to `dumps`."""
    if _Fragment is not None:
        return _Fragment(text)
    return _StdFragment(text)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    return obj
