"""Atomic publish: a file or folder appears under its final name only when it is complete.

Every stage writes its outputs under a temporary name in the same folder (so the rename stays on
one file system) and then ``os.replace`` s it over the final name. A reader therefore sees the old
output or the new one, never half of one; a run killed mid-write leaves only a temporary name
behind, which the next run removes or overwrites. The ``latest`` pointer of a checkpoint folder is
one such file, holding the name of the newest complete checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from typing import Any

from .errors import DatasetError
from .names import plain_name

PARTIAL = ".partial-"  # temporary folder names: ``.<name>.partial-<pid>``
LATEST = "latest"


def temporary_path(final: str, suffix: str = "") -> str:
    """The temporary name this process writes ``final`` under: ``.<name>.partial-<pid><suffix>``
    in the same folder."""
    folder, name = os.path.split(os.path.abspath(final))
    return os.path.join(folder, f".{name}{PARTIAL}{os.getpid()}{suffix}")


def publish_file(path: str, write: Callable[[str], Any], suffix: str = "") -> str:
    """Call ``write(tmp)`` on a temporary name, then rename it to ``path``; returns ``path``.

    :param suffix: ending the temporary name needs (e.g. ``".npz"`` for writers that append one).
    If ``write`` raises (a full disk), the temporary file is removed and ``path`` is left as it was.
    """
    tmp = temporary_path(path, suffix)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def write_text(path: str, text: str) -> str:
    """``text`` into ``path``, atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            f.write(text)

    return publish_file(path, write)


def write_json(path: str, doc: Any, indent: int | None = 1) -> str:
    """``doc`` as JSON into ``path``, atomically (the old file stays whole if this fails)."""
    return write_text(path, json.dumps(doc, indent=indent))


def check_output_folder(path: str) -> str:
    """``path`` if a stage may write its folder there: absent, or a folder. A file there is a
    :class:`DatasetError` now, before the stage's work, not after it."""
    if os.path.lexists(path) and not os.path.isdir(path):
        raise DatasetError("the output exists and is not a folder", path=path)
    return path


def start_folder(final: str) -> str:
    """A fresh, empty temporary folder for ``final`` (a leftover of this PID is removed first)."""
    tmp = temporary_path(final)
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    return tmp


def publish_folder(tmp: str, final: str, marker: str) -> str:
    """Replace ``final`` (if any) by the complete folder ``tmp``; returns ``final``.

    ``os.replace`` cannot replace a non-empty folder, so an existing ``final`` is removed first: a
    reader between the two calls sees no folder, which every stage takes for "not done yet".
    Only a folder this stage wrote is removed: one that holds ``marker``, the file every folder
    it publishes holds (``COMPLETE``, ``zarr.json``, the weights). Anything else at ``final`` is a
    :class:`~datasets.errors.DatasetError`, and ``tmp`` is removed instead.
    """
    if os.path.lexists(final):
        if not (
            os.path.isdir(final) and not os.path.islink(final) and os.path.isfile(os.path.join(final, marker))
        ):
            shutil.rmtree(tmp, ignore_errors=True)
            raise DatasetError(
                f"refusing to replace it: it holds no {marker}, so this stage did not write it "
                "(move it away, or choose another output folder)",
                path=final,
            )
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def write_latest(root: str, name: str) -> str:
    """Point ``root/latest`` at the folder ``name`` (atomically)."""
    return write_text(os.path.join(root, LATEST), name)


def read_latest(root: str) -> str | None:
    """The folder ``root/latest`` names (a path), or None without a pointer."""
    pointer = os.path.join(root, LATEST)
    if not os.path.isfile(pointer):
        return None
    with open(pointer) as f:
        name = f.read().strip()
    # the pointer names a folder beside it: "../../elsewhere" would resume from anywhere
    return os.path.join(root, plain_name(name, "the latest pointer", path=pointer))


# --- checkpoint folders (lss_seg.train and model.checkpoint share this layout) ---------------------
#
#     RUN/checkpoints/step_<n>/    model.safetensors, optimizer.pt, rng.pt, trainer_state.json, config.json
#     RUN/checkpoints/latest       the name of the newest complete step_* folder

CHECKPOINTS = "checkpoints"
TRAINER_STATE = "trainer_state.json"
CONFIG = "config.json"
WEIGHTS = "model.safetensors"


def publish_checkpoint(run_dir: str, name: str, write: Callable[[str], Any]) -> str:
    """Build ``RUN/checkpoints/<name>`` with ``write(tmp_folder)``, publish it, then point ``latest``
    at it; returns its path. A run killed midway leaves the previous checkpoint as ``latest``."""
    root = os.path.join(run_dir, CHECKPOINTS)
    os.makedirs(root, exist_ok=True)
    final = os.path.join(root, name)
    tmp = start_folder(final)
    try:
        write(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish_folder(tmp, final, marker=WEIGHTS)
    write_latest(root, name)
    return final


def resolve_checkpoint(path: str, what: str = "checkpoint") -> str:
    """A checkpoint folder from itself, its run folder or the run's ``checkpoints`` folder (-> latest).

    :raises FileNotFoundError: naming ``path`` and what was expected.
    """
    for root in (path, os.path.join(path, CHECKPOINTS)):
        latest = read_latest(root)
        if latest is not None:
            if not os.path.isdir(latest):
                raise FileNotFoundError(f"{root}/{LATEST} names {latest}, which does not exist")
            return latest
    if os.path.isfile(os.path.join(path, WEIGHTS)):
        return path
    raise FileNotFoundError(
        f"no {what} at {path} (want a step_* folder holding {WEIGHTS}, a run folder or its {CHECKPOINTS}/)"
    )


#: The counters of ``trainer_state.json``: integers this large are a corrupt file, not a position.
MAX_COUNT = 2**53


def read_trainer_state(path: str) -> dict:
    """``trainer_state.json``: a JSON object whose counters (``step``, ``epoch``,
    ``batch_in_epoch``) are integers in [0, 2**53] and whose ``seconds`` is finite and >= 0;
    anything else is a :class:`DatasetError` naming the file and the field."""
    import math

    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot read the trainer state: {exc}", path=path) from exc
    if not isinstance(doc, dict):
        raise DatasetError("the trainer state must be a JSON object", path=path)
    for key in ("step", "epoch", "batch_in_epoch"):
        value = doc.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_COUNT:
            raise DatasetError(f"{key} must be an integer in [0, 2**53], got {value!r}", path=path)
    seconds = doc.get("seconds", 0.0)
    if (
        isinstance(seconds, bool)
        or not isinstance(seconds, int | float)
        or not (math.isfinite(seconds) and seconds >= 0)
    ):
        raise DatasetError(f"seconds must be a finite number >= 0, got {seconds!r}", path=path)
    return doc


def load_tensors(path: str):
    """A ``torch.save`` file of tensors and plain containers (``weights_only``: no code runs);
    a file that holds anything else, or is unreadable, is a :class:`DatasetError` naming it."""
    import pickle

    import torch

    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:
        raise DatasetError(
            "holds more than tensors (a pickle that would run code on loading): refused", path=path
        ) from exc
    except (OSError, RuntimeError, EOFError, ValueError) as exc:
        raise DatasetError(
            f"cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0]})", path=path
        ) from exc
