"""benchmarks/report.py: the README's Results table is what the committed records render."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["report"] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    return module


report = _load()


def test_readme_results_table_is_what_the_records_render():
    problems = report.check(ROOT / "README.md")
    assert not problems, "\n".join(problems) + "\nrun `python benchmarks/report.py` and paste its table into README.md"


def test_every_row_of_the_committed_records_renders():
    lines = report.render()
    assert len(lines) - 2 >= len(report.ROWS)  # no committed record of a fixed row is missing


def _write(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _success_records(root: Path, folder: str, task: str, method: str, values) -> None:
    for seed, v in enumerate(values):
        _write(root / folder / task / method / f"seed{seed}" / "metrics.json", {"final": {"success_rate": v}})


def test_a_row_from_hand_made_records_and_the_others_absent(tmp_path):
    task = "button-press-topdown-wall"
    _success_records(tmp_path, "mbpo", task, "drqv2", [0.5, 0.7, 0.6])
    _success_records(tmp_path, "mbpo", task, "mbpo-baseline", [0.2, 0.2, 0.2])
    _success_records(tmp_path, "mbpo", task, "mbpo-coco", [0.0, 0.6, 0.0])
    lines = report.render(tmp_path)
    assert len(lines) == 3  # the header, its rule and the one row whose records exist
    # by hand: mean 0.6, sd 0.1, t_{0.975,2} = 4.303: 0.6 +- 4.303 * 0.1 / sqrt(3) = 0.6 +- 0.248
    half = 4.303 * 0.1 / math.sqrt(3)
    assert f"DrQ-v2 {0.6:.2f} [{0.6 - half:.2f}, {0.6 + half:.2f}]" in lines[2]
    # MBPO-CoCo: mean 0.2, sd 0.3464, half-width 0.861: [-0.66, 1.06] clipped to [0, 1]
    assert lines[2] == (
        "| RL success at 30,000 frames, button press, 3 seeds | `python benchmarks/study.py run mbpo` | DrQ-v2 0.60 [0.35, 0.85], MBPO-baseline 0.20 [0.20, 0.20], "
        "MBPO-CoCo 0.20 [0.00, 1.00] |")


def test_check_names_the_row_that_differs(tmp_path, capsys):
    task = "plate-slide"
    for method, v in (("drqv2", [0.1, 0.2, 0.3]), ("mbpo-baseline", [0.0, 0.0, 0.0]), ("mbpo-coco", [0.1, 0.1, 0.4])):
        _success_records(tmp_path / "rec", "mbpo", task, method, v)
    table = "\n".join(report.render(tmp_path / "rec"))
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{report.BEGIN}\n{table}\n{report.END}\n")
    assert report.main(["--results", str(tmp_path / "rec"), "--check", str(readme)]) == 0
    readme.write_text(readme.read_text().replace("DrQ-v2 0.20", "DrQ-v2 0.83"))
    assert report.main(["--results", str(tmp_path / "rec"), "--check", str(readme)]) == 1
    err = capsys.readouterr().err
    assert "RL success at 30,000 frames, plate-slide" in err and "0.83" in err
    readme.write_text("no markers here")
    with pytest.raises(ValueError, match="results-table"):
        report.check(readme, tmp_path / "rec")


def test_the_main_job_table_from_a_hand_made_record(tmp_path):
    final = {"ARC_ref": 0.99427, "ARC_inv": 1.0, "ARC_per_action": {"forward": 0.98283}, "DE": 0.025391, "PSNR": 45.3656}
    record = {"metrics": {"final": final, "meta": {"train_seconds": 223.4, "total_seconds": 311.6}},
              "machine": {"cpu_count": 2, "torch": "2.13.0+cpu"}}
    _write(tmp_path / report.MAIN_JOB, record)
    lines = report.render_main_job(tmp_path)
    assert lines[2] == "| 0.9943 | 1.0000 | 0.9828 | 0.0254 | 45.37 dB | 223 s / 312 s (2 CPU cores, torch 2.13.0+cpu) |"
    readme = tmp_path / "README.md"
    table = "\n".join(lines)
    readme.write_text(f"{report.MAIN_BEGIN}\n{table}\n{report.MAIN_END}\n{report.BEGIN}\n"
                      + "\n".join(report.render(tmp_path)) + f"\n{report.END}\n")
    assert report.check(readme, tmp_path) == []
    readme.write_text(readme.read_text().replace("0.9943", "0.9710"))
    (problem,) = report.check(readme, tmp_path)
    assert "main-job-table" in problem and "0.9710" in problem


def test_a_corrupt_record_is_named(tmp_path):
    path = tmp_path / "mbpo" / "plate-slide" / "drqv2" / "seed0" / "metrics.json"
    path.parent.mkdir(parents=True)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="seed0/metrics.json is not valid JSON"):
        report.render(tmp_path)


def _ratio(median, low, high):
    return {"median": median, "min": low, "max": high}


def test_imagination_rows_say_what_they_compare(tmp_path):
    rows = [{"what": "imagine", "batch": b,
             "ratios": {"ours_over_peer": _ratio(r, r - 1, r + 1), "token_over_peer": _ratio(t, t - 0.5, t + 0.5)}}
            for b, r, t in ((1, 30.0, 1.8), (64, 18.0, 3.3))]
    rows.append({"what": "env", "batch": 1, "ratios": {}})
    _write(tmp_path / "imagination" / "tiny_cpu.json", {
        "command": "python benchmarks/imagination_throughput.py --size tiny", "repeats": 3, "args": {"size": "tiny", "horizon": 10},
        "machine": {"summary": "2 CPU cores"}, "peer_tokens_per_frame": 64, "rows": rows})
    lines = report.render(tmp_path)
    assert len(lines) == 4
    assert lines[2].endswith("| 30.0x [29.0, 31.0] / 18.0x [17.0, 19.0] at batch 1 / 64 |")
    assert "token-by-token" in lines[2] and "horizon 10, 2 CPU cores, median [min, max] of 3 repeats" in lines[2]
    assert lines[3].endswith("| 1.8x [1.3, 2.3] / 3.3x [2.8, 3.8] at batch 1 / 64 |")
    assert "one factorisation" in lines[3] and "16" in lines[3]


def test_the_main_job_table_shows_the_forward_split_and_agent_kept_where_the_record_has_them(tmp_path):
    final = {"ARC_ref": 0.99427, "ARC_inv": 1.0, "ARC_per_action": {"forward": 0.98283}, "DE": 0.025391, "PSNR": 45.3656,
             "ARC_forward_free": 1.0, "ARC_forward_blocked": 0.93810, "agent_kept_min": 0.97333}
    record = {"metrics": {"final": final, "meta": {"train_seconds": 223.4, "total_seconds": 311.6}},
              "machine": {"cpu_count": 2, "torch": "2.13.0+cpu"}}
    _write(tmp_path / report.MAIN_JOB, record)
    head, rule, row = report.render_main_job(tmp_path)
    assert head == ("| ARC_ref | ARC_inv | ARC of forward | ARC forward free | ARC forward blocked | "
                    "agent kept (lowest action) | DE | PSNR | training / total time |")
    assert rule == "|---|---|---|---|---|---|---|---|---|"
    assert row == ("| 0.9943 | 1.0000 | 0.9828 | 1.0000 | 0.9381 | 0.9733 | 0.0254 | 45.37 dB "
                   "| 223 s / 312 s (2 CPU cores, torch 2.13.0+cpu) |")
