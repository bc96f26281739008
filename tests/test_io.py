"""coco_rl.io (atomic writes, SHA-256, JSON, the state-dict check), coco_rl.frames, and the
package's import graph."""

from __future__ import annotations

import ast
import hashlib
import json
from pathlib import Path

import pytest
import torch

from coco_rl.frames import to_float, to_uint8
from coco_rl.io import atomic_directory, atomic_file, check_state_dict, read_json, sha256_file, write_json

PACKAGE = Path(__file__).resolve().parents[1] / "coco_rl"


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ============================================================================ atomic writes


def test_atomic_directory_leaves_nothing_when_the_writer_raises(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_directory(tmp_path / "ds") as tmp:
            (tmp / "half.bin").write_bytes(b"x" * 100)
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []  # neither the target nor a temporary folder


def test_atomic_directory_keeps_the_old_copy_on_failure_and_swaps_on_success(tmp_path):
    target = tmp_path / "ds"
    with atomic_directory(target) as tmp:
        (tmp / "v").write_text("1")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        with atomic_directory(target):
            pass
    with pytest.raises(KeyboardInterrupt):
        with atomic_directory(target, overwrite=True) as tmp:
            (tmp / "v").write_text("2")
            raise KeyboardInterrupt
    assert (target / "v").read_text() == "1" and _leftovers(tmp_path) == []
    with atomic_directory(target, overwrite=True) as tmp:
        (tmp / "v").write_text("2")
    assert (target / "v").read_text() == "2" and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_atomic_file_keeps_the_suffix_and_cleans_up(tmp_path):
    target = tmp_path / "fig.png"
    with atomic_file(target) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path and tmp != target  # savefig infers the format
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    with pytest.raises(ValueError):
        with atomic_file(target) as tmp:
            tmp.write_bytes(b"partial")
            raise ValueError
    assert target.read_bytes() == b"new" and _leftovers(tmp_path) == []
    with pytest.raises(FileNotFoundError, match="nothing was written"):
        with atomic_file(tmp_path / "never.json"):
            pass


def test_write_json_round_trip_and_unserialisable_value(tmp_path):
    path = write_json(tmp_path / "sub" / "m.json", {"b": [1, 2.5], "a": None}, sort_keys=True)
    assert json.loads(path.read_text()) == {"a": None, "b": [1, 2.5]}
    assert path.read_text().startswith('{\n  "a"')  # indent=2 by default, keys sorted
    with pytest.raises(TypeError):
        write_json(path, {"x": object()})
    assert json.loads(path.read_text())["b"] == [1, 2.5] and _leftovers(path.parent) == []


def test_read_json_errors_name_the_file(tmp_path):
    class MyError(Exception):
        pass

    with pytest.raises(MyError, match=r"config missing: .*nope\.json"):
        read_json(tmp_path / "nope.json", error=MyError, what="config")
    (tmp_path / "bad.json").write_text("{broken")
    with pytest.raises(MyError, match=r"bad\.json is not valid JSON"):
        read_json(tmp_path / "bad.json", error=MyError)


# ============================================================================ SHA-256


def test_sha256_known_vectors(tmp_path):
    # FIPS 180-2 appendix B.1 ("abc") and the digest of the empty message
    (tmp_path / "abc").write_bytes(b"abc")
    (tmp_path / "empty").write_bytes(b"")
    assert sha256_file(tmp_path / "abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert sha256_file(tmp_path / "empty") == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"


def test_sha256_of_a_file_larger_than_one_block_matches_hashlib(tmp_path):
    data = torch.randint(0, 256, ((1 << 22) + 12345,), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    raw = data.numpy().tobytes()
    (tmp_path / "big").write_bytes(raw)
    assert sha256_file(tmp_path / "big") == hashlib.sha256(raw).hexdigest()


# ============================================================================ state-dict check


def test_check_state_dict_names_missing_unexpected_and_shapes():
    expected = {"a.weight": torch.zeros(2, 3), "a.bias": (2,)}
    check_state_dict({"a.weight": torch.ones(2, 3), "a.bias": torch.ones(2)}, expected, "f.pth")
    with pytest.raises(ValueError, match=r"f\.pth does not match net: 1 missing keys \['a\.bias'\], "
                                         r"1 unexpected keys \['b\.bias'\]"):
        check_state_dict({"a.weight": torch.ones(2, 3), "b.bias": torch.ones(2)}, expected, "f.pth", "net")
    with pytest.raises(ValueError, match=r"wrong shapes: a\.weight: expected \(2, 3\), got \(3, 2\)"):
        check_state_dict({"a.weight": torch.ones(3, 2), "a.bias": torch.ones(2)}, expected, "f.pth")
    with pytest.raises(KeyError, match="a.bias is a list, not a tensor"):
        check_state_dict({"a.weight": torch.ones(2, 3), "a.bias": [0, 0]}, expected, "f.pth", error=KeyError)


# ============================================================================ frames


def test_frame_round_trip_is_exact_for_every_uint8_value():
    levels = torch.arange(256, dtype=torch.uint8)
    for dtype in (torch.float32, torch.float64):
        x = to_float(levels, dtype)
        assert x.dtype == dtype and float(x[0]) == 0.0 and float(x[255]) == 1.0
        assert torch.equal(to_uint8(x), levels)
    assert torch.equal(to_uint8(levels), levels)  # uint8 passes through


def test_frame_rounding_rule_hand_values():
    # nearest level, exact halves to even (k + 0.5 -> the even of k, k + 1), clamped to [0, 1]
    x = torch.tensor([0.49, 0.5, 0.51, 1.5, 2.5, 254.5, 254.51], dtype=torch.float64) / 255
    assert to_uint8(x).tolist() == [0, 0, 1, 2, 2, 254, 255]
    assert to_uint8(torch.tensor([-0.3, 1.7, 0.2])).tolist() == [0, 255, 51]
    assert to_uint8(torch.tensor([[0.5]], dtype=torch.float16)).tolist() == [[128]]  # 127.5 -> 128


def test_bfloat16_frames_are_rounded_once():
    # every bfloat16 value in [0, 1], against Python's round (also halves to even) on its exact value
    bits = torch.arange(0, 1 << 16, dtype=torch.int32).to(torch.int16).view(torch.bfloat16)
    v = bits[(bits >= 0) & (bits <= 1)]
    expected = [round(float(t) * 255) for t in v.float()]
    assert to_uint8(v).tolist() == expected


def test_frame_conversion_errors():
    with pytest.raises(ValueError, match="uint8 or float in \\[0, 1\\], got dtype torch.int64"):
        to_float(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="got dtype torch.int32"):
        to_uint8(torch.zeros(3, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"float clip must be in \[0, 1\].*\[-1, 1\]"):
        to_float(torch.tensor([-1.0, 1.0]), check_range=True, name="clip")
    assert to_float(torch.tensor([-1.0, 1.0])).tolist() == [-1.0, 1.0]  # unchecked unless asked


# ============================================================================ import graph


def _imports(path: Path) -> set[str]:
    """The ``coco_rl`` modules a file imports (top-level and inside functions)."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    package = parts if parts[-1] == "__init__" else parts[:-1]
    if package[-1] == "__init__":
        package = package[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.startswith("coco_rl"):
                out.add(name)
                out.update(f"{name}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("coco_rl"))
    return out


def _subpackage(module: str) -> str:
    return module.split(".")[1] if module.count(".") >= 1 else ""


def test_io_and_frames_import_nothing_from_the_package():
    assert _imports(PACKAGE / "io.py") == set()
    assert _imports(PACKAGE / "frames.py") == set()


def test_subpackages_import_each_other_without_a_cycle():
    # nodes: coco_rl's first-level modules and packages; coco_rl/__init__ (the public
    # re-exports) is left out, since every module imports it implicitly
    known = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"} | {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    graph: dict[str, set[str]] = {k: set() for k in known}
    for f in PACKAGE.rglob("*.py"):
        if f == PACKAGE / "__init__.py":
            continue
        src = f.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for m in _imports(f):
            dst = _subpackage(m)
            if dst in known and dst != src:
                graph[src].add(dst)
    assert "data" not in graph["models"], "models must not import data (the data -> envs -> models -> data cycle)"
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                raise AssertionError(f"import cycle: {' -> '.join(path[path.index(nxt):] + [nxt]) if nxt in path else nxt}")
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
