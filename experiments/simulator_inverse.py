"""What the true MetaWorld dynamics score in delta form, collection setting by collection
setting (issue 11, target 4): can any behaviour data the library collects make the
simulator's own ``ARC_inv`` positive?

    MUJOCO_GL=egl python experiments/simulator_inverse.py --out outputs/simulator_inverse

Each setting (``--settings``, ``repeat=R,explore=E,hold=H,scale=S``) is a small collection
(``coco_rl.data.metaworld.collect_metaworld``: the six paper tasks, one training and
``--test-episodes`` test episodes per task, at action repeat ``R``, a share ``E`` of
exploratory steps, each exploratory action kept for ``H`` steps with its ``dx, dy, dz``
times ``S``), written to ``<out>/<name>``. Its test episodes are replayed and branched in
the simulator (``simulator_branches``, ``--max-clips`` clips of ``--horizon`` steps) and
scored by :func:`~coco_rl.evaluation.simulator_reference.simulator_reference`: the true
future under the factual, the inverse and the zero actions, so ``ARC_ref`` is 1 and
``ARC_inv`` and ``DE`` are what a perfect model scores on that data. Resumable: a setting
whose collection and scores exist is read back. Writes ``<out>/scores.json``,
``<out>/table.md`` and ``<out>/arc_inv.png`` (ARC_inv per step k, one line per setting).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

DEFAULT_SETTINGS = (
    "repeat=1,explore=1,hold=16",
    "repeat=2,explore=1,hold=8",
    "repeat=4,explore=0.5",
    "repeat=4,explore=1",
    "repeat=4,explore=0.5,hold=4",
    "repeat=4,explore=1,hold=4",
    "repeat=4,explore=1,hold=4,scale=0.25",
    "repeat=4,explore=1,hold=16,scale=0.1",
    "repeat=8,explore=0.5",
    "repeat=8,explore=1,hold=4",
    "repeat=8,explore=1,hold=8,scale=0.25",
    "repeat=16,explore=1,hold=4",
    "repeat=16,explore=1,hold=4,scale=0.25",
)
FIELDS = {"repeat": int, "explore": float, "hold": int, "scale": float}


def parse_setting(text: str) -> dict:
    """``"repeat=4,explore=0.5"`` -> ``{"repeat": 4, "explore": 0.5, "hold": 1, "scale": 1.0}``.

    Examples:
        >>> parse_setting("repeat=8,explore=1,hold=4")
        {'repeat': 8, 'explore': 1.0, 'hold': 4, 'scale': 1.0}
    """
    out = {"repeat": 1, "explore": 0.0, "hold": 1, "scale": 1.0}
    for part in filter(None, text.split(",")):
        key, sep, value = part.partition("=")
        if not sep or key not in FIELDS:
            raise ValueError(f"setting {text!r}: {part!r} is not one of {sorted(FIELDS)}=VALUE")
        out[key] = FIELDS[key](value)
    return out


def setting_name(s: dict) -> str:
    """A folder name for a setting, e.g. ``r4_e0.5_h1_s1``."""
    return f"r{s['repeat']}_e{s['explore']:g}_h{s['hold']}_s{s['scale']:g}"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    parser.add_argument("--out", default="outputs/simulator_inverse")
    parser.add_argument("--test-episodes", type=int, default=2, help="test episodes per task")
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-clips", type=int, default=96)
    parser.add_argument("--noise", type=float, default=0.1, help="the expert's action noise")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm.auto import tqdm

    from coco_rl.data.metaworld import collect_metaworld
    from coco_rl.data.trajectories import TrajectoryDataset
    from coco_rl.evaluation.simulator_reference import simulator_branches, simulator_reference
    from coco_rl.io import write_json

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scores_path = out / "scores.json"
    scores = json.loads(scores_path.read_text()) if scores_path.is_file() else {}
    settings = [parse_setting(t) for t in args.settings]
    protocol = {"test_episodes": args.test_episodes, "horizon": args.horizon, "max_clips": args.max_clips,
                "noise": args.noise}
    for s in tqdm(settings, desc="settings", disable=args.quiet):
        name = setting_name(s)
        if scores.get(name, {}).get("protocol") == protocol:
            continue
        start = time.perf_counter()
        root = out / name
        if not (root / "metadata.json").is_file():
            collect_metaworld(root, episodes_per_task=1, test_episodes_per_task=args.test_episodes,
                              noise=args.noise, action_repeat=s["repeat"], explore=s["explore"],
                              explore_hold=s["hold"], explore_scale=s["scale"], progress=False, overwrite=True)
        dataset = TrajectoryDataset(root, "test")
        branches, check = simulator_branches(dataset, horizon=args.horizon, max_clips=args.max_clips or None,
                                             progress=False)
        sim = simulator_reference(branches)
        scores[name] = {"setting": s, "protocol": protocol, "simulator": sim,
                        "replay_max_abs_diff": check["replay_max_abs_diff"],
                        "seconds": round(time.perf_counter() - start, 1)}
        write_json(scores_path, scores, indent=1)
    rows = [scores[setting_name(s)] for s in settings]
    lines = ["| action repeat | exploratory share | hold (steps) | dx, dy, dz scale | ARC_ref | ARC_inv | "
             "ARC_inv per step k | DE | clips |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s, sim = r["setting"], r["simulator"]
        lines.append(f"| {s['repeat']} | {s['explore']:g} | {s['hold']} | {s['scale']:g} | {sim['ARC_ref']:.3f} | "
                     f"{sim['ARC_inv']:.3f} | {' / '.join(f'{x:.2f}' for x in sim['ARC_inv_k'])} | "
                     f"{sim['DE']:.3f} | {sim['n_clips']} |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(table)
    _plot(rows, out / "arc_inv.png")
    return scores


def _plot(rows: list, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = plt.get_cmap("tab20").colors
    for i, r in enumerate(rows):
        k = range(1, len(r["simulator"]["ARC_inv_k"]) + 1)
        ax.plot(k, r["simulator"]["ARC_inv_k"], marker="o", color=colours[i % len(colours)],
                label=setting_name(r["setting"]))
        ax.set_xticks(list(k))
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("step k of the rollout")
    ax.set_ylabel("true simulator's delta ARC_inv")
    ax.set_title("MetaWorld: the true dynamics' ARC_inv per collection setting\n(r: action repeat, e: exploratory "
                 "share, h: hold, s: scale)", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


if __name__ == "__main__":
    main()
