"""Convert downloaded BAIR / RoboNet / VP² files into a trajectory dataset.

::

    python -m coco_rl.data.readers convert --format bair \\
        --input ~/data/bair_robot_pushing_dataset_v0/softmotion30_44k --out data/bair
    python -m coco_rl.data.readers convert --format robonet --input '~/data/robonet/hdf5/*.hdf5' \\
        --out data/robonet --test-fraction 0.05 --image-size 64
    python -m coco_rl.data.readers convert --format vp2 --input ~/data/vp2/robosuite --out data/vp2 \\
        --split mask

Splits (``--split``):

* ``path``: a file goes to ``test`` when the deepest folder of its path named ``test``,
  ``val``, ``valid`` or ``validation`` is deeper than any named ``train``/``training``
  (BAIR's ``softmotion30_44k/{train,test}``, iVideoGPT's preprocessed folders).
* ``random``: a deterministic, evenly spread ``--test-fraction`` of the trajectories
  (trajectory ``k`` in input order is a test one when ``floor((k + 1) f + u) > floor(k f + u)``,
  ``u`` drawn from ``--seed``): exactly ``round(N f)`` (±1) test trajectories.
* ``mask``: VP² HDF5 files' own ``mask/train`` and ``mask/valid`` lists.
* ``auto`` (default): ``path`` when every file sits under a train or test folder and both
  occur, else ``random``.

``--test-fraction 0`` with ``random`` writes a ``train`` split only.

``--val-fraction F`` (default 0: none) moves a share ``F`` of the train-side trajectories
(those not in ``test``) to a ``val`` split for choices made while training (curves,
options), spread the same systematic way with an offset drawn from ``--seed`` apart from
the test one. The test split stays what it is; ``train`` keeps the rest.

The dataset records its action algebra (``metadata["algebra"]``, ``--algebra``): by default
``bair`` for both BAIR formats and ``robonet`` for RoboNet at its 5-D action size; VP² (4-D
robosuite, 5-D RoboDesk actions) and RoboNet padded to another size fit no preset and
record ``null`` unless ``--algebra`` names one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from tensordict import TensorDict

from ...actions import PRESETS as ALGEBRAS
from ..trajectories import write_trajectories
from . import FORMATS, FormatError, check_options, expand_inputs, read_file

__all__ = ["convert", "main", "split_of_path"]

FORMAT_ALGEBRA = {"bair": "bair", "bair-npz": "bair", "robonet": "robonet"}
"""The action algebra each format's actions follow at their native size."""

TEST_DIRS = {"test", "val", "valid", "validation"}
TRAIN_DIRS = {"train", "training"}


def split_of_path(path: str | os.PathLike) -> str | None:
    """``"train"`` / ``"test"`` from the deepest train- or test-named folder of ``path``, else ``None``."""
    for part in reversed(Path(path).parts[:-1]):
        low = part.lower()
        if low in TEST_DIRS:
            return "test"
        if low in TRAIN_DIRS:
            return "train"
    return None


class _Splitter:
    """Systematic sampling of test trajectories, then of val ones among the rest: exact
    fractions, spread over the input order."""

    def __init__(self, fraction: float, seed: int, val_fraction: float = 0.0):
        for name, f in (("test_fraction", fraction), ("val_fraction", val_fraction)):
            if not 0.0 <= f < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {f}")
        self.f, self.v = fraction, val_fraction
        self.u = random.Random(seed).random()
        self.u_val = random.Random(f"val/{seed}").random()  # apart from the test offset

    def is_test(self, k: int) -> bool:
        return math.floor((k + 1) * self.f + self.u) > math.floor(k * self.f + self.u)

    def of(self, k: int, side: str | None) -> str:
        """The split of trajectory ``k``: of the input order (``side=None``, the random split) or
        of the trajectories read for ``side`` (``"train"`` or ``"test"``, the path / mask splits)."""
        if side == "test" or side is None and self.is_test(k):
            return "test"
        j = k if side == "train" else k - math.floor(k * self.f + self.u)  # train-side index: tests before k removed
        return "val" if math.floor((j + 1) * self.v + self.u_val) > math.floor(j * self.v + self.u_val) else "train"


def _progress(files, desc: str, enabled: bool):
    if not enabled:
        return files
    from tqdm.auto import tqdm

    return tqdm(files, desc=desc, unit="file", dynamic_ncols=True)


def _resolve_algebra(format: str, algebra: str | None, opts: dict) -> str | None:
    """``algebra``, or for ``"auto"`` the format's (:data:`FORMAT_ALGEBRA`), ``None`` where
    none fits."""
    if algebra == "auto":
        algebra = FORMAT_ALGEBRA.get(format)
        if algebra is not None and opts.get("action_dim", ALGEBRAS[algebra].dim) != ALGEBRAS[algebra].dim:
            algebra = None  # padded or truncated to another size: the preset's dims no longer apply
    return algebra


def _resolve_split(format: str, split: str, files: list[Path]) -> str:
    """The split rule for ``files``: ``"auto"`` is ``"path"`` when their folders name both a
    train and a test side, else ``"random"``; a rule the files cannot follow is an error."""
    if split == "auto":
        sides = [split_of_path(p) for p in files]
        split = "path" if None not in sides and {"train", "test"} <= set(sides) else "random"
    if split not in ("path", "random", "mask"):
        raise ValueError(f"split must be 'auto', 'path', 'random' or 'mask', got {split!r}")
    if split == "mask" and (format != "vp2" or any(p.suffix.lower() == ".npz" for p in files)):
        raise ValueError("split='mask' uses the mask/train and mask/valid lists of VP2 .hdf5 files only")
    if split == "path":
        unknown = [p for p in files if split_of_path(p) is None]
        if unknown:
            raise ValueError(f"split='path': cannot tell the split of {unknown[0]} (no train/test folder in its path)")
    return split


@dataclass
class _SplitReader:
    """Reads the trajectories of one split of the input files at a time; malformed files
    stop it, or with ``skip_errors`` are warned about and listed in ``skipped``."""

    format: str
    files: list[Path]
    split: str
    splitter: _Splitter
    opts: dict
    skip_errors: bool
    progress: bool
    skipped: list[dict] = field(default_factory=list)

    def trajectories(self, which: str) -> Iterator[TensorDict]:
        """The trajectories of split ``which`` (``"train"``, ``"val"`` or ``"test"``), in input
        order; ``val`` is drawn from the train side."""
        split, multi = self.split, FORMATS[self.format].multi
        side = None if split == "random" else "test" if which == "test" else "train"
        chosen = self.files if split != "path" else [p for p in self.files if split_of_path(p) == side]
        file_opts = dict(self.opts)
        if split == "mask":
            file_opts["mask"] = "train" if side == "train" else "valid"
        k = 0
        for i, path in enumerate(_progress(chosen, which, self.progress)):
            if split == "random" and not multi and self.splitter.of(i, None) != which:
                continue  # one trajectory per file: decided without opening it
            try:
                for traj in read_file(self.format, path, **file_opts):
                    if split != "random" or multi:
                        keep = self.splitter.of(k, side) == which
                        k += 1
                        if not keep:
                            continue
                    yield traj
            except FormatError as e:
                if not self.skip_errors:
                    raise
                if not any(s["file"] == str(path) for s in self.skipped):
                    self.skipped.append({"file": str(path), "error": str(e)})
                    warnings.warn(f"skipped: {e}", stacklevel=2)


def convert(format: str, inputs: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike, *,
            split: str = "auto", test_fraction: float = 0.1, val_fraction: float = 0.0, seed: int = 0,
            overwrite: bool = False,
            skip_errors: bool = False, progress: bool = True, algebra: str | None = "auto", **opts) -> Path:
    """Read ``inputs`` with the ``format`` reader and write a trajectory dataset at ``out``.

    Args:
        format: a key of :data:`~coco_rl.data.readers.FORMATS`.
        inputs: files, folders or glob patterns.
        out: the dataset folder (written atomically).
        split: ``"auto"``, ``"path"``, ``"random"`` or ``"mask"`` (see the module docstring).
        test_fraction: the test share for ``"random"``.
        val_fraction: the share of the train-side trajectories written as ``val`` (0: no val split).
        seed: seeds the ``"random"`` split's offset and the val one.
        overwrite: replace an existing dataset at ``out``.
        skip_errors: warn about and skip files that raise :class:`FormatError` (listed under
            ``info.skipped`` in the metadata) instead of stopping.
        progress: tqdm bars (one per split).
        algebra: the action algebra recorded in the metadata; ``"auto"``:
            :data:`FORMAT_ALGEBRA`'s, ``None`` when the format or its ``action_dim`` fits no preset.
        **opts: reader options (``image_size``, ``camera``, ...).

    Returns:
        ``out`` as a ``Path``.
    """
    fmt = FORMATS.get(format)
    if fmt is None:
        raise ValueError(f"unknown format {format!r}; choose from {sorted(FORMATS)}")
    check_options(format, opts)
    algebra = _resolve_algebra(format, algebra, opts)
    files = expand_inputs(format, inputs)
    split = _resolve_split(format, split, files)
    reader = _SplitReader(format, files, split,
                          _Splitter(test_fraction if split == "random" else 0.0, seed, val_fraction),
                          opts, skip_errors, progress)
    root = os.path.commonpath([str(p.resolve().parent) for p in files])
    names = ["train"] + (["test"] if split != "random" or test_fraction > 0 else []) + (["val"] if val_fraction > 0 else [])
    info = {
        "format": format,
        "description": fmt.description,
        "input_root": root,
        "inputs": [os.path.relpath(str(p.resolve()), root) for p in files],
        "reader_options": opts,
        "split": split,
        "test_fraction": test_fraction if split == "random" else None,
        "seed": seed if split == "random" or val_fraction > 0 else None,
        **({"val_fraction": val_fraction} if val_fraction > 0 else {}),
        "skipped": reader.skipped,  # filled while the splits are read (metadata is written after)
    }
    try:
        return write_trajectories(out, {name: reader.trajectories(name) for name in names}, source=format,
                                  algebra=algebra, info=info, overwrite=overwrite)
    except ValueError as e:
        if "has no trajectories" in str(e):
            raise ValueError(f"{e} (split={split!r}, {len(files)} input file(s); raise --test-fraction, "
                             "use more files, or pick another --split)") from e
        raise


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _image_size(text: str):
    if "x" in text.lower():
        h, w = text.lower().split("x", 1)
        return (int(h), int(w))
    n = int(text)
    return None if n == 0 else n


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m coco_rl.data.readers",
                                     description="Convert downloaded BAIR / RoboNet / VP2 files into a "
                                                 "coco_rl trajectory dataset.")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert", help="convert files to a trajectory dataset",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--format", required=True, choices=sorted(FORMATS))
    c.add_argument("--input", required=True, action="append",
                   help="file, folder (searched recursively) or glob pattern; repeatable")
    c.add_argument("--out", required=True, help="dataset folder to write")
    c.add_argument("--test-fraction", type=float, default=0.1, help="test share for --split random (default 0.1)")
    c.add_argument("--val-fraction", type=float, default=0.0,
                   help="share of the train-side trajectories written as a val split (default 0: none)")
    c.add_argument("--split", default="auto", choices=["auto", "path", "random", "mask"])
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--image-size", type=_image_size, default=64,
                   help="frame size: 64, 48x64 (height x width), or 0 for the native size (default 64)")
    c.add_argument("--resize", default="auto", choices=["auto", "area", "bilinear", "bicubic"])
    c.add_argument("--camera", default=None,
                   help="bair/bair-npz: aux1 (default) or main; robonet: camera index (default 0); "
                        "vp2: obs key (default: auto)")
    c.add_argument("--action-dim", type=int, default=None, help="robonet: pad/truncate actions to this size (default 5)")
    c.add_argument("--algebra", default="auto", choices=["auto", "none", *sorted(ALGEBRAS)],
                   help="action algebra recorded in the metadata (default: the format's; none: no preset fits)")
    c.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE",
                   help="any other reader option (VALUE parsed as JSON when it can be); repeatable")
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    c.add_argument("--skip-errors", action="store_true", help="skip malformed files (recorded in the metadata)")
    c.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts: dict = {"image_size": args.image_size, "resize": args.resize}
    if args.camera is not None:
        if args.format == "robonet" and not args.camera.isdigit():
            raise SystemExit(f"--camera for robonet is a camera index (0, 1, ...), got {args.camera!r}")
        opts["camera"] = int(args.camera) if args.format == "robonet" else args.camera
    if args.action_dim is not None:
        opts["action_dim"] = args.action_dim
    for item in args.opt:
        if "=" not in item:
            raise SystemExit(f"--opt expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        opts[k.strip().replace("-", "_")] = _value(v)
    try:
        root = convert(args.format, args.input, args.out, split=args.split, test_fraction=args.test_fraction,
                       val_fraction=args.val_fraction, seed=args.seed, overwrite=args.overwrite, skip_errors=args.skip_errors,
                       progress=not args.no_progress, algebra=None if args.algebra == "none" else args.algebra,
                       **opts)
    except (FormatError, FileNotFoundError, FileExistsError, ValueError, TypeError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    meta = json.loads((root / "metadata.json").read_text())
    for name, st in meta["splits"].items():
        print(f"{name}: {st['n_episodes']} trajectories, {st['n_transitions']} transitions, "
              f"frames {st['frame_shape']}, action_dim {st['action_dim']}")
    if meta["info"].get("skipped"):
        print(f"skipped {len(meta['info']['skipped'])} malformed file(s); see {root / 'metadata.json'}")
    print(f"wrote {root}")
    return 0
