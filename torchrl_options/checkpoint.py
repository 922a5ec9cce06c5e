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
    "CheckpointError",
    "previous_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "to_weights_only",
    "get_rng_states",
    "set_rng_states",
    "numpy_rng_state_to_dict",
    "numpy_rng_state_from_dict",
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


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be trusted: truncated, corrupted or not a checkpoint."""


def previous_checkpoint(path: str | os.PathLike[str]) -> Path:
    """Where :func:`save_checkpoint` keeps the checkpoint it replaced: ``<name>.prev``."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


def _keep_previous(path: Path) -> None:
    # A hard link, swapped in atomically: `path` itself is never missing, and `.prev` is
    # always either the old previous checkpoint or the one being replaced.
    prev = previous_checkpoint(path)
    link = path.with_name(f".{path.name}.prev.tmp")
    if link.exists():
        link.unlink()
    try:
        os.link(path, link)
    except OSError:  # no hard links on this file system: a copy
        import shutil

        shutil.copyfile(path, link)
    os.replace(link, prev)


def save_checkpoint(
    path: str | os.PathLike[str], state: Mapping[str, Any], *, keep_previous: bool = True
) -> Path:
    """Write ``state`` to ``path`` atomically (temp file, fsync, rename, fsync the directory).

    Args:
        path: destination file; its directory is created if missing.
        state: a mapping convertible by :func:`to_weights_only`.

    Keyword Args:
        keep_previous (bool): keep the checkpoint being replaced as ``<name>.prev``
            (:func:`previous_checkpoint`), the fallback when the newest one is damaged.
            Defaults to ``True``.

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
        if keep_previous and path.exists():
            _keep_previous(path)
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
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    The file is verified first: ``torch.save`` writes a zip archive whose members carry CRC-32
    checksums, which ``torch.load`` does not check (flipped bytes in tensor data load
    silently). Every member's checksum is verified, and any damaged, truncated, empty or
    foreign file raises one :class:`CheckpointError` naming the file and, when it is intact,
    the previous checkpoint (:func:`previous_checkpoint`) to fall back to.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is not an intact checkpoint.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    problem = _verify(path)
    if problem is None:
        try:
            return torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # noqa: BLE001 - any failure means the file is unusable
            problem = f"torch.load failed ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
    prev = previous_checkpoint(path)
    hint = (
        f"; the previous checkpoint {prev} is intact: move it over {path.name} to resume from it"
        if prev.exists() and _verify(prev) is None
        else ""
    )
    raise CheckpointError(f"checkpoint {path} is damaged: {problem}{hint}")


def _verify(path: Path) -> str | None:
    """``None`` for an intact checkpoint archive, else what is wrong with it."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()  # reads every member and checks its CRC-32
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError) as err:
        return f"not a readable checkpoint archive ({type(err).__name__}: {err})"
    if bad is not None:
        return f"member {bad!r} fails its CRC-32 check"
    return None


def numpy_rng_state_to_dict(state: tuple) -> dict[str, Any]:
    """A numpy ``MT19937`` state tuple (``np.random.get_state()``, ``RandomState.get_state()``)
    as tensors and numbers, weights_only-safe."""
    name, keys, pos, has_gauss, cached_gaussian = state
    return {
        "name": str(name),
        "keys": torch.from_numpy(np.asarray(keys).astype(np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached_gaussian),
    }


def numpy_rng_state_from_dict(state: Mapping[str, Any]) -> tuple:
    """The ``set_state`` tuple of :func:`numpy_rng_state_to_dict`'s dict."""
    keys = state["keys"].numpy().astype(np.uint32)
    return (state["name"], keys, state["pos"], state["has_gauss"], state["cached_gaussian"])


def get_rng_states() -> dict[str, Any]:
    """The states of Python's, numpy's and torch's global generators (and CUDA's, once CUDA is
    initialised), weights_only-safe."""
    cuda = {}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        # action sampling, gate noise and replay sampling draw from it on a CUDA device
        cuda = {"cuda": torch.cuda.get_rng_state_all()}
    return {
        **cuda,
        "python": _tuple_to_lists(random.getstate()),
        "numpy": numpy_rng_state_to_dict(np.random.get_state()),
        "torch": torch.get_rng_state(),
    }


def set_rng_states(states: Mapping[str, Any]) -> None:
    """Restore the generators saved by :func:`get_rng_states`."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    np.random.set_state(numpy_rng_state_from_dict(states["numpy"]))
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def _tuple_to_lists(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]
