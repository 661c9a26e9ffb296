"""JSON output of the run folders (metrics.json, report.json, details.json, summaries): one way for every writer.

JSON has no NaN or infinity; ``json.dumps`` writes them as the bare words ``NaN`` / ``Infinity``, which strict
parsers (jq, JavaScript, pandas with ``lines``) reject. A figure that could not be computed is written as ``null``.
"""

from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["dumps_json", "json_safe"]


def json_safe(obj):
    """``obj`` with numpy scalars and arrays as Python values and every non-finite float as None."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps_json(obj, indent: int | None = 2, **kw) -> str:
    """``obj`` as strict JSON text (see :func:`json_safe`; ``kw`` goes to ``json.dumps``, e.g. ``default=str``)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False, **kw)
