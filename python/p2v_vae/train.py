"""Training of the Pyramid VAE (paper appendix D, table 9).

Input: token files (see :mod:`p2v_vae.dataset`). Output, in the run folder ``out``:
``config.json``, ``log.jsonl`` (one line per step: stage, loss terms averaged over processes,
learning rate, gradient norm, seconds), ``val.jsonl`` (per stage and overall), ``checkpoints/``
(the last ``keep_checkpoints``; training resumes from the newest) and ``loss.png`` at the end.

Each step picks one stage R with probabilities proportional to the stage weights (5:3:2 for
32:16:8), restricted to the stages the data has; process 0 draws it and broadcasts it, so every
process of a ``torchrun`` job trains the same stage (paper: "the selected stage is synchronized
across processes"). Every process takes its own ``batch_size`` shapes of the epoch's shuffled
order and draws ``block_batch`` blocks of stage R from them (or that stage's own count,
``stage_block_batch``: a 32^3 block costs 64 times an 8^3 one). AdamW, a cosine schedule over all
steps, gradient clipping at norm 1, FP32, seed 1234.

Determinism: the shape order, the stage, the blocks and the sampling noise of step ``s`` are
functions of (seed, rank, s) alone, so a run resumed from a checkpoint continues exactly as an
uninterrupted run would.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from .dataset import BlockDataset
from .losses import LossWeights, block_metrics, vae_loss
from .model import (
    LATENT_CHANNELS,
    PAPER_ENCODER_WIDTHS,
    ModelConfig,
    PyramidVAE,
    derived_decoder_widths,
    parameter_count,
)

#: Paper table 9.
PAPER_STAGES = (32, 16, 8)
PAPER_STAGE_WEIGHTS = (5.0, 3.0, 2.0)


@dataclass
class TrainConfig:
    """Everything a run depends on; the defaults are the paper's (table 9)."""

    train: list[str] = field(default_factory=list)
    val: list[str] = field(default_factory=list)
    blocks_per_axis: int | None = None
    block_size: int | None = None
    init: str | None = None
    encoder_widths: tuple[int, ...] = PAPER_ENCODER_WIDTHS
    decoder_widths: tuple[int, ...] | None = None
    latent_channels: int = LATENT_CHANNELS
    stages: tuple[int, ...] = PAPER_STAGES
    stage_weights: tuple[float, ...] = PAPER_STAGE_WEIGHTS
    epochs: int = 500
    batch_size: int = 2
    block_batch: int = 64
    #: Blocks per step of each stage, in the order of ``stages``; None: ``block_batch`` for all.
    stage_block_batch: tuple[int, ...] | None = None
    lr: float = 5e-6
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 1234
    val_every_epochs: int = 5
    val_blocks: int = 64
    checkpoint_every: int = 20_000
    keep_checkpoints: int = 10
    log_every: int = 10
    loss: LossWeights = field(default_factory=LossWeights)

    def model_config(self) -> ModelConfig:
        """The network these options describe."""
        dec = self.decoder_widths or derived_decoder_widths(tuple(self.encoder_widths))
        return ModelConfig(
            encoder_widths=tuple(self.encoder_widths), decoder_widths=tuple(dec), latent_channels=self.latent_channels
        )

    def blocks_per_step(self, res: int) -> int:
        """Blocks per step and process of stage ``res``."""
        if self.stage_block_batch is None:
            return self.block_batch
        return self.stage_block_batch[self.stages.index(res)]

    def to_dict(self) -> dict:
        """JSON form (tuples as lists)."""
        d = asdict(self)
        d["loss"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["loss"].items()}
        return json.loads(json.dumps(d))

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        loss = d.pop("loss", {})
        loss = LossWeights(**{k: tuple(v) if isinstance(v, list) else v for k, v in loss.items()})
        tuples = {"encoder_widths", "decoder_widths", "stages", "stage_weights", "stage_block_batch"}
        d = {k: tuple(v) if k in tuples and v is not None else v for k, v in d.items()}
        return TrainConfig(loss=loss, **d)


def _mix(*xs: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence, stable across platforms)."""
    return int(np.random.SeedSequence([int(x) for x in xs]).generate_state(1, dtype=np.uint64)[0] >> 1)


class Distributed:
    """The process group of a torchrun job, or a single process."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
        if torch.cuda.is_available():
            torch.cuda.set_device(self.local_rank)
            self.device = torch.device("cuda", self.local_rank)
        else:
            self.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def broadcast_int(self, value: int) -> int:
        """Process 0's ``value`` on every process."""
        if not self.enabled:
            return value
        t = torch.tensor([value], dtype=torch.int64, device=self.device)
        dist.broadcast(t, src=0)
        return int(t.item())

    def mean(self, values: dict) -> dict:
        """The mean over processes of a dict of floats."""
        if not self.enabled:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist())}

    def barrier(self):
        if self.enabled:
            dist.barrier()

    def close(self):
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


def choose_stage(cfg: TrainConfig, available: list[int], step: int) -> int:
    """Stage of ``step``: one of ``available`` with probability proportional to its weight."""
    weights = np.array([cfg.stage_weights[cfg.stages.index(r)] for r in available], dtype=np.float64)
    rng = np.random.default_rng(_mix(cfg.seed, step, 0x57A6E))
    return int(available[rng.choice(len(available), p=weights / weights.sum())])


def epoch_shapes(n_shapes: int, cfg: TrainConfig, ddp: Distributed, step: int, steps_per_epoch: int) -> list[int]:
    """The shapes this process trains on at ``step``: its share of the epoch's shuffled order
    (the order wraps around so that every process gets ``batch_size`` shapes each step)."""
    epoch, within = divmod(step, steps_per_epoch)
    order = np.random.default_rng(_mix(cfg.seed, epoch, 0x0DE4)).permutation(n_shapes)
    start = (within * ddp.world + ddp.rank) * cfg.batch_size
    return [int(order[i % n_shapes]) for i in range(start, start + cfg.batch_size)]


def cosine_lr(step: int, total: int) -> float:
    """Cosine annealing factor from 1 at step 0 to 0 at ``total``."""
    return 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


def checkpoints(out: Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    return sorted((out / "checkpoints").glob("step_*.pt"))


def save_checkpoint(out: Path, model, opt, sched, step: int, cfg: TrainConfig, keep: int):
    """Writes ``checkpoints/step_N.pt`` atomically and keeps the newest ``keep``."""
    folder = out / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{step:09d}.pt"
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "step": step,
            "config": cfg.to_dict(),
            "model_config": cfg.model_config().to_dict(),
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
        },
        tmp,
    )
    os.replace(tmp, path)
    for old in checkpoints(out)[:-keep]:
        old.unlink()
    return path


def load_model(checkpoint: str | Path, map_location="cpu") -> tuple[PyramidVAE, dict]:
    """The model of a checkpoint (in eval mode) and the checkpoint dict."""
    ck = torch.load(checkpoint, map_location=map_location, weights_only=False)
    model = PyramidVAE(ModelConfig(**ck["model_config"]))
    model.load_state_dict(ck["model"])
    return model.eval(), ck


def init_weights(model: PyramidVAE, init: str | Path, device, verbose: bool = True) -> list[str]:
    """Loads the weights of ``init`` into ``model``: a checkpoint (every weight), or an exported
    model folder (the weights of its stages, e.g. a stage-8 model's trunk, which stages 16 and 32
    share; the other stages' branches keep their fresh initialization). Returns the names of the
    parameters that were not loaded. Every loaded tensor must have the shape of this network's
    (widths the exported stages do not use, e.g. a stage-8 model's finest ones, may differ)."""
    init = Path(init)
    if init.is_dir():
        from .export import exported_weights

        _, weights = exported_weights(init)
        state = model.state_dict()
        unknown = sorted(set(weights) - set(state))
        if unknown:
            raise ValueError(f"{init} has weights this network lacks: {unknown[:3]}")
        bad = [k for k, v in weights.items() if v.shape != state[k].shape]
        if bad:
            raise ValueError(
                f"{init}: {bad[0]} is {list(weights[bad[0]].shape)}, this network's {list(state[bad[0]].shape)}"
            )
        missing = sorted(set(state) - set(weights))
        model.load_state_dict({**state, **{k: v.to(device) for k, v in weights.items()}})
        if verbose:
            print(f"init: {len(weights)} tensors from {init}, {len(missing)} fresh", flush=True)
        return missing
    ck = torch.load(init, map_location=device, weights_only=False)
    model.load_state_dict(ck["model"])
    return []


@torch.no_grad()
def validate(model: PyramidVAE, val: dict[int, torch.Tensor], cfg: TrainConfig) -> dict:
    """Loss terms and block metrics per stage (posterior mean decoded) and their weighted mean."""
    model.eval()
    out: dict = {}
    for r, x in val.items():
        rows = []
        for chunk in torch.split(x, cfg.blocks_per_step(r)):
            pred, mean, logvar = model(chunk, r, sample=False)
            _, terms = vae_loss(pred, chunk, mean, logvar, cfg.loss)
            rows.append(({**terms, **block_metrics(pred, chunk)}, len(chunk)))
        n = sum(c for _, c in rows)
        out[str(r)] = {k: sum(v[k] * c for v, c in rows) / n for k in rows[0][0]}
    weights = {str(r): cfg.stage_weights[cfg.stages.index(r)] for r in val}
    total = sum(weights.values())
    if out:
        out["overall"] = {k: sum(out[s][k] * w for s, w in weights.items()) / total for k in out[next(iter(weights))]}
    model.train()
    return out


def train_step(net, opt, sched, x: torch.Tensor, res: int, cfg: TrainConfig) -> tuple[dict, float]:
    """One optimizer step on block batch ``x`` of stage ``res``: loss terms (before the step) and
    the gradient norm before clipping."""
    pred, mean, logvar = net(x, res)
    loss, terms = vae_loss(pred, x, mean, logvar, cfg.loss)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip))
    opt.step()
    sched.step()
    return terms, grad_norm


def train(cfg: TrainConfig, out: str | Path, max_steps: int | None = None, threads: int | None = None) -> dict:
    """Runs (or resumes) training into ``out``; returns the last logged losses.

    ``max_steps`` stops early without changing the schedule (which spans ``epochs``);
    ``threads`` sets torch's CPU threads per process.
    """
    out = Path(out)
    ddp = Distributed()
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    data = BlockDataset(cfg.train, cfg.blocks_per_axis, block_size=cfg.block_size)
    val_data = BlockDataset(cfg.val, cfg.blocks_per_axis, block_size=cfg.block_size) if cfg.val else None
    avail = [r for r in cfg.stages if r in data.stages()]
    if not avail:
        raise ValueError(f"the training files have no blocks of the stages {cfg.stages} (they have {data.stages()})")
    steps_per_epoch = math.ceil(len(data) / (ddp.world * cfg.batch_size))
    total_steps = cfg.epochs * steps_per_epoch
    stop = min(total_steps, max_steps) if max_steps else total_steps

    model = PyramidVAE(cfg.model_config()).to(ddp.device)
    channels_last = ddp.device.type == "cpu"
    if channels_last:
        # 3-D convolutions on the CPU run about 2x faster channels-last (oneDNN).
        model = model.to(memory_format=torch.channels_last_3d)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_lr(s, total_steps))
    step = 0
    existing = checkpoints(out)
    if existing:
        ck = torch.load(existing[-1], map_location=ddp.device, weights_only=False)
        if ck["config"] != cfg.to_dict():
            raise ValueError(f"{existing[-1]} was made with another configuration; use a new output folder")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step = ck["step"]
    elif cfg.init:
        # Fine-tuning: the weights of another run, a new optimizer and schedule.
        init_weights(model, cfg.init, ddp.device, ddp.main)
    net = model
    if ddp.enabled:
        # Each stage uses a different subset of the branches and heads.
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[ddp.local_rank] if ddp.device.type == "cuda" else None, find_unused_parameters=True
        )

    val_tensors: dict[int, torch.Tensor] = {}
    if val_data is not None and ddp.main:
        for r in avail:
            x = val_data.fixed_blocks(r, cfg.val_blocks, _mix(cfg.seed, r, 0x7A1))
            if x is not None:
                val_tensors[r] = torch.from_numpy(x).to(ddp.device)
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        print(
            f"p2v-vae train: {len(data)} shapes, stages {avail}, {parameter_count(model):,} parameters, "
            f"{ddp.world} process(es), steps {step}..{stop} of {total_steps} ({steps_per_epoch}/epoch)",
            flush=True,
        )
    log = open(out / "log.jsonl", "a") if ddp.main else None
    last: dict = {}
    t_start = time.time()
    first_step = step
    model.train()
    while step < stop:
        t0 = time.time()
        res = ddp.broadcast_int(choose_stage(cfg, avail, step))
        shapes = epoch_shapes(len(data), cfg, ddp, step, steps_per_epoch)
        rng = np.random.default_rng(_mix(cfg.seed, ddp.rank, step, 0xB10C))
        x = torch.from_numpy(data.batch(shapes, res, cfg.blocks_per_step(res), rng)).to(ddp.device)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d)
        torch.manual_seed(_mix(cfg.seed, ddp.rank, step, 0x2015E))
        terms, grad_norm = train_step(net, opt, sched, x, res, cfg)
        step += 1
        terms = ddp.mean({**terms, "blocks": float(len(x))})
        last = {"step": step, "epoch": (step - 1) // steps_per_epoch, "stage": res, "processes": ddp.world, **terms}
        last.update(lr=opt.param_groups[0]["lr"], grad_norm=grad_norm, seconds=time.time() - t0)
        if log:
            log.write(json.dumps(last) + "\n")
            log.flush()
            if step % cfg.log_every == 0 or step == stop:
                rate = (time.time() - t_start) / (step - first_step)
                print(
                    f"step {step}/{stop} epoch {last['epoch']} stage {res}: loss {terms['loss']:.4f} "
                    f"(xyz {terms['xyz']:.4f} empty {terms['empty']:.4f} sign {terms['sign']:.4f} "
                    f"kl {terms['kl']:.3f}) lr {last['lr']:.2e} {rate:.2f} s/step, "
                    f"eta {rate * (stop - step) / 60:.1f} min",
                    flush=True,
                )
        epoch_end = step % steps_per_epoch == 0 and (step // steps_per_epoch) % max(cfg.val_every_epochs, 1) == 0
        if val_tensors and (epoch_end or step == stop):
            v = validate(model, val_tensors, cfg)
            with open(out / "val.jsonl", "a") as f:
                f.write(json.dumps({"step": step, **v}) + "\n")
            o = v["overall"]
            print(
                f"  val step {step}: loss {o['loss']:.4f} occupancy IoU {o['occupancy_iou']:.3f} "
                f"sign acc {o['sign_accuracy']:.3f} offset L1 {o['offset_l1']:.3f}",
                flush=True,
            )
        if ddp.main and (step % cfg.checkpoint_every == 0 or step == stop):
            save_checkpoint(out, model, opt, sched, step, cfg, cfg.keep_checkpoints)
        ddp.barrier()
    if log:
        log.close()
        from .plot import plot_run

        plot_run(out)
    ddp.close()
    return last


def parse_ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(","))


def parse_floats(s: str) -> tuple[float, ...]:
    return tuple(float(x) for x in s.split(","))


def add_arguments(p: argparse.ArgumentParser):
    """The options of ``p2v-vae train`` (defaults: paper table 9)."""
    d = TrainConfig()
    p.add_argument("--train", nargs="+", required=True, help=".p2v files or folders (one shape per stem)")
    p.add_argument("--val", nargs="*", default=[], help="validation .p2v files or folders")
    p.add_argument("--out", required=True, help="run folder: config, logs, checkpoints, loss.png")
    p.add_argument("--blocks-per-axis", type=int, default=None, help="macro-blocks per axis (default r_max/32 per file)")
    p.add_argument(
        "--block-size", type=int, default=None, help="instead of --blocks-per-axis: r_max/N blocks per axis in each file"
    )
    p.add_argument("--init", default=None, help="checkpoint whose weights start the run (fine-tuning; new optimizer)")
    p.add_argument("--widths", type=parse_ints, default=d.encoder_widths, help="encoder widths (paper 32,64,128,256)")
    p.add_argument(
        "--decoder-widths", type=parse_ints, default=None, help="decoder widths (default 2*w4,w4,w3,w2: 512,256,128,64)"
    )
    p.add_argument("--latent-channels", type=int, default=d.latent_channels)
    p.add_argument("--stages", type=parse_ints, default=d.stages)
    p.add_argument("--stage-weights", type=parse_floats, default=d.stage_weights)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="shapes per step and process")
    p.add_argument("--block-batch", type=int, default=d.block_batch, help="blocks per step and process")
    p.add_argument(
        "--stage-block-batch",
        type=parse_ints,
        default=None,
        help="blocks per step and process of each stage, in --stages order (default: --block-batch)",
    )
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=float, default=d.grad_clip)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--val-every-epochs", type=int, default=d.val_every_epochs)
    p.add_argument("--val-blocks", type=int, default=d.val_blocks, help="validation blocks per stage")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="steps")
    p.add_argument("--keep-checkpoints", type=int, default=d.keep_checkpoints)
    p.add_argument("--log-every", type=int, default=d.log_every, help="steps between progress lines")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this step (the schedule is unchanged)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    """The configuration of parsed ``train`` options."""
    if len(a.stages) != len(a.stage_weights):
        raise SystemExit("--stages and --stage-weights differ in length")
    if a.stage_block_batch is not None and len(a.stage_block_batch) != len(a.stages):
        raise SystemExit("--stages and --stage-block-batch differ in length")
    return TrainConfig(
        train=list(a.train),
        val=list(a.val),
        blocks_per_axis=a.blocks_per_axis,
        block_size=a.block_size,
        init=a.init,
        encoder_widths=a.widths,
        decoder_widths=a.decoder_widths,
        latent_channels=a.latent_channels,
        stages=a.stages,
        stage_weights=a.stage_weights,
        epochs=a.epochs,
        batch_size=a.batch_size,
        block_batch=a.block_batch,
        stage_block_batch=a.stage_block_batch,
        lr=a.lr,
        weight_decay=a.weight_decay,
        grad_clip=a.grad_clip,
        seed=a.seed,
        val_every_epochs=a.val_every_epochs,
        val_blocks=a.val_blocks,
        checkpoint_every=a.checkpoint_every,
        keep_checkpoints=a.keep_checkpoints,
        log_every=a.log_every,
    )
