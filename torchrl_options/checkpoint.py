"""Atomic, ``weights_only``-loadable checkpoints.

A checkpoint is written to a temporary file in the target's directory, flushed and
``fsync``-ed, then renamed over the target with :func:`os.replace` (atomic on POSIX), and the
directory entry is ``fsync``-ed too. A process killed at any point leaves either the previous
checkpoint or the new one, never a torn file. Everything stored must load with
``torch.load(weights_only=True)``: tensors, numbers, strings, and nested dicts / lists / tuples
of them; :func:`to_weights_only` converts TensorDicts and numpy values into that form.
"""

from __future__ import annotations

import logging
import os
import random
import tempfile
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "to_weights_only",
    "get_rng_states",
    "set_rng_states",
]

logger = logging.getLogger(__name__)


def to_weights_only(obj: Any) -> Any:
    """Recursively convert ``obj`` into types that ``torch.load(weights_only=True)`` accepts.

    TensorDicts become nested dicts of tensors, numpy arrays become tensors, numpy scalars
    Python numbers. Unknown objects raise ``TypeError`` naming their type (at save time, rather
    than a checkpoint that cannot be loaded later).
    """
    if isinstance(obj, TensorDictBase):
        return {str(k): to_weights_only(v) for k, v in obj.items()}
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu() if not obj.is_sparse else obj.detach().cpu().to_dense()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        items = (
            (k if isinstance(k, (str, int)) else str(k), to_weights_only(v)) for k, v in obj.items()
        )
        if not isinstance(obj, OrderedDict):
            return dict(items)
        out = OrderedDict(items)
        # nn.Module and TensorDict state_dicts keep shapes/versions in ``_metadata``; torch.save
        # keeps it, and a TensorDict (e.g. a replay buffer's storage) needs it to load back.
        if hasattr(obj, "_metadata"):
            out._metadata = to_weights_only(obj._metadata)
        return out
    if isinstance(
        obj, torch.Size
    ):  # before tuple: a TensorDict state_dict's batch size must stay a Size
        return obj
    if isinstance(obj, tuple):
        return tuple(to_weights_only(v) for v in obj)
    if isinstance(obj, list):
        return [to_weights_only(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str, torch.dtype, torch.device)):
        return obj
    raise TypeError(
        f"cannot store an object of type {type(obj).__name__} in a weights_only checkpoint"
    )


def save_checkpoint(path: str | os.PathLike[str], state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temp file, fsync, rename, fsync the directory).

    Args:
        path: destination file; its directory is created if missing.
        state: a mapping convertible by :func:`to_weights_only`.

    Returns:
        The destination path.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> target = Path(tempfile.mkdtemp()) / "ckpt.pt"
        >>> _ = save_checkpoint(target, {"step": 3, "weights": torch.ones(2)})
        >>> load_checkpoint(target)["step"]
        3
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = to_weights_only(dict(state))
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    logger.debug("checkpoint written to %s", path)
    return path


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``."""
    return torch.load(Path(path), map_location=map_location, weights_only=True)


def get_rng_states() -> dict[str, Any]:
    """The states of Python's, numpy's and torch's global generators, weights_only-safe."""
    np_state = np.random.get_state()
    return {
        "python": _tuple_to_lists(random.getstate()),
        "numpy": {
            "name": np_state[0],
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }


def set_rng_states(states: Mapping[str, Any]) -> None:
    """Restore the generators saved by :func:`get_rng_states`."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = states["numpy"]
    np.random.set_state(
        (
            np_state["name"],
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    torch.set_rng_state(states["torch"])


def _tuple_to_lists(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]
