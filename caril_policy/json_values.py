"""Plain JSON values from the numpy, torch and Path values our metadata and results hold."""

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np


def _is_tensor(value: Any) -> bool:
    torch = sys.modules.get("torch")  # a tensor exists only once torch is imported: no import here
    return torch is not None and isinstance(value, torch.Tensor)


def to_jsonable(value: Any) -> Any:
    """Numpy / torch / Path values -> plain JSON types (recursively); NaN and infinities -> None, so the
    file stays valid JSON."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray) or _is_tensor(value):
        return to_jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value
