"""A UAV's own pheromone map in a companion's status line, for the launcher's live view.

The companion (runtime.py, with `--live-map`) puts the map its core flies on into each
status line; the launcher (live_view.py) turns it back into a grid for `/uavK/pheromone`.
Compact on purpose, since it goes once per wall second per UAV through a pipe: each cell
quantised to one byte (round(255 P), P in [0, 1]: a step of 1/255, enough to see a map by,
with 0 and 1 exact), zlib-compressed, base64. The logged `/uavK/pheromone` grids stay float32:
this is a view, not a record.
"""

from __future__ import annotations

import base64
import binascii
import zlib
from typing import Any

import numpy as np

ENCODING = "u8-zlib-b64"
LEVELS = 255


def encode_map(values_rows_cols: np.ndarray) -> dict[str, Any]:
    """The map (rows south to north, values in [0, 1]) as a JSON-able object."""
    values = np.asarray(values_rows_cols)
    if values.ndim != 2:
        raise ValueError(f"a pheromone map is 2-D (rows, cols), got shape {values.shape}")
    q = np.rint(np.clip(values, 0.0, 1.0) * LEVELS).astype(np.uint8)
    # Level 1: most of the gain for a fraction of the CPU of the default level.
    packed = zlib.compress(q.tobytes(), 1)
    return {"shape": list(q.shape), "encoding": ENCODING,
            "data": base64.b64encode(packed).decode("ascii")}


def decode_map(obj: Any) -> np.ndarray:
    """`encode_map`'s object back as float32 values in [0, 1]; ValueError names what is
    wrong with a bad one."""
    if not isinstance(obj, dict) or obj.get("encoding") != ENCODING:
        raise ValueError(f"not a status-line map ({ENCODING} expected): {str(obj)[:80]}")
    try:
        rows, cols = (int(n) for n in obj["shape"])
        raw = zlib.decompress(base64.b64decode(obj["data"], validate=True))
    except (KeyError, TypeError, ValueError, binascii.Error, zlib.error) as exc:
        raise ValueError(f"status-line map cannot be decoded: {exc}") from None
    if rows <= 0 or cols <= 0 or len(raw) != rows * cols:
        raise ValueError(f"status-line map: {len(raw)} cells for shape {rows} x {cols}")
    return np.frombuffer(raw, np.uint8).reshape(rows, cols).astype(np.float32) / LEVELS
