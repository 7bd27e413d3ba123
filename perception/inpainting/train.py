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
from torch.utils.data import DataLoader
from tqdm import tqdm

from perception.atomic import atomic_write_text
from perception.inpainting.checkpoint import (
    load_export,
    read_checkpoint,
    save_export,
    torch_save_atomic,
    widen_inputs,
)
from perception.inpainting.config import NUM_CLASSES, InpaintConfig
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
        masks = {k: tuple(v) if isinstance(v, list) else v for k, v in d.get("masks", {}).items()}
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
    model: InpaintNet, dataset: PairDataset, device: torch.device, batch: int, bf16: bool = False
) -> tuple[float, float]:
    """(mIoU, obstacle IoU) inside the hole at the working resolution, no random masks."""
    was_training = model.training
    model.eval()
    conf = np.zeros((20, 20), np.int64)
    loader = DataLoader(dataset, batch_size=batch, shuffle=False)
    for b in loader:
        c, m, t = b["classes"].to(device), b["mask"].to(device), b["target"]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            logits = model(c, m).refined
        pred = complete(c, m, logits.float()).cpu()
        hole = (b["mask"] & (b["classes"] == 0)).numpy()
        conf += confusion(pred.numpy(), t.numpy(), hole)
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
    """
    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    device = torch.device(run.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    if run.threads is not None:
        torch.set_num_threads(int(run.threads))
    state: dict[str, Any] | None = None
    if resume:
        state = read_checkpoint(ckpt_path)
        if state.get("format") != TRAIN_FORMAT:
            raise ValueError(f"{ckpt_path}: not a training checkpoint")
        cfg = replace(TrainConfig.from_dict(state["train_config"]), epochs=cfg.epochs)
    elif ckpt_path.exists():
        raise ValueError(f"{ckpt_path} exists: pass --resume to continue, or choose a new --out")
    init_model: torch.nn.Module | None = None
    if state is None and cfg.init is not None:
        init_model, init_config, _ = load_export(cfg.init)
        # the architecture comes from the file; the pooling rule is a data choice of this run,
        # and the prior channels may be added (zero-initialised: see widen_inputs)
        cfg = replace(
            cfg,
            model=replace(
                init_config, pool=cfg.model.pool, prior=init_config.prior or cfg.model.prior
            ),
        )

    train_files, val_files = split_pairs(data, cfg.val_sequences)
    if not train_files:
        raise ValueError(
            f"{_names(data)}: no training pairs (DIR/XX/NNNNNN.npz outside sequences "
            f"{' '.join(cfg.val_sequences)})"
        )
    factor = _pool_factor(train_files, cfg.size, cfg.model.multiple)
    resolution = _resolution(train_files)
    val_files = _val_subset(val_files, cfg.val_max)

    torch.manual_seed(cfg.seed)
    model = InpaintNet(cfg.model)
    if init_model is not None:
        try:
            model.load_state_dict(widen_inputs(init_model.state_dict(), model.state_dict()))
        except ValueError as exc:
            raise ValueError(f"--init {cfg.init}: {exc}") from exc
    model = model.to(device)
    if run.bf16:
        model = model.to(memory_format=torch.channels_last)
    adv = cfg.adversarial
    betas = (0.5, 0.9) if adv else (0.9, 0.999)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=betas)
    critics: torch.nn.ModuleDict | None = None
    opt_d: torch.optim.Optimizer | None = None
    if adv:
        critics = torch.nn.ModuleDict(
            {"global": Critic(NUM_CLASSES + 1, cfg.critic_width),
             "local": Critic(NUM_CLASSES + 1, cfg.critic_width)}
        ).to(device)
        opt_d = torch.optim.Adam(critics.parameters(), lr=cfg.critic_lr, betas=(0.5, 0.9))

    if state is None:
        counts = class_counts(
            train_files, factor, cfg.target, progress=run.progress, pool=cfg.model.pool
        )
        weights_np = class_weights(
            counts, "median_freq" if cfg.weighting == "median_freq" else "inv_sqrt",
            clip=(0.1, cfg.weight_clip),
        )
        weights = torch.from_numpy(weights_np)
        epoch, batch_in_epoch, step = 0, 0, 0
        sums: dict[str, float] = {}
        rows: list[dict[str, Any]] = []
        best = -1.0
        seconds = 0.0
    else:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        if adv:
            assert critics is not None and opt_d is not None
            critics.load_state_dict(state["critics"])
            opt_d.load_state_dict(state["critic_optimizer"])
        weights = state["class_weights"].float()
        epoch, batch_in_epoch, step = int(state["epoch"]), int(state["batch"]), int(state["step"])
        sums = {k: float(v) for k, v in state["sums"].items()}
        rows = [dict(r) for r in state["rows"]]
        best = float(state["best_miou"])
        seconds = float(state["seconds"])
        torch.set_rng_state(state["rng_torch"])
        if device.type == "cuda" and "rng_cuda" in state:
            torch.cuda.set_rng_state(state["rng_cuda"])
    weights_dev = weights.to(device)

    meta = {
        "name": "deepfill-v1-semantic",
        "pool_factor": factor,
        "input_resolution_m": resolution,
        "working_resolution_m": resolution * factor,
        "target": cfg.target,
        "train_pairs": len(train_files),
        "seed": cfg.seed,
        "class_weights": [float(w) for w in weights],
        "select": cfg.select,
        "init": cfg.init,
    }

    def save_state() -> None:
        ck = {
            "format": TRAIN_FORMAT,
            "config": cfg.model.to_dict(),
            "train_config": cfg.to_dict(),
            "meta": meta,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "class_weights": weights,
            "epoch": epoch,
            "batch": batch_in_epoch,
            "step": step,
            "sums": dict(sums),
            "rows": rows,
            "best_miou": best,
            "seconds": seconds + (time.monotonic() - t_start),
            "rng_torch": torch.get_rng_state(),
        }
        if adv:
            assert critics is not None and opt_d is not None
            ck["critics"] = critics.state_dict()
            ck["critic_optimizer"] = opt_d.state_dict()
        if device.type == "cuda":
            ck["rng_cuda"] = torch.cuda.get_rng_state()
        torch_save_atomic(ck, ckpt_path)

    train_set = PairDataset(
        train_files, factor, cfg.target, True, cfg.seed, cfg.masks, cfg.model.pool
    )
    val_set = PairDataset(val_files, factor, cfg.target, augment=False, pool=cfg.model.pool)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    last_save = t_start
    model.train()
    stopped = run.max_steps is not None and step >= run.max_steps
    n_batches = -(-len(train_set) // cfg.batch)
    while epoch < cfg.epochs and not stopped:
        sampler = EpochBatchSampler(len(train_set), cfg.batch, cfg.seed, epoch, batch_in_epoch)
        loader = DataLoader(
            train_set,
            batch_sampler=sampler,
            num_workers=run.workers,
            generator=torch.Generator().manual_seed(cfg.seed * 1000 + epoch),
            pin_memory=device.type == "cuda",
        )
        bar = tqdm(
            loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not run.progress,
            initial=batch_in_epoch, total=batch_in_epoch + len(sampler), leave=False,
        )
        for b in bar:
            c = b["classes"].to(device, non_blocking=True)
            m = b["mask"].to(device, non_blocking=True)
            t = b["target"].to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=run.bf16):
                outp = model(c, m)
            outp = type(outp)(outp.coarse.float(), outp.refined.float())
            terms = inpaint_losses(
                outp, c, m, t, weights_dev, cfg.known_weight, cfg.obstacle_weight
            )
            total = terms["total"]
            if adv:
                assert critics is not None and opt_d is not None
                hole = m & (c == 0)
                real, fake = critic_pair(outp.refined, c, m, t)
                size = real.shape[-1] // 2
                real_l, fake_l = local_crops(real, hole, size), local_crops(fake, hole, size)
                d_loss = (
                    critics["global"](fake.detach()).mean() - critics["global"](real).mean()
                    + critics["local"](fake_l.detach()).mean() - critics["local"](real_l).mean()
                    + cfg.gp_weight * gradient_penalty(critics["global"], real, fake.detach())
                    + cfg.gp_weight * gradient_penalty(critics["local"], real_l, fake_l.detach())
                )
                opt_d.zero_grad(set_to_none=True)
                d_loss.backward()
                opt_d.step()
                critics.requires_grad_(False)
                g_adv = -(critics["global"](fake).mean() + critics["local"](fake_l).mean())
                critics.requires_grad_(True)
                total = total + cfg.adv_weight * g_adv
                terms["critic"] = d_loss.detach()
                terms["adv_g"] = g_adv.detach()
            for group in opt.param_groups:
                group["lr"] = lr_at(cfg, step, cfg.epochs * n_batches)
            opt.zero_grad(set_to_none=True)
            total.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            batch_in_epoch += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            sums["n"] = sums.get("n", 0.0) + 1.0
            bar.set_postfix(loss=f"{float(total.detach()):.3f}")
            if run.max_steps is not None and step >= run.max_steps:
                stopped = True
                break
            if time.monotonic() - last_save >= run.checkpoint_minutes * 60:
                save_state()
                last_save = time.monotonic()
        bar.close()
        if stopped and batch_in_epoch < n_batches:
            break  # mid-epoch stop: the checkpoint below carries the partial epoch
        # end of epoch
        n = max(sums.get("n", 0.0), 1.0)
        val_miou, val_obst = (float("nan"), float("nan"))
        if len(val_set):
            val_miou, val_obst = validate(model, val_set, device, cfg.batch, run.bf16)
        row = {
            "epoch": epoch + 1,
            "step": step,
            "seconds": round(seconds + time.monotonic() - t_start, 1),
            "loss_total": _fmt(sums.get("total", 0.0) / n),
            "loss_coarse": _fmt(sums.get("coarse", 0.0) / n),
            "loss_refined": _fmt(sums.get("refined", 0.0) / n),
            "loss_known": _fmt(sums["known"] / n) if "known" in sums else None,
            "loss_obstacle": _fmt(sums["obstacle"] / n) if "obstacle" in sums else None,
            "critic": _fmt(sums["critic"] / n) if "critic" in sums else None,
            "adv_g": _fmt(sums["adv_g"] / n) if "adv_g" in sums else None,
            "val_miou": _fmt(val_miou),
            "val_obstacle_iou": _fmt(val_obst),
            "val_pairs": len(val_set),
        }
        rows.append(row)
        picked = val_obst if cfg.select == "obstacle_iou" else val_miou
        score = picked if math.isfinite(picked) else None
        if score is None or score > best:
            best = score if score is not None else best
            save_export(
                out / "inpaint.pt", model, cfg.model,
                {**meta, "epoch": epoch + 1, "step": step, "val_miou": _fmt(val_miou)},
            )
        epoch += 1
        batch_in_epoch = 0
        sums = {}
        _write_log(out / "log.csv", rows)
        if run.progress:
            tqdm.write(
                f"epoch {epoch}: loss {row['loss_total']} val mIoU {row['val_miou']} "
                f"obstacle IoU {row['val_obstacle_iou']}"
            )
    save_state()
    return {"rows": rows, "step": step, "epoch": epoch, "best_miou": best}
