"""Mini-SSMB generation speed: states per second on one core.

    python benchmarks/mini_ssmb_generation.py                 # the paper's 30,000 + 3,000, and 3,000 val
    python benchmarks/mini_ssmb_generation.py --n-train 3000 --n-test 300

Prints the wall time of ``make_mini_ssmb`` (generation, memmap writes and checksums), the
states/s and the time to open and verify the three splits. The target is the paper's size
(with its val split) in at most 60 s on one core.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch

from coco_rl.data import MiniSSMB, make_mini_ssmb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=30_000)
    parser.add_argument("--n-test", type=int, default=3_000)
    parser.add_argument("--n-val", type=int, default=None, help="val states (default: --n-test)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", default=None, help="where to write (default: a temporary folder, removed after)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    tmp = None
    if args.root is None:
        tmp = tempfile.mkdtemp(prefix="ssmb-bench-")
        root = Path(tmp) / "data"
    else:
        root = Path(args.root)
    try:
        start = time.perf_counter()
        make_mini_ssmb(root, args.n_train, args.n_test, args.seed, n_val=args.n_val, progress=False, overwrite=True)
        gen = time.perf_counter() - start
        start = time.perf_counter()
        splits = ("train", "test", "val") if args.n_val != 0 else ("train", "test")
        total = sum(len(MiniSSMB(root, split, verify=True)) for split in splits)
        load = time.perf_counter() - start
        size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        print(f"states            {total}")
        print(f"generate (s)      {gen:.2f}")
        print(f"states/s          {total / gen:.0f}")
        print(f"open+verify (s)   {load:.2f}")
        print(f"size on disk (MB) {size / 2**20:.0f}")
        print(f"target <= 60 s    {'met' if gen <= 60 else 'MISSED'}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
