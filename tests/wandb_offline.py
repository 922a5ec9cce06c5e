"""Read the history of an offline Weights & Biases run back from its ``.wandb`` file.

wandb >= 0.20 no longer ships a Python reader for its run files (the old
``wandb.sdk.internal.datastore``), and ``wandb sync`` needs a server. The file is a LevelDB-log
stream of protobuf ``Record`` messages (a 7-byte header, then 32 KiB blocks of chunks with a
4-byte checksum, a 2-byte length and a 1-byte type: full, first, middle or last); this module
decodes it with wandb's own protobuf classes so that the tests can check what a run logged
before it is uploaded with ``wandb sync <run_dir>/wandb/offline-run-*``: the history rows
(:func:`read_offline_history`), the run summary (:func:`read_offline_summary`) and the media
files the rows point to (:func:`offline_media_file`).
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

__all__ = [
    "find_offline_runs",
    "offline_media_file",
    "read_offline_history",
    "read_offline_summary",
]

_HEADER = b":W&B"
_HEADER_SIZE = 7
_BLOCK_SIZE = 32 * 1024
_CHUNK_HEADER = 7
_FULL, _FIRST, _MIDDLE, _LAST = 1, 2, 3, 4


def find_offline_runs(root: str | Path) -> list[Path]:
    """All ``offline-run-*`` directories under ``root`` (searched recursively), oldest first."""
    return sorted(Path(root).rglob("offline-run-*"))


def _records(data: bytes) -> tuple[list[bytes], bool]:
    """The complete records in ``data``, and whether the data ended on a record boundary."""
    if not data.startswith(_HEADER):
        raise ValueError("not a W&B run file (bad header)")
    records, pending, pos = [], b"", _HEADER_SIZE
    while pos + _CHUNK_HEADER <= len(data):
        left_in_block = _BLOCK_SIZE - pos % _BLOCK_SIZE
        if left_in_block < _CHUNK_HEADER:  # block trailer padding
            pos += left_in_block
            continue
        _checksum, length, kind = struct.unpack("<IHB", data[pos : pos + _CHUNK_HEADER])
        if kind == 0 and length == 0:  # zero padding up to the end of the block
            pos += left_in_block
            continue
        chunk = data[pos + _CHUNK_HEADER : pos + _CHUNK_HEADER + length]
        if len(chunk) < length:  # still being written
            return records, False
        pos += _CHUNK_HEADER + length
        if kind == _FULL:
            records.append(chunk)
        elif kind == _FIRST:
            pending = chunk
        elif kind == _MIDDLE:
            pending += chunk
        elif kind == _LAST:
            records.append(pending + chunk)
            pending = b""
    return records, not pending


def _set_item(out: dict[str, Any], item: Any, value: Any) -> None:
    """Sets a history/summary item: a ``key``, or a ``nested_key`` path (media values such as
    ``wandb.Image`` are written one field per item: ``["plots/matrix", "path"]``)."""
    path = [item.key] if item.key else list(item.nested_key)
    for part in path[:-1]:
        child = out.get(part)
        if not isinstance(child, dict):
            child = out[part] = {}
        out = child
    out[path[-1]] = value


def _read_records(run_dir: str | Path, timeout: float) -> list[Any]:
    """The decoded records of one offline run, once it is complete on disk (or at ``timeout``)."""
    from wandb.proto import wandb_internal_pb2

    run_dir = Path(run_dir)
    files = [run_dir] if run_dir.is_file() else sorted(run_dir.glob("run-*.wandb"))
    if not files:
        raise FileNotFoundError(f"no run-*.wandb file in {run_dir}")
    deadline = time.monotonic() + timeout
    while True:
        raw_records, complete = _records(files[0].read_bytes())
        records = []
        for raw in raw_records:
            record = wandb_internal_pb2.Record()
            record.ParseFromString(raw)
            records.append(record)
        finished = complete and any(r.WhichOneof("record_type") == "exit" for r in records)
        if finished or time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    return records


def read_offline_history(run_dir: str | Path, *, timeout: float = 30.0) -> list[dict[str, Any]]:
    """The logged history rows (``run.log`` payloads) of one offline run directory.

    wandb's service process writes the file asynchronously, and ``run.finish()`` can return
    before the last records are on disk: this waits (up to ``timeout`` seconds) for the run's
    ``exit`` record and a complete last record before reading the history.

    Args:
        run_dir: a ``wandb/offline-run-*`` directory (or the ``.wandb`` file itself).

    Keyword Args:
        timeout: seconds to wait for the run to be complete on disk; 0 reads what is there.

    Returns:
        One dict per logged row, keys as logged (``"train/loss"``), values decoded from JSON;
        a media value (``wandb.Image``) is its dict (``{"_type": "image-file", "path": ...}``,
        the file under the run's ``files/``: :func:`offline_media_file`).
    """
    rows = []
    for record in _read_records(run_dir, timeout):
        if record.WhichOneof("record_type") != "history":
            continue
        row: dict[str, Any] = {}
        for item in record.history.item:
            _set_item(row, item, json.loads(item.value_json))
        rows.append(row)
    return rows


def read_offline_summary(run_dir: str | Path, *, timeout: float = 30.0) -> dict[str, Any]:
    """The run summary that ``wandb sync`` would upload: every summary update of the run, in
    order (by default the last logged value of each history key, plus ``run.summary[...]``
    writes), removals applied.

    Args and timeout as :func:`read_offline_history`. Keys starting with ``_`` are wandb's own
    (``_step``, ``_runtime``, ``_timestamp``, ``_wandb``).
    """
    summary: dict[str, Any] = {}
    for record in _read_records(run_dir, timeout):
        if record.WhichOneof("record_type") != "summary":
            continue
        for item in record.summary.update:
            _set_item(summary, item, json.loads(item.value_json))
        for item in record.summary.remove:
            *parents, leaf = [item.key] if item.key else list(item.nested_key)
            owner: Any = summary
            for part in parents:
                owner = owner.get(part) if isinstance(owner, dict) else None
            if isinstance(owner, dict):
                owner.pop(leaf, None)
    return summary


def offline_media_file(run_dir: str | Path, value: dict[str, Any]) -> Path:
    """The file of a logged media value (a history or summary dict with a ``path``)."""
    if not isinstance(value, dict) or "path" not in value:
        raise ValueError(f"value must be a logged media dict with a 'path', got {value!r}.")
    run_dir = Path(run_dir)
    return (run_dir.parent if run_dir.is_file() else run_dir) / "files" / value["path"]
