"""Result files: what each process of a run hands the launcher when it exits.

One ``.npz`` per process: its arrays, plus a JSON ``meta`` entry with every
other field. Written atomically (a temporary file, then a rename), so a
reader never sees half a result.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

__all__ = ["save_result", "save_result_dict", "load_result"]


def save_result(path: str | Path, result) -> None:
    """Write a service result dataclass as ``.npz`` (arrays) plus a JSON ``meta`` entry."""
    arrays, meta = {}, {}
    names = [f.name for f in dataclasses.fields(result)] if dataclasses.is_dataclass(result) else result.__slots__
    for name in names:
        v = getattr(result, name)
        if isinstance(v, np.ndarray):
            arrays[name] = v
        else:
            meta[name] = v
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)  # atomic: a reader never sees half a result


def save_result_dict(path: str | Path, meta: dict) -> None:
    """Write a plain dict result (no arrays) in the same format."""
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)))
    tmp.replace(path)


def load_result(path: str | Path) -> dict:
    """Read what :func:`save_result` wrote: a dict of arrays plus the meta fields."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files if k != "meta"}
        out.update(json.loads(str(z["meta"])))
    return out
