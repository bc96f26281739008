"""The main job: Mini-SSMB (or a trajectory dataset) -> tokenizer -> world model (baseline / MSC2 / ASC2 / CoCo) ->
controllability evaluation, with resumable state and multi-process data parallelism.

:func:`run` prepares the data (generates Mini-SSMB if absent, or opens a trajectory dataset
given by path: MetaWorld collections, converted BAIR / RoboNet / VP2 files; the model's
action algebra is the one the dataset's metadata records), builds the model, then chains
four phases, each a function:

1. :func:`fit_tokenizer` -> a frozen tokenizer (from ``init``, ``tokenizer=``, reused from
   ``<out>/tokenizer``, or trained and saved there);
2. :func:`tokenize_stream` -> the training stream (and its mirror) as tokens, sampled as
   ``[B, T]`` clips by a TorchRL replay buffer (``SliceSampler``);
3. :func:`fit_world_model` -> the transformer trained with the chosen loss, evaluating ARC /
   DE (branch form on Mini-SSMB, delta form on trajectories) on the ``val`` split every
   ``eval.every`` steps (the curves; the ``test`` split is scored once, by phase 4) and
   saving ``<out>/train_state`` atomically (``resume=true`` continues from it and ends with
   the weights and optimiser state of the uninterrupted run: every step reseeds the global
   RNG from ``(seed, rank, step)``, see :func:`step_seed`);
4. :func:`finalise` -> final evaluation, ``<out>/checkpoint`` (loadable by
   ``CoCoWorldModelEnv``), ``metrics.json``, the scalars through TorchRL's logger of ``cfg.logger`` (CSV by default),
   ``curves.png`` and ``predictions.png``.

Under ``torchrun`` every process samples its own batches (seed + rank) and gradients are
averaged with ``torch.distributed.all_reduce`` (gloo on CPU, nccl on GPU); rank 0 writes.
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
from dataclasses import asdict
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDict
from tqdm.auto import tqdm

from ..data import MiniSSMB, make_mini_ssmb, open_dataset
from ..data.mini_ssmb import MiniSSMBConfig, add_val
from ..data.storage import load_metadata, slice_replay_buffer
from ..io import write_json
from ..loggers import log_scalars, make_logger
from ..cli import set_options
from ..models import CoCoWorldModel, WorldModelConfig, load_checkpoint, save_checkpoint
from ..objectives import TokenizerLoss, make_loss
from ..optim import TokenizerUpdater, WorldModelUpdater, warmup_cosine
from ..train_state import read_train_state, save_train_state
from .config import METAWORLD_COLLECTION, TrainConfig
from .decoder import refine_decoder
from ..evaluation import branch, delta, save_curves, spread_indices

__all__ = ["run", "train_tokenizer_only", "Distributed", "fit_tokenizer", "tokenize_stream", "fit_world_model", "finalise",
           "step_seed", "world_model_updater", "RESUMABLE"]

RESUMABLE = ("out", "resume", "progress", "logger", "steps", "save_every", "device", "data.dir", "eval.every",
             "eval.states", "eval.horizon", "eval.final_states", "eval.grid_states")
"""The options (dotted: nested) a resumed run may change: where it runs and writes, how long it
goes, how often it saves, and the evaluations (which score the model, never train it). Any other difference from
the train state's config is another run, and ``resume=true`` refuses it."""


class Distributed:
    """Rank, world size and device; a no-op outside ``torchrun``."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device(device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", local)
        self.device = dev
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def average_gradients(self, params) -> None:
        if self.world == 1:
            return
        for p in params:
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= self.world

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _dataset_root(cfg: TrainConfig) -> Path:
    if cfg.data.name in ("tiny", "small", "full"):
        suffix = "" if cfg.data.policy == "state" else f"_{cfg.data.policy}"  # a different policy is a different dataset
        return Path(cfg.data.dir) / f"mini_ssmb_{cfg.data.name}{suffix}"
    if cfg.data.name == "metaworld":
        return Path(cfg.data.dir) / "metaworld_explore50"
    return Path(cfg.data.name)


def prepare_data(cfg: TrainConfig, ddp: Distributed) -> Path:
    """The dataset's folder; a named dataset (Mini-SSMB's sizes, ``metaworld``) is generated
    there first when missing."""
    root = _dataset_root(cfg)
    if cfg.data.name in ("tiny", "small", "full") and ddp.main:
        sizes = {"tiny": MiniSSMBConfig.tiny(), "small": MiniSSMBConfig.small(), "full": MiniSSMBConfig.paper()}[cfg.data.name]
        if not (root / "metadata.json").exists():
            make_mini_ssmb(root, sizes.n_train, sizes.n_test, seed=0, n_val=sizes.n_val, policy=cfg.data.policy,
                           progress=cfg.progress)
        elif "val" not in load_metadata(root).get("splits", {}):  # written before Mini-SSMB had a val split
            add_val(root, sizes.n_val, progress=cfg.progress)
    if cfg.data.name == "metaworld" and ddp.main and not (root / "metadata.json").exists():
        # imported here: the simulator is the optional ``metaworld`` extra (its ImportError names it)
        from ..data import metaworld as metaworld_data

        metaworld_data.collect_metaworld(root, progress=cfg.progress, **METAWORLD_COLLECTION)
    ddp.barrier()
    return root


class _Data:
    """The train split, the held-out ones and how to evaluate on them: the curves
    (``eval.every``) score ``val``, the final evaluation ``test``; a missing one is an error."""

    def __init__(self, cfg: TrainConfig, root: Path):
        self.train = open_dataset(root, "train")
        self.branches = isinstance(self.train, MiniSSMB)
        self.horizon = cfg.eval.horizon or cfg.horizon  # rollout steps of the delta-form evaluation
        # the dataset's metadata names its action algebra; ``algebra=`` overrides it where a
        # dataset may hold several (trajectories), never for Mini-SSMB's fixed MiniGrid actions
        self.algebra = self.train.algebra_name if self.branches or cfg.data.algebra == "auto" else cfg.data.algebra
        if self.branches and cfg.data.algebra not in ("auto", self.algebra):
            raise ValueError(f"data.algebra={cfg.data.algebra!r}: {root} is a Mini-SSMB, its actions are {self.algebra!r}")
        self.test = open_dataset(root, "test")
        self.val = open_dataset(root, "val", needed_by=f"the curves (eval.every={cfg.eval.every}; 0 turns them off)") \
            if cfg.eval.every > 0 else None
        if self.branches:
            self.columns = branch.COLUMNS
            self.name, self.curve_name = "Mini-SSMB test split", "Mini-SSMB val split"
        else:
            self.columns = delta.COLUMNS
            self.name = f"{self.train.source} test split, delta form, K={self.horizon}"
            self.curve_name = self.name.replace("test split", "val split")

    def evaluate(self, model, n: int, progress: bool, split: str = "test") -> dict:
        """``split``: ``"val"`` (a curve's point) or ``"test"`` (the final evaluation)."""
        ds = {"val": self.val, "test": self.test}[split]
        if self.branches:
            return branch.evaluate(model, ds, spread_indices(len(ds), n), progress=progress, ceiling=split == "test")
        return delta.evaluate(model, ds, horizon=self.horizon, max_clips=n or None, progress=progress)

    def save_grid(self, model, rows: int, path: Path) -> Path:
        if self.branches:
            return branch.save_grid(model, self.test, branch.grid_indices(self.test, rows).tolist(), path)
        clips = self.test.clips(model.config.context_frames - 1 + self.horizon)
        return delta.save_grid(model, self.test, clips[spread_indices(len(clips), rows)], path)


def step_seed(seed: int, rank: int, step: int) -> int:
    """The seed of the global RNG at world-model step ``step`` of process ``rank``.

    Everything random in a step (the replay buffer's ``SliceSampler``, the loss's
    counterfactual actions, dropout) draws from the global generator, reseeded from
    ``(seed, rank, step)`` alone: a resumed run draws what the uninterrupted one drew, with
    no RNG state to save, whatever an evaluation consumed in between.

    Examples:
        >>> step_seed(0, 0, 5) == step_seed(0, 0, 5), step_seed(0, 0, 5) == step_seed(0, 1, 5)
        (True, False)
    """
    digest = hashlib.blake2b(f"{seed}/{rank}/{step}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1  # torch.manual_seed takes < 2**63 without wrapping


# ------------------------------------------------------------------ phase 1: tokenizer
def tokenizer_frames(data) -> torch.Tensor:
    """The frames of a transition split ``[N]`` a tokenizer trains on: each state's ``pixels``
    and the ``("next", "pixels")`` of the transitions that end an episode (``("next", "done")``),
    ``[N + episodes, 3, H, W]``. Only those final frames are no state's ``pixels``; on Mini-SSMB
    they are the only frames with the agent on the GOAL tile (stepping onto it ends the
    episode), which the world model must still predict.

    Examples:
        >>> from tensordict import TensorDict
        >>> px = torch.arange(3, dtype=torch.uint8).view(3, 1, 1, 1).expand(3, 3, 2, 2)
        >>> td = TensorDict({"pixels": px, "next": {"pixels": px + 1,
        ...                  "done": torch.tensor([[False], [True], [True]])}}, batch_size=[3])
        >>> tokenizer_frames(td)[:, 0, 0, 0].tolist()   # states 0, 1, 2 and the ends 2, 3
        [0, 1, 2, 2, 3]
    """
    frames = data["pixels"].contiguous()
    done = data.get(("next", "done"), None)
    last = data.get(("next", "pixels"), None)
    if done is None or last is None:
        return frames
    ends = done.reshape(len(done), -1).any(-1).nonzero().flatten()
    return torch.cat([frames, last[ends].contiguous()]) if len(ends) else frames


def train_tokenizer(cfg: TrainConfig, model: CoCoWorldModel, frames: torch.Tensor, ddp: Distributed, logger) -> dict:
    """``cfg.tokenizer.steps`` steps of the whole tokenizer on ``frames`` ``[N, 3, H, W]``."""
    tok = model.tokenizer.train()
    schedule = functools.partial(warmup_cosine, total=cfg.tokenizer.steps, peak=cfg.tokenizer.lr, warmup=cfg.optim.warmup)
    updater = TokenizerUpdater(TokenizerLoss(tok), lr=cfg.tokenizer.lr, schedule=schedule,
                               average_gradients=ddp.average_gradients)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + ddp.rank)
    start = time.perf_counter()
    bar = tqdm(range(cfg.tokenizer.steps), desc="tokenizer", disable=not (cfg.progress and ddp.main))
    for step in bar:
        out = updater.update_frames(frames, cfg.tokenizer.batch, gen)
        if step % 50 == 0 or step == cfg.tokenizer.steps - 1:
            psnr = float(out["psnr"])  # one host sync per 50 steps
            bar.set_postfix(psnr=f"{psnr:.1f}")
            if ddp.main:
                logger.log_scalar("tokenizer/psnr_train", psnr, step=step)
    tok.eval()
    return {"tokenizer_steps": cfg.tokenizer.steps, "tokenizer_seconds": time.perf_counter() - start}


def world_model_config(cfg: TrainConfig, algebra: str) -> WorldModelConfig:
    """The world model ``cfg`` trains for an ``algebra``'s actions (what its checkpoint's config
    holds): ``cfg.model`` with that algebra, a copy.

    Examples:
        >>> from coco_rl.training import parse_overrides
        >>> c = world_model_config(parse_overrides(["preset=metaworld"]), "metaworld")
        >>> c.context_frames, c.transformer.max_frames, c.tokenizer.encoder_kernel, c.transformer.readout
        (2, 4, 1, 'mean')
    """
    return set_options(cfg.model, {"algebra": algebra})


def build_model(cfg: TrainConfig, data: _Data, ddp: Distributed) -> tuple[CoCoWorldModel, dict]:
    """The world model of ``cfg`` for ``data``'s algebra, warm-started from ``cfg.init`` when given."""
    model = CoCoWorldModel(world_model_config(cfg, data.algebra), device=ddp.device)
    meta = {}
    if cfg.init:
        init = load_checkpoint(cfg.init)
        if init.config != model.config:
            raise ValueError(f"init={cfg.init}: its world-model config {init.config} differs from this run's {model.config}")
        model.load_state_dict(init.state_dict())
        meta["init"] = cfg.init
    return model, meta


def fit_tokenizer(cfg: TrainConfig, model: CoCoWorldModel, data: _Data, ddp: Distributed, logger) -> dict:
    """Phase 1: a trained, frozen ``model.tokenizer``: from ``init``, from ``cfg.tokenizer.init``,
    reused from ``<out>/tokenizer``, or trained (and saved there). Returns its metadata."""
    tok_path = Path(cfg.out) / "tokenizer"
    meta: dict = {}
    if cfg.init:
        meta["tokenizer"] = f"from init {cfg.init}"
    elif cfg.tokenizer.init:
        model.tokenizer.load_state_dict(load_checkpoint(cfg.tokenizer.init).tokenizer.state_dict())
        meta["tokenizer"] = f"loaded from {cfg.tokenizer.init}"
    elif (tok_path / "config.json").exists():
        model.tokenizer.load_state_dict(load_checkpoint(tok_path).tokenizer.state_dict())
        meta["tokenizer"] = "reused"
    else:
        frames = tokenizer_frames(data.train.data)  # uint8 in memory: random access is cheap
        meta.update(train_tokenizer(cfg, model, frames, ddp, logger))
        if cfg.tokenizer.decoder_steps:
            meta.update(refine_decoder(model.tokenizer, frames, cfg.tokenizer.decoder_steps,
                                       lr=cfg.tokenizer.decoder_lr, batch=cfg.tokenizer.batch, warmup=cfg.optim.warmup,
                                       seed=cfg.seed * 1000 + 7 + ddp.rank,
                                       average_gradients=ddp.average_gradients, progress=cfg.progress and ddp.main))
        if ddp.main:
            save_checkpoint(model, tok_path, training={"phase": "tokenizer", **meta})
    ddp.barrier()
    for p in model.tokenizer.parameters():
        p.requires_grad_(False)
    model.tokenizer.eval()
    return meta


# ------------------------------------------------------------------ phase 2: token stream
@torch.no_grad()
def tokenize_stream(model: CoCoWorldModel, ds: MiniSSMB, device, progress: bool, batch: int = 512) -> TensorDict:
    """Phase 2: the factual stream with tokens of every frame and of its width-flipped mirror."""
    n = len(ds)
    keys = {"tokens": "pixels", ("next", "tokens"): ("next", "pixels")}
    out = {k: torch.empty(n, model.tokens_per_frame, dtype=torch.long) for k in keys}
    out.update({("mirror_tokens" if k == "tokens" else ("next", "mirror_tokens")): torch.empty_like(v) for k, v in out.items()})
    for start in tqdm(range(0, n, batch), desc="tokenize", disable=not progress):
        sl = slice(start, min(start + batch, n))
        for tok_key, px_key in keys.items():
            px = ds.data[px_key][sl].to(device)
            mirror_key = "mirror_tokens" if tok_key == "tokens" else ("next", "mirror_tokens")
            out[tok_key][sl] = model.encode(px).cpu()
            out[mirror_key][sl] = model.encode(px.flip(-1)).cpu()
    td = ds.data.select("action", "episode", "step", ("next", "reward"), ("next", "terminated"), ("next", "done")).to_tensordict()
    for k, v in out.items():
        td[k] = v
    return td


# ------------------------------------------------------------------ phase 3: world model
def world_model_updater(cfg: TrainConfig, model: CoCoWorldModel, loss_fn, ddp: Distributed | None = None) -> WorldModelUpdater:
    """The main job's transformer step for ``cfg``: AdamW at ``cfg.optim.lr`` with ``cfg.optim.weight_decay``,
    linear warm-up over ``cfg.optim.warmup`` steps then cosine decay over ``cfg.steps``, the gradient
    norm clipped at 1, gradients averaged across ``ddp``'s processes."""
    schedule = functools.partial(warmup_cosine, total=cfg.steps, peak=cfg.optim.lr, warmup=cfg.optim.warmup)
    return WorldModelUpdater(model, loss_fn, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, schedule=schedule,
                             average_gradients=ddp.average_gradients if ddp is not None else None)


def _save_state(path: Path, cfg: TrainConfig, model: CoCoWorldModel, updater: WorldModelUpdater, history: list,
                meta: dict, seconds: float) -> None:
    """``<out>/train_state`` after ``updater.step`` steps; ``seconds``: the training time up to
    there, summed over the run's resumes."""
    save_train_state(path, config=asdict(cfg), models={"model": model}, optimizers={"transformer": updater.optimizer},
                     progress={"step": updater.step, "history": history, "meta": meta, "train_seconds": seconds})


def _saves_at(cfg: TrainConfig, step: int) -> bool:
    """Whether the train state is saved after ``step`` steps (not the last: that one always is)."""
    return any(every > 0 and step % every == 0 for every in (cfg.eval.every, cfg.save_every))


def fit_world_model(cfg: TrainConfig, model: CoCoWorldModel, data: _Data, stream: TensorDict, ddp: Distributed,
                    logger, meta: dict) -> dict:
    """Phase 3: ``cfg.steps`` optimisation steps of ``model.transformer`` on clips of ``stream``,
    evaluating every ``eval.every`` steps and saving ``<out>/train_state`` (resumed from when
    ``cfg.resume``, if its options are this run's up to :data:`RESUMABLE`). Returns
    ``{"history", "train_seconds"}`` and ``"resumed_from"`` on a resume."""
    slice_len = cfg.model.context_frames - 1 + cfg.horizon
    rb = slice_replay_buffer(stream, cfg.optim.batch, slice_len)
    updater = world_model_updater(cfg, model, make_loss(cfg.loss, model, cfg.horizon), ddp)
    state_path = Path(cfg.out) / "train_state"
    start, history, info, before = 0, [], {}, 0.0
    if cfg.resume and (state_path / "state.json").exists():
        state = read_train_state(state_path, config=asdict(cfg), ignore=RESUMABLE)
        state.load_model("model", model)
        state.load_optimizer("transformer", updater.optimizer)
        start, history, before = state.progress["step"], state.progress["history"], state.progress["train_seconds"]
        updater.step = info["resumed_from"] = start

    def evaluate(step):
        table = data.evaluate(model, cfg.eval.states, progress=False, split="val")
        history.append({"step": step, **{k: table[k] for k in data.columns}})
        log_scalars(logger, "eval", {k: table[k] for k in data.columns}, step=step)

    model.train()
    t_train = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), desc=f"world model ({cfg.loss.kind})", initial=start, total=cfg.steps,
               disable=not (cfg.progress and ddp.main))
    for step in bar:
        if ddp.main and cfg.eval.every > 0 and step % cfg.eval.every == 0 and not any(h["step"] == step for h in history):
            evaluate(step)
            model.train()
        torch.manual_seed(step_seed(cfg.seed, ddp.rank, step))  # per-rank batches, the same after a resume
        losses = updater.update(rb.sample().to(ddp.device))
        if ddp.main and (step % 25 == 0 or step == cfg.steps - 1):
            scalars = {k: float(v) for k, v in losses.items()}
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            bar.set_postfix(loss=f"{float(total):.3f}", acc=f"{scalars['token_acc_ref']:.3f}")
            for k, v in scalars.items():
                logger.log_scalar(f"train/{k}", v, step=step)
        if ddp.main and step + 1 < cfg.steps and _saves_at(cfg, step + 1):
            _save_state(state_path, cfg, model, updater, history, meta, before + time.perf_counter() - t_train)
    # the whole run's training time: a resumed run adds what it had trained before
    info["train_seconds"] = before + time.perf_counter() - t_train
    if ddp.main:
        _save_state(state_path, cfg, model, updater, history, meta, info["train_seconds"])
    info["history"] = history
    return info


# ------------------------------------------------------------------ phase 4: finalise
def finalise(cfg: TrainConfig, model: CoCoWorldModel, data: _Data, history: list, meta: dict, logger) -> dict:
    """Phase 4 (rank 0): the final evaluation, ``<out>/checkpoint``, the plots and
    ``<out>/metrics.json``; returns what ``metrics.json`` holds."""
    out = Path(cfg.out)
    final = data.evaluate(model, cfg.eval.final_states, progress=cfg.progress)
    if data.val is not None and (not history or history[-1]["step"] != cfg.steps):  # the curve ends on val too
        point = data.evaluate(model, cfg.eval.states, progress=False, split="val")
        history.append({"step": cfg.steps, **{k: point[k] for k in data.columns}})
    log_scalars(logger, "final", {k: final[k] for k in data.columns}, step=cfg.steps)
    ckpt = save_checkpoint(model, out / "checkpoint", training={k: v for k, v in meta.items() if k != "dataset_stats"})
    save_curves(history, out / "curves.png", title=f"{cfg.loss.kind}: ARC and DE on the {data.curve_name}")
    data.save_grid(model, cfg.eval.grid_states, out / "predictions.png")
    result = {"final": final, "history": history, "meta": meta, "checkpoint": str(ckpt),
              "columns": list(data.columns), "evaluated_on": data.name}
    write_json(out / "metrics.json", result, default=float)
    return result


def _setup(cfg: TrainConfig):
    """The data, the freshly seeded model, its tokenizer fitted (phase 1), the logger and the metadata so far."""
    ddp = Distributed(cfg.device)
    torch.manual_seed(cfg.seed)  # the model's initial weights
    out = Path(cfg.out)
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
    root = prepare_data(cfg, ddp)
    data = _Data(cfg, root)
    logger = make_logger(cfg.logger, out) if ddp.main else None
    model, meta = build_model(cfg, data, ddp)
    meta = {"config": asdict(cfg), "dataset": str(root), "world_size": ddp.world, **meta}
    meta.update(fit_tokenizer(cfg, model, data, ddp, logger))
    return ddp, data, model, logger, meta


def train_tokenizer_only(cfg: TrainConfig) -> Path:
    """Phase 1 alone, so that several runs can start from one tokenizer at once
    (``tokenizer.init=<path>``): returns the checkpoint holding ``cfg``'s tokenizer, ``<out>/tokenizer``
    when trained (for ``cfg``'s data and seed) or reused there, else ``cfg.init`` / ``cfg.tokenizer.init``."""
    ddp, *_ = _setup(cfg)
    ddp.barrier()
    ddp.close()
    return Path(cfg.init or cfg.tokenizer.init or Path(cfg.out) / "tokenizer")


def run(cfg: TrainConfig) -> dict:
    """Run the main job; returns the final metrics (also written to ``<out>/metrics.json``)."""
    t_start = time.perf_counter()
    ddp, data, model, logger, meta = _setup(cfg)
    stream = tokenize_stream(model, data.train, ddp.device, cfg.progress and ddp.main)
    fit = fit_world_model(cfg, model, data, stream, ddp, logger, meta)
    if "resumed_from" in fit:
        meta["resumed_from"] = fit["resumed_from"]
    result = {}
    if ddp.main:
        meta.update(train_seconds=fit["train_seconds"], total_seconds=time.perf_counter() - t_start,
                    steps=cfg.steps, loss=cfg.loss.kind, dataset_stats=data.train.stats)
        result = finalise(cfg, model, data, fit["history"], meta, logger)
    ddp.barrier()
    ddp.close()
    return result


def describe_objective(cfg: TrainConfig) -> str:
    """One line naming the objective, its terms and the protocol that produced a model."""
    loss, kind = cfg.loss.effective(), cfg.loss.kind
    extra = [f"decoded pixels x{loss.lambda_pix:g}"] if loss.lambda_pix > 0 else []
    if loss.lambda_reward != 1.0:
        extra.append(f"reward x{loss.lambda_reward:g}")
    if kind == "baseline":
        terms = " + ".join(["reference cross-entropy", *extra]) if extra else "reference cross-entropy only"
    else:
        parts = ["reference", *extra]
        if loss.lambda_zero > 0:
            parts.append(f"zero x{loss.lambda_zero:g}")
        if loss.lambda_cyc > 0:
            how = f"from the {'true frame' if loss.cycle_context == 'true' else 'greedy rollout'}"
            parts.append(f"cycle x{loss.lambda_cyc:g} ({how}, target {loss.cycle_target})")
        if loss.lambda_mir > 0:
            parts.append(f"mirror x{loss.lambda_mir:g}")
        terms = " + ".join(parts)
        if loss.cf_fraction < 1:
            terms += f"; counterfactual branches on {loss.cf_fraction:g} of each batch"
        if loss.cf_warmup > 0:
            terms += f"; ramp over {loss.cf_warmup} steps"
    protocol = f"fine-tuned from {cfg.init}" if cfg.init else "from scratch"
    tf = cfg.model.transformer
    return (f"objective: {kind} ({terms}); protocol: {protocol}, {cfg.steps} steps of batch {cfg.optim.batch}, "
            f"{tf.decoding} decoding, {tf.readout} readout")


def format_table(final: dict, columns=branch.COLUMNS) -> str:
    widths = [max(13, len(c) + 2) for c in columns]
    head = "".join(f"{c:>{w}}" for c, w in zip(columns, widths))
    row = "".join(f"{final[c]:>{w}.4f}" for c, w in zip(columns, widths))
    return f"{head}\n{row}"
