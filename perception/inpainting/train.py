"""``imagine train``: train the inpainting network on BEV pairs, resumably.

Run directory contents:

* ``checkpoint.pt``: everything to continue exactly (model, optimiser(s), torch RNG state,
  epoch / batch / step counters, running loss sums, log rows, best score, class weights,
  both configurations). Written atomically every ``checkpoint_minutes``, at each epoch end and
  when the run stops (``max_steps`` or the last epoch).
* ``inpaint.pt``: the shipping export (weights + config + meta), rewritten whenever the
  validation mIoU improves (every epoch when there is no validation set).
* ``log.csv``: one row per epoch: mean losses, validation mIoU and obstacle IoU.

Exact resumption: data order and random masks depend only on (seed, epoch, index) and each
epoch's DataLoader has its own generator, so the global torch RNG is touched only by the
model's initialisation and the gradient penalty; its state is saved. A resumed run therefore
matches an uninterrupted one for the same seed (on the same device and thread count).

Data-parallel training: under ``torchrun --nproc_per_node N`` (``WORLD_SIZE`` > 1 in the
environment; launch commands in docs/SCALE_OUT.md) every process joins a process group (gloo
on the CPU, NCCL with ``--device cuda``, each process on ``cuda:LOCAL_RANK``) and trains the
same network wrapped in DistributedDataParallel:

* ``--batch`` is the *global* batch; it must be divisible by N. Every process takes its slice
  of each global batch of ``EpochBatchSampler`` (a process with nothing in a short last batch
  gets a padding sample that carries no loss), so sample order, step count and the
  checkpoint's epoch / batch / step are global: a run resumes under any N (1 included).
* The loss terms are ratios over the hole (known) cells of the whole batch; each process
  computes its share of them over globally all-reduced counts and back-propagates N times it,
  so DDP's gradient average is the single-process gradient of the global batch
  (``perception.inpainting.losses``): N processes match one process on the same global batch
  up to float rounding. Logged losses are all-reduced, i.e. those of the global batch.
* Class counts and validation are sharded: each process reads every N-th file and the integer
  counts (class cells, confusion matrix) are all-reduced, so every process derives the same
  class weights and validation scores as one process would (and holds the same progress:
  rows, best score), N times faster. Rank 0 alone writes ``checkpoint.pt``, ``inpaint.pt``
  and ``log.csv`` and shows progress bars.
* Batch norm (the ``lama`` and ``unet`` architectures) is synchronised over the processes
  (``distributed.sync_batchnorm``), so its batch statistics are those of the global batch;
  exactly so except in a step where a process holds a padding sample (a short last batch),
  whose cells then enter the statistics, though never the loss.
* ``--adversarial`` is refused with N > 1: the WGAN-GP critic step (gradient penalty through
  ``torch.autograd.grad``, random interpolates per batch) is not data-parallel here.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from perception import distributed
from perception.atomic import atomic_write_text
from perception.checkpoint import read_checkpoint, torch_save_atomic
from perception.distributed import World
from perception.inpainting.checkpoint import load_export, save_export, widen_inputs
from perception.inpainting.config import ARCH_NAMES, NUM_CLASSES, InpaintConfig
from perception.inpainting.data import (
    EpochBatchSampler,
    MaskConfig,
    PairDataset,
    TargetSource,
    class_counts,
    load_pair,
    pair_meta,
    split_pairs,
)
from perception.inpainting.losses import (
    class_weights,
    critic_pair,
    gradient_penalty,
    inpaint_losses,
    local_crops,
    loss_counts,
)
from perception.inpainting.metrics import confusion, mean_iou, obstacle_scores
from perception.inpainting.model import Critic, InpaintNet, complete

__all__ = ["TrainConfig", "RunOptions", "train", "lr_at", "TRAIN_FORMAT", "LOG_COLUMNS"]

TRAIN_FORMAT = "imagine-inpaint-train"
LOG_COLUMNS = (
    "epoch", "step", "seconds", "loss_total", "loss_coarse", "loss_refined", "loss_known",
    "loss_obstacle", "critic", "adv_g", "val_miou", "val_obstacle_iou", "val_pairs",
)  # fmt: skip


@dataclass(frozen=True)
class TrainConfig:
    """What a run learns from and how; fixed for the life of a run (stored in the checkpoint)."""

    epochs: int = 20
    batch: int = 8
    size: int = 128
    lr: float = 2e-4
    seed: int = 0
    val_sequences: tuple[str, ...] = ("10",)
    val_max: int = 200
    target: TargetSource = "auto"
    known_weight: float = 0.1
    obstacle_weight: float = 0.0
    weighting: str = "inv_sqrt"
    weight_clip: float = 10.0
    adversarial: bool = False
    adv_weight: float = 0.01
    gp_weight: float = 10.0
    critic_lr: float = 1e-4
    critic_width: int = 32
    select: str = "miou"  # validation score that picks the exported epoch: miou | obstacle_iou
    lr_schedule: str = "constant"  # constant | cosine (from lr to lr_min over all epochs)
    lr_min: float = 0.0
    grad_clip: float = 0.0  # max gradient norm (0: no clipping)
    init: str | None = None  # weights to start from (export or training checkpoint)
    model: InpaintConfig = field(default_factory=InpaintConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch", "size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"--lr must be > 0, got {self.lr}")
        if self.select not in ("miou", "obstacle_iou"):
            raise ValueError(f"--select must be miou or obstacle_iou, got {self.select!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(
                f"--lr-schedule must be constant or cosine, got {self.lr_schedule!r}"
            )
        if not 0 <= self.lr_min <= self.lr:
            raise ValueError(f"--lr-min must be in [0, --lr], got {self.lr_min}")
        if self.grad_clip < 0:
            raise ValueError(f"--grad-clip must be >= 0, got {self.grad_clip}")
        if self.target not in ("auto", "world", "voxel"):
            raise ValueError(f"--target must be auto, world or voxel, got {self.target!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        d["val_sequences"] = list(self.val_sequences)
        d["masks"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["masks"].items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["model"] = InpaintConfig.from_dict(d.get("model", {}))
        d["val_sequences"] = tuple(d.get("val_sequences", ("10",)))
        masks: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in d.get("masks", {}).items()
        }
        d["masks"] = MaskConfig(**masks)
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True)
class RunOptions:
    """How this invocation runs; may change between a run and its resumption."""

    device: str = "cpu"
    workers: int = 0
    checkpoint_minutes: float = 10.0
    max_steps: int | None = None
    threads: int | None = None
    progress: bool = True
    bf16: bool = False
    """bfloat16 autocast + channels_last (about 2x faster on CPUs with AMX / AVX512-BF16)."""


def _resolution(files: list[Path]) -> float:
    """Cell size in metres of the pairs (from their meta; 0.2 when it does not say)."""
    meta = pair_meta(files[0])

    def find(d: Any) -> float | None:
        if isinstance(d, dict):
            if isinstance(d.get("resolution"), int | float):
                return float(d["resolution"])
            for v in d.values():
                r = find(v)
                if r is not None:
                    return r
        return None

    return find(meta) or 0.2


def _pool_factor(files: list[Path], size: int, multiple: int) -> int:
    inp, _, _ = load_pair(files[0], "voxel")
    h, w = inp.shape
    if h % size:
        raise ValueError(f"--size {size} does not divide the pairs' {h} rows ({files[0]})")
    k = h // size
    if w % k or (h // k) % multiple or (w // k) % multiple:
        raise ValueError(
            f"pairs of {h}x{w} pooled by {k} give {h // k}x{w // k}: need multiples of {multiple}"
        )
    return k


def _val_subset(files: list[Path], n: int) -> list[Path]:
    if n <= 0 or len(files) <= n:
        return files
    idx = np.linspace(0, len(files) - 1, n).round().astype(int)
    return [files[i] for i in np.unique(idx)]


@torch.inference_mode()
def validate(
    model: InpaintNet, dataset: PairDataset, device: torch.device, batch: int, bf16: bool = False,
    world: World = World(),
) -> tuple[float, float]:
    """(mIoU, obstacle IoU) inside the hole at the working resolution, no random masks.

    Several processes: each scores every ``world.size``-th pair and the confusion matrices
    are summed (integer counts: exact), so every process returns the scores of the whole set.
    """
    was_training = model.training
    model.eval()
    conf = np.zeros((20, 20), np.int64)
    part: Dataset = dataset
    if world.distributed:
        part = Subset(dataset, range(world.rank, len(dataset), world.size))
    loader = DataLoader(part, batch_size=batch, shuffle=False)
    for b in loader:
        c, m, t = b["classes"].to(device), b["mask"].to(device), b["target"]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            logits = model(c, m).refined
        pred = complete(c, m, logits.float()).cpu()
        hole = (b["mask"] & (b["classes"] == 0)).numpy()
        conf += confusion(pred.numpy(), t.numpy(), hole)
    conf = distributed.all_reduce_sum(torch.from_numpy(conf), world).numpy()
    model.train(was_training)
    return mean_iou(conf), obstacle_scores(conf)["obstacle_iou"]


def lr_at(cfg: TrainConfig, step: int, total_steps: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``total_steps``."""
    if cfg.lr_schedule == "constant" or total_steps <= 1:
        return cfg.lr
    t = min(max(step / (total_steps - 1), 0.0), 1.0)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * t))


def _write_log(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(LOG_COLUMNS), extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in LOG_COLUMNS})
    atomic_write_text(path, buf.getvalue())


def _fmt(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def _names(data: str | Path | Sequence[str | Path]) -> str:
    return str(data) if isinstance(data, (str, Path)) else " ".join(map(str, data))


@dataclass
class _Nets:
    """The networks and optimisers of one run (critics only with ``cfg.adversarial``).

    ``ddp``: ``model`` wrapped in DistributedDataParallel when several processes train (the
    training forward goes through it; checkpoints, exports and validation use ``model``)."""

    model: InpaintNet
    opt: torch.optim.Optimizer
    critics: torch.nn.ModuleDict | None = None
    opt_d: torch.optim.Optimizer | None = None
    ddp: torch.nn.Module | None = None


@dataclass
class _Progress:
    """Where a run stands: what a training checkpoint stores besides the networks."""

    weights: torch.Tensor  # (NUM_CLASSES,) class weights of the loss, fixed per run
    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    sums: dict[str, float] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)
    best: float = -1.0
    seconds: float = 0.0


def _device(run: RunOptions, world: World = World()) -> torch.device:
    device = distributed.device_for(run.device, world)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    if run.threads is not None:
        torch.set_num_threads(int(run.threads))
    return device


def _open_run(
    ckpt_path: Path, cfg: TrainConfig, resume: bool
) -> tuple[TrainConfig, dict[str, Any] | None, torch.nn.Module | None]:
    """-> (the run's configuration, its training state when resuming, the ``--init`` network).

    Resuming takes the stored configuration (but ``epochs``); ``cfg.init`` takes the network's
    architecture from that file, keeping this run's pooling rule and allowing added prior
    channels (zero-initialised: see ``widen_inputs``)."""
    if resume:
        state = read_checkpoint(ckpt_path)
        if state.get("format") != TRAIN_FORMAT:
            raise ValueError(f"{ckpt_path}: not a training checkpoint")
        return replace(TrainConfig.from_dict(state["train_config"]), epochs=cfg.epochs), state, None
    if ckpt_path.exists():
        raise ValueError(f"{ckpt_path} exists: pass --resume to continue, or choose a new --out")
    if cfg.init is None:
        return cfg, None, None
    init_model, init_config, _ = load_export(cfg.init)
    prior = init_config.prior or cfg.model.prior
    model_cfg = replace(init_config, pool=cfg.model.pool, prior=prior)
    return replace(cfg, model=model_cfg), None, init_model


def _check_world(cfg: TrainConfig, world: World) -> None:
    """Refuse what data-parallel training cannot do exactly (nothing to check for one process)."""
    if not world.distributed:
        return
    if cfg.batch % world.size:
        raise ValueError(
            f"--batch {cfg.batch} is the global batch: it must be divisible by the "
            f"{world.size} training processes (torchrun --nproc_per_node x --nnodes)"
        )
    if cfg.adversarial:
        raise ValueError(
            f"--adversarial is not supported with {world.size} processes (its WGAN-GP critic "
            "step is not data-parallel): train it with one process"
        )


def _build_nets(
    cfg: TrainConfig, init_model: torch.nn.Module | None, device: torch.device, bf16: bool,
    world: World = World(),
) -> _Nets:
    torch.manual_seed(cfg.seed)
    model = InpaintNet(cfg.model)
    if init_model is not None:
        try:
            model.load_state_dict(widen_inputs(init_model.state_dict(), model.state_dict()))
        except ValueError as exc:
            raise ValueError(f"--init {cfg.init}: {exc}") from exc
    model = model.to(device)
    if world.distributed:
        # global-batch statistics for the batch norms of lama / unet (deepfill has none);
        # same parameters, buffers and state-dict keys
        synced = distributed.sync_batchnorm(model, device)
        assert isinstance(synced, InpaintNet)
        model = synced
    if bf16:
        # torch's Module.to overloads omit the memory_format keyword its runtime accepts.
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    betas = (0.5, 0.9) if cfg.adversarial else (0.9, 0.999)
    nets = _Nets(model, torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=betas))
    if cfg.adversarial:
        nets.critics = torch.nn.ModuleDict(
            {"global": Critic(NUM_CLASSES + 1, cfg.critic_width),
             "local": Critic(NUM_CLASSES + 1, cfg.critic_width)}
        ).to(device)
        nets.opt_d = torch.optim.Adam(
            nets.critics.parameters(), lr=cfg.critic_lr, betas=(0.5, 0.9)
        )
    return nets


def _fresh_progress(
    cfg: TrainConfig, train_files: list[Path], factor: int, progress: bool,
    world: World = World(),
) -> _Progress:
    """A new run's start: its class weights. Several processes: each counts every
    ``world.size``-th file and the integer counts are summed, so all derive the same weights."""
    mine = train_files[world.rank :: world.size]
    counts = class_counts(mine, factor, cfg.target, progress=progress, pool=cfg.model.pool)
    counts = distributed.all_reduce_sum(torch.from_numpy(counts), world).numpy()
    weights = class_weights(
        counts, "median_freq" if cfg.weighting == "median_freq" else "inv_sqrt",
        clip=(0.1, cfg.weight_clip),
    )
    return _Progress(weights=torch.from_numpy(weights))


def _restore(state: dict[str, Any], nets: _Nets, device: torch.device) -> _Progress:
    """Load a training checkpoint into ``nets`` (and the RNG) -> where the run stood."""
    nets.model.load_state_dict(state["model"])
    nets.opt.load_state_dict(state["optimizer"])
    if nets.critics is not None and nets.opt_d is not None:
        nets.critics.load_state_dict(state["critics"])
        nets.opt_d.load_state_dict(state["critic_optimizer"])
    torch.set_rng_state(state["rng_torch"])
    if device.type == "cuda" and "rng_cuda" in state:
        torch.cuda.set_rng_state(state["rng_cuda"])
    return _Progress(
        weights=state["class_weights"].float(),
        epoch=int(state["epoch"]),
        batch_in_epoch=int(state["batch"]),
        step=int(state["step"]),
        sums={k: float(v) for k, v in state["sums"].items()},
        rows=[dict(r) for r in state["rows"]],
        best=float(state["best_miou"]),
        seconds=float(state["seconds"]),
    )


def _save_state(
    path: Path, cfg: TrainConfig, meta: dict[str, Any], nets: _Nets, p: _Progress,
    seconds: float, device: torch.device,
) -> None:
    ck: dict[str, Any] = {
        "format": TRAIN_FORMAT,
        "config": cfg.model.to_dict(),
        "train_config": cfg.to_dict(),
        "meta": meta,
        "model": nets.model.state_dict(),
        "optimizer": nets.opt.state_dict(),
        "class_weights": p.weights,
        "epoch": p.epoch,
        "batch": p.batch_in_epoch,
        "step": p.step,
        "sums": dict(p.sums),
        "rows": p.rows,
        "best_miou": p.best,
        "seconds": seconds,
        "rng_torch": torch.get_rng_state(),
    }
    if nets.critics is not None and nets.opt_d is not None:
        ck["critics"] = nets.critics.state_dict()
        ck["critic_optimizer"] = nets.opt_d.state_dict()
    if device.type == "cuda":
        ck["rng_cuda"] = torch.cuda.get_rng_state()
    torch_save_atomic(ck, path)


def _adversarial_step(
    nets: _Nets, cfg: TrainConfig, refined: torch.Tensor, c: torch.Tensor, m: torch.Tensor,
    t: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One WGAN-GP critic update on global and local (hole-centred) crops -> (the generator's
    adversarial loss, its logged terms)."""
    assert nets.critics is not None and nets.opt_d is not None
    critics = nets.critics
    hole = m & (c == 0)
    real, fake = critic_pair(refined, c, m, t)
    size = real.shape[-1] // 2
    real_l, fake_l = local_crops(real, hole, size), local_crops(fake, hole, size)
    d_loss = (
        critics["global"](fake.detach()).mean() - critics["global"](real).mean()
        + critics["local"](fake_l.detach()).mean() - critics["local"](real_l).mean()
        + cfg.gp_weight * gradient_penalty(critics["global"], real, fake.detach())
        + cfg.gp_weight * gradient_penalty(critics["local"], real_l, fake_l.detach())
    )
    nets.opt_d.zero_grad(set_to_none=True)
    d_loss.backward()
    nets.opt_d.step()
    critics.requires_grad_(False)
    g_adv = -(critics["global"](fake).mean() + critics["local"](fake_l).mean())
    critics.requires_grad_(True)
    return g_adv, {"critic": d_loss.detach(), "adv_g": g_adv.detach()}


def _train_step(
    nets: _Nets, cfg: TrainConfig, batch: dict[str, torch.Tensor], weights: torch.Tensor,
    lr: float, device: torch.device, bf16: bool, world: World = World(),
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One optimiser step on a batch (classes, mask, target (B, H, W)) -> (the loss terms as
    logged, ``total`` without the adversarial part; the loss that was minimised).

    Several processes: ``batch`` is this process's slice of the global batch; the loss terms
    are its shares over the all-reduced counts (``losses.loss_counts``), ``world.size`` times
    their sum is back-propagated through DDP (which averages the gradients over the
    processes), and the returned terms are all-reduced: those of the global batch."""
    c = batch["classes"].to(device, non_blocking=True)
    m = batch["mask"].to(device, non_blocking=True)
    t = batch["target"].to(device, non_blocking=True)
    forward = nets.model if nets.ddp is None else nets.ddp
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
        outp = forward(c, m)
    outp = type(outp)(outp.coarse.float(), outp.refined.float())
    counts = None
    if world.distributed:
        counts = distributed.all_reduce_sum(loss_counts(c, m, t, weights), world)
    terms = inpaint_losses(
        outp, c, m, t, weights, cfg.known_weight, cfg.obstacle_weight, counts=counts
    )
    total = terms["total"]
    if cfg.adversarial:
        g_adv, adv_terms = _adversarial_step(nets, cfg, outp.refined, c, m, t)
        total = total + cfg.adv_weight * g_adv
        terms.update(adv_terms)
    for group in nets.opt.param_groups:
        group["lr"] = lr
    nets.opt.zero_grad(set_to_none=True)
    (total * world.size if world.distributed else total).backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(nets.model.parameters(), cfg.grad_clip)
    nets.opt.step()
    if world.distributed:
        keys = list(terms)
        shares = torch.stack([terms[k].detach().float() for k in keys])
        terms = dict(zip(keys, distributed.all_reduce_sum(shares, world).unbind(), strict=True))
        total = terms["total"]
    return terms, total


def _epoch_row(p: _Progress, seconds: float, val: tuple[float, float], val_pairs: int) -> dict:
    """The log row of the epoch that just ended (mean loss terms, validation scores)."""
    sums = p.sums
    n = max(sums.get("n", 0.0), 1.0)

    def mean(key: str) -> float | None:
        return _fmt(sums[key] / n) if key in sums else None

    return {
        "epoch": p.epoch + 1,
        "step": p.step,
        "seconds": round(seconds, 1),
        "loss_total": _fmt(sums.get("total", 0.0) / n),
        "loss_coarse": _fmt(sums.get("coarse", 0.0) / n),
        "loss_refined": _fmt(sums.get("refined", 0.0) / n),
        "loss_known": mean("known"),
        "loss_obstacle": mean("obstacle"),
        "critic": mean("critic"),
        "adv_g": mean("adv_g"),
        "val_miou": _fmt(val[0]),
        "val_obstacle_iou": _fmt(val[1]),
        "val_pairs": val_pairs,
    }


def train(
    data: str | Path | Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig,
    run: RunOptions = RunOptions(),
    resume: bool = False,
) -> dict[str, Any]:
    """Train (or resume) a run; returns {"rows": log rows, "step": ..., "best_miou": ...}.

    ``cfg`` is ignored on resume except ``epochs`` (the run's stored configuration is used).
    ``cfg.init`` starts a new run from another run's weights (fine-tuning on new data): the
    network's configuration is taken from that file, optimiser and class weights start fresh.
    Checkpoints (``out/checkpoint.pt``) every ``run.checkpoint_minutes`` and at the end; the
    best validation epoch is exported as ``out/inpaint.pt``; ``out/log.csv`` per epoch.

    Under torchrun (``WORLD_SIZE`` > 1) this is one of the data-parallel processes (module
    docstring): ``cfg.batch`` is the global batch, rank 0 writes the files, and every process
    returns the same result. A process group the caller initialised is used as it is.
    """
    world = distributed.from_env()
    device = _device(run, world)
    with distributed.session(device, world):
        return _train(data, Path(out), cfg, run, resume, device, world)


def _train(
    data: str | Path | Sequence[str | Path], out: Path, cfg: TrainConfig, run: RunOptions,
    resume: bool, device: torch.device, world: World,
) -> dict[str, Any]:
    ckpt_path = out / "checkpoint.pt"
    main = world.is_main
    show = run.progress and main
    cfg, state, init_model = _open_run(ckpt_path, cfg, resume)
    _check_world(cfg, world)

    train_files, val_files = split_pairs(data, cfg.val_sequences)
    if not train_files:
        raise ValueError(
            f"{_names(data)}: no training pairs (DIR/XX/NNNNNN.npz outside sequences "
            f"{' '.join(cfg.val_sequences)})"
        )
    factor = _pool_factor(train_files, cfg.size, cfg.model.multiple)
    resolution = _resolution(train_files)
    val_files = _val_subset(val_files, cfg.val_max)

    nets = _build_nets(cfg, init_model, device, run.bf16, world)
    if state is None:
        p = _fresh_progress(cfg, train_files, factor, show, world)
    else:
        p = _restore(state, nets, device)
    if world.distributed:
        ids = [device.index] if device.type == "cuda" else None
        nets.ddp = DistributedDataParallel(nets.model, device_ids=ids)
    weights_dev = p.weights.to(device)
    meta = {
        "name": ARCH_NAMES[cfg.model.arch],
        "arch": cfg.model.arch,
        "pool_factor": factor,
        "input_resolution_m": resolution,
        "working_resolution_m": resolution * factor,
        "target": cfg.target,
        "train_pairs": len(train_files),
        "seed": cfg.seed,
        "class_weights": [float(w) for w in p.weights],
        "select": cfg.select,
        "init": cfg.init,
    }

    train_set = PairDataset(
        train_files, factor, cfg.target, True, cfg.seed, cfg.masks, cfg.model.pool
    )
    val_set = PairDataset(val_files, factor, cfg.target, augment=False, pool=cfg.model.pool)
    if main:
        out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()

    def elapsed() -> float:
        return p.seconds + (time.monotonic() - t_start)

    def save() -> None:
        if main:
            _save_state(ckpt_path, cfg, meta, nets, p, elapsed(), device)

    last_save = t_start
    nets.model.train()
    stopped = run.max_steps is not None and p.step >= run.max_steps
    n_batches = -(-len(train_set) // cfg.batch)
    while p.epoch < cfg.epochs and not stopped:
        sampler = EpochBatchSampler(
            len(train_set), cfg.batch, cfg.seed, p.epoch, p.batch_in_epoch, world.rank, world.size
        )
        loader = DataLoader(
            train_set,
            batch_sampler=sampler,
            num_workers=run.workers,
            generator=torch.Generator().manual_seed(cfg.seed * 1000 + p.epoch),
            pin_memory=device.type == "cuda",
        )
        bar = tqdm(
            loader, desc=f"epoch {p.epoch + 1}/{cfg.epochs}", disable=not show,
            initial=p.batch_in_epoch, total=p.batch_in_epoch + len(sampler), leave=False,
        )
        for b in bar:
            lr = lr_at(cfg, p.step, cfg.epochs * n_batches)
            terms, total = _train_step(nets, cfg, b, weights_dev, lr, device, run.bf16, world)
            p.step += 1
            p.batch_in_epoch += 1
            for k, v in terms.items():
                p.sums[k] = p.sums.get(k, 0.0) + float(v.detach())
            p.sums["n"] = p.sums.get("n", 0.0) + 1.0
            bar.set_postfix(loss=f"{float(total.detach()):.3f}")
            if run.max_steps is not None and p.step >= run.max_steps:
                stopped = True
                break
            if main and time.monotonic() - last_save >= run.checkpoint_minutes * 60:
                save()
                last_save = time.monotonic()
        bar.close()
        if stopped and p.batch_in_epoch < n_batches:
            break  # mid-epoch stop: the checkpoint below carries the partial epoch
        val = (float("nan"), float("nan"))
        if len(val_set):
            val = validate(nets.model, val_set, device, cfg.batch, run.bf16, world)
        row = _epoch_row(p, elapsed(), val, len(val_set))
        p.rows.append(row)
        picked = val[1] if cfg.select == "obstacle_iou" else val[0]
        score = picked if math.isfinite(picked) else None
        if score is None or score > p.best:
            p.best = score if score is not None else p.best
            if main:
                save_export(
                    out / "inpaint.pt", nets.model, cfg.model,
                    {**meta, "epoch": p.epoch + 1, "step": p.step, "val_miou": _fmt(val[0])},
                )
        p.epoch += 1
        p.batch_in_epoch = 0
        p.sums = {}
        if main:
            _write_log(out / "log.csv", p.rows)
        if show:
            tqdm.write(
                f"epoch {p.epoch}: loss {row['loss_total']} val mIoU {row['val_miou']} "
                f"obstacle IoU {row['val_obstacle_iou']}"
            )
    save()
    distributed.barrier(world)  # whichever process returns first, the files are written
    return {"rows": p.rows, "step": p.step, "epoch": p.epoch, "best_miou": p.best}
