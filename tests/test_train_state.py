"""The train state (``coco_rl.train_state``): a round trip, the config check, the old layout, atomic saves."""

import json

import pytest
import torch

from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.models.checkpoint import CheckpointError
from coco_rl.train_state import read_train_state, save_train_state


def _model(seed):
    torch.manual_seed(seed)
    return CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1))


def _save(path, config, model, progress=None, **kw):
    net = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.ones(1, 2)).sum().backward()
    opt.step()
    save_train_state(path, config=config, progress=progress or {"step": 3, "history": [{"step": 0}]},
                     models={"model": model}, tensors={"extra": {"r": torch.tensor([1.0, 2.0])}},
                     optimizers={"adam": opt}, **kw)
    return net, opt


def test_round_trip_restores_every_part_without_drawing_random_numbers(tmp_path):
    a, b = _model(0), _model(1)
    net, opt = _save(tmp_path / "s", {"seed": 0, "model": {"size": "tiny"}}, a,
                     folders={"notes": lambda p: (p.mkdir(), (p / "n.txt").write_text("hi"))})
    state = read_train_state(tmp_path / "s", config={"seed": 0, "model": {"size": "tiny"}})
    rng = torch.get_rng_state()
    state.load_model("model", b)
    assert torch.equal(torch.get_rng_state(), rng)  # loaded in place: no model built, nothing drawn
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    fresh = torch.optim.Adam(net.parameters(), lr=5.0)
    state.load_optimizer("adam", fresh)
    assert torch.equal(fresh.state[net.weight]["exp_avg"], opt.state[net.weight]["exp_avg"])
    assert torch.equal(state.tensors("extra")["r"], torch.tensor([1.0, 2.0]))
    assert (state.folder("notes") / "n.txt").read_text() == "hi"
    assert state.progress == {"step": 3, "history": [{"step": 0}]}
    with pytest.raises(KeyError, match=r"holds no tensor 'agent' \(its tensors: \['extra'\]\)"):
        state.tensors("agent")
    with pytest.raises(CheckpointError, match="holds another world model: transformer.max_frames=2 there, 3 here"):
        state.load_model("model", CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2)))


def test_another_config_is_refused_naming_each_option(tmp_path):
    _save(tmp_path / "s", {"seed": 0, "out": "a", "loss": {"lambda_mir": 0.1, "levels": (8, 5)}}, _model(0))
    same = {"seed": 0, "out": "b", "loss": {"lambda_mir": 0.1, "levels": (8, 5)}}
    assert read_train_state(tmp_path / "s", config=same, ignore=("out",)).progress["step"] == 3
    with pytest.raises(ValueError, match=r"another configuration \(loss.lambda_mir=0.1 there, 0.3 here, "
                                         r"out='a' there, 'b' here\); resume=false"):
        read_train_state(tmp_path / "s", config={**same, "loss": {"lambda_mir": 0.3, "levels": (8, 5)}})
    # an option added since the state was written ran at its default
    newer = {**same, "lambda_pix": 0.0}
    assert read_train_state(tmp_path / "s", config=newer, ignore=("out",), defaults={"lambda_pix": 0.0})
    with pytest.raises(ValueError, match=r"lambda_pix=0.0 there, 1.0 here"):
        read_train_state(tmp_path / "s", config={**same, "lambda_pix": 1.0}, ignore=("out",), defaults={"lambda_pix": 0.0})


def test_a_state_of_the_earlier_layout_says_what_to_do(tmp_path):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "state.json").write_text(json.dumps({"step": 500, "history": [], "meta": {}}))
    with pytest.raises(ValueError, match="earlier layout .* finish that run with the coco_rl version that wrote it"):
        read_train_state(tmp_path / "old", config={})
    with pytest.raises(ValueError, match="train state missing: .*nothing.state.json"):
        read_train_state(tmp_path / "nothing", config={})


def test_an_interrupted_save_leaves_the_previous_state(tmp_path):
    _save(tmp_path / "s", {"seed": 0}, _model(0), progress={"step": 1})

    def die(folder):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path / "s", {"seed": 0}, _model(0), progress={"step": 2}, folders={"buffer": die})
    assert read_train_state(tmp_path / "s", config={"seed": 0}).progress == {"step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["s"]  # no temporary folder left behind
    with pytest.raises(ValueError, match=r"progress keys \['config'\] are the train state's own"):
        _save(tmp_path / "s", {"seed": 0}, _model(0), progress={"config": 1})
