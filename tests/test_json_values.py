"""Values written to meta/caril.json, summary.json and results.json are plain, valid JSON."""

import json
import math
from pathlib import Path

import numpy as np
import torch

from caril_policy.json_values import to_jsonable


def test_numpy_torch_paths_and_non_finite_floats_become_plain_json():
    value = {
        1: np.float32(0.5),
        "ints": np.arange(3),
        "flag": np.bool_(True),
        "tensor": torch.tensor([1.5, float("nan")]),
        "path": Path("/tmp/x"),
        "missing": math.nan,
        "tuple": (np.int64(2), float("inf")),
    }
    plain = to_jsonable(value)
    assert plain == {
        "1": 0.5,
        "ints": [0, 1, 2],
        "flag": True,
        "tensor": [1.5, None],
        "path": "/tmp/x",
        "missing": None,
        "tuple": [2, None],
    }
    json.dumps(plain, allow_nan=False)  # strict JSON: raises on NaN
