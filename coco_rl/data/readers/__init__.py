"""Readers for user-downloaded video datasets: BAIR robot pushing, RoboNet, VP².

Each reader turns files in the dataset's *released* format into trajectories in the data
contract (``[T]`` TensorDicts from :func:`~coco_rl.data.trajectories.make_trajectory`: uint8
frames resized to ``image_size``, 64×64 by default, float32 actions). Malformed files raise
:class:`FormatError` naming the file, the record and what is wrong.

========== ============================================ =============================== ======
format     files                                        reader                          needs
========== ============================================ =============================== ======
``bair``   ``softmotion30_44k/{train,test}/*.tfrecords`` :func:`~.bair.read_bair_tfrecord` --
``bair-npz`` iVideoGPT-preprocessed ``*.npz``           :func:`~.bair.read_bair_npz`     --
``robonet`` RoboNet ``*.hdf5``                           :func:`~.robonet.read_robonet_hdf5` h5py, av
``vp2``    VP² ``*.hdf5`` (robomimic layout) or ``*.npz`` :func:`~.vp2.read_vp2`          h5py
========== ============================================ =============================== ======

:func:`read_trajectories` iterates any of them; ``python -m coco_rl.data.readers convert``
(:func:`~.convert.convert`) writes a trajectory dataset (see ``docs/formats.md``). TFRecord
files are read (and written, for tests) by :mod:`~.tfrecord` without TensorFlow.
"""

from __future__ import annotations

import glob
import inspect
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from tensordict import TensorDict

from ._common import FormatError
from .bair import read_bair_npz, read_bair_tfrecord
from .robonet import read_robonet_hdf5
from .vp2 import read_vp2

__all__ = ["FormatError", "FORMATS", "Format", "read_trajectories", "expand_inputs", "read_bair_tfrecord",
           "read_bair_npz", "read_robonet_hdf5", "read_vp2"]


@dataclass(frozen=True)
class Format:
    """A file format: its per-file reader, file extensions, whether a file holds several
    trajectories, and a one-line description."""

    reader: Callable[..., Iterator[TensorDict]]
    extensions: tuple[str, ...]
    multi: bool
    description: str

    def options(self) -> list[str]:
        """Keyword options the reader accepts."""
        if self.reader is read_vp2:
            from .vp2 import read_vp2_hdf5, read_vp2_npz

            names = {**inspect.signature(read_vp2_hdf5).parameters, **inspect.signature(read_vp2_npz).parameters}
        else:
            names = inspect.signature(self.reader).parameters
        return sorted(k for k, p in names.items() if p.kind == p.KEYWORD_ONLY)


FORMATS: dict[str, Format] = {
    "bair": Format(read_bair_tfrecord, (".tfrecords", ".tfrecord"), True,
                   "BAIR robot pushing softmotion30_44k TFRecords (one trajectory per record)"),
    "bair-npz": Format(read_bair_npz, (".npz",), False, "iVideoGPT-preprocessed BAIR .npz (one trajectory per file)"),
    "robonet": Format(read_robonet_hdf5, (".hdf5", ".h5"), False, "RoboNet .hdf5 (one trajectory per file)"),
    "vp2": Format(read_vp2, (".hdf5", ".h5", ".npz"), True,
                  "VP2 robomimic-style .hdf5 (one trajectory per data/demo_*) or .npz (one per file)"),
}


def _format(name: str) -> Format:
    if name not in FORMATS:
        raise ValueError(f"unknown format {name!r}; choose from {sorted(FORMATS)}")
    return FORMATS[name]


def expand_inputs(format: str, inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Files of ``format`` named by ``inputs``: files, folders (searched recursively for the
    format's extensions) and glob patterns (``**`` allowed). Sorted, without duplicates.

    Raises:
        FileNotFoundError: an input matches nothing, or no file of the format is found.
    """
    fmt = _format(format)
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    found: set[Path] = set()

    def add_dir(d: Path) -> None:
        for root, _, files in os.walk(d):
            for name in files:
                if name.lower().endswith(fmt.extensions):
                    found.add(Path(root) / name)

    for item in inputs:
        s = os.path.expanduser(os.fspath(item))
        if glob.has_magic(s):
            matches = glob.glob(s, recursive=True)
            if not matches:
                raise FileNotFoundError(f"{s}: the pattern matches nothing")
            for m in matches:
                p = Path(m)
                if p.is_dir():
                    add_dir(p)
                elif p.name.lower().endswith(fmt.extensions):
                    found.add(p)
        elif os.path.isdir(s):
            add_dir(Path(s))
        elif os.path.isfile(s):
            found.add(Path(s))
        else:
            raise FileNotFoundError(f"{s}: no such file or folder")
    if not found:
        raise FileNotFoundError(f"no {format} files ({', '.join(fmt.extensions)}) in {list(map(os.fspath, inputs))}")
    return sorted(found)


def check_options(format: str, opts: dict) -> None:
    """Raise ``TypeError`` for an option the format's reader does not take."""
    allowed = _format(format).options()
    bad = sorted(set(opts) - set(allowed))
    if bad:
        raise TypeError(f"format {format!r} takes no option(s) {bad}; its options are {allowed}")


def read_file(format: str, path: str | os.PathLike, **opts) -> Iterator[TensorDict]:
    """The trajectories of one file of ``format``."""
    fmt = _format(format)
    return fmt.reader(path, **opts)


def read_trajectories(format: str, paths: str | os.PathLike | Sequence[str | os.PathLike], **opts) -> Iterator[TensorDict]:
    """Trajectories of every file of ``format`` in ``paths`` (files, folders or glob patterns).

    Args:
        format: ``"bair"``, ``"bair-npz"``, ``"robonet"`` or ``"vp2"``.
        paths: see :func:`expand_inputs`.
        **opts: reader options (``image_size``, ``camera``, ``resize``, ``action_dim``, ``mask``, ...;
            ``FORMATS[format].options()`` lists them).

    Yields:
        ``[T]`` TensorDicts in the data contract, file by file in sorted order.

    Examples:
        >>> from coco_rl.data.readers import FORMATS
        >>> FORMATS["bair"].options()
        ['camera', 'image_size', 'resize', 'verify', 'with_state']
    """
    check_options(format, opts)
    files = expand_inputs(format, paths)  # eager: bad options and paths fail at the call
    return _iterate(format, files, opts)


def _iterate(format: str, files: list[Path], opts: dict) -> Iterator[TensorDict]:
    for path in files:
        yield from read_file(format, path, **opts)
