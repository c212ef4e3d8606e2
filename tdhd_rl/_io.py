"""Atomic file writes: write a temporary file in the target's folder, then rename it over the target.

Every file the project writes goes through :func:`atomic_path` (or :func:`write_text_atomic`):
a crash or an exception never leaves a partial file under the final name, and the final file
has a normal file's mode (``0o666`` less the umask), not ``mkstemp``'s ``0o600``.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "on_cpu", "write_text_atomic"]


def _umask() -> int:
    umask = os.umask(0)  # the only way to read it is to set it
    os.umask(umask)
    return umask


@contextlib.contextmanager
def atomic_path(path: str | Path, *, prefix: str | None = None, suffix: str | None = None):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on an exception
    it is removed. Creates the folder.

    The temporary name ends with ``suffix`` (default: ``path``'s own suffix, so writers that go
    by the extension work, or ``.tmp``) and starts with ``prefix`` (default: ``tempfile``'s),
    e.g. ``prefix=".episode_3."``, ``suffix=".tmp"`` for names a resuming run can recognise as
    strays of a crashed one.

    Example:
        >>> import tempfile, torch
        >>> target = Path(tempfile.mkdtemp()) / "weights.pt"
        >>> with atomic_path(target) as tmp:
        ...     torch.save({"w": torch.zeros(2)}, tmp)
        >>> target.exists()
        True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=(path.suffix or ".tmp") if suffix is None else suffix)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def on_cpu(obj):
    """``obj`` (a state dict, or dicts / lists / tuples of tensors and plain values) with every
    tensor moved to the CPU: what a checkpoint holds, so that a GPU-trained one loads on a
    machine without a GPU. CPU tensors are returned as they are.

    >>> import torch
    >>> on_cpu({"w": torch.ones(2), "step": 3, "groups": [{"lr": 0.1}]})["w"].device
    device(type='cpu')
    """
    import torch

    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        out = type(obj)((k, on_cpu(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a module's state_dict: the versions load_state_dict reads
            out._metadata = obj._metadata
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj
