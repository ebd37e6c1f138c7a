"""The training loop: AdamW + warmup/cosine, grad clipping, bf16 autocast on CUDA, exact resume, DDP.
``flowdpt train``, or ``torchrun --nproc-per-node N -m flowdpt.cli train ...``: each rank has its own seed (its
own flow noise) and shard of every epoch. Samples depend only on (seed, epoch, index), and the optimizer,
scheduler, step and RNG states are checkpointed, so a resumed run continues exactly where it stopped."""
from __future__ import annotations

import json
import math
import os
import random
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from threadpoolctl import threadpool_limits
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from ..atomic import atomic_write, open_append
from ..data.catalog import metadata_for_checkpoint
from ..data.sampler import DPTBatchSampler
from ..locks import exclusive
from ..model import build_model, layout_class
from ..errors import DatasetError, FlowDPTError, describe
from .checkpoint import (STATE_FILE, claim_run_dir, load_training_state, load_weights, prune_checkpoints,
                         read_checkpoint_info, resolve_checkpoint, save_checkpoint, trim_metrics, verify_file)
from .config import TrainConfig
from .context_curve import ContextCurve
from .context_gain import other_context_gain

LOSSES = ("loss", "loss_query_only", "loss_last")  # averaged over each log interval into metrics.jsonl


def configure_optimizer(model: torch.nn.Module, lr: float, betas, weight_decay: float) -> torch.optim.AdamW:
    """Weight decay on Linear weights only; biases, norms, BOS and Fourier frequencies are not decayed."""
    decay, no_decay = [], []
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            (decay if isinstance(mod, torch.nn.Linear) and name == "weight" else no_decay).append(p)
    assert len(decay) + len(no_decay) == len(list(model.parameters())), "every parameter must land in exactly one group"
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=tuple(betas))


def warmup_cosine(total: int, warmup_ratio: float, min_ratio: float = 0.0):
    """LR multiplier: linear warmup over warmup_ratio * total steps, then cosine down to min_ratio."""
    warm = max(1, int(total * warmup_ratio))

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        p = min(1.0, (step - warm) / max(1, total - warm))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p))
    return f


def _device(spec: str, local_rank: int) -> torch.device:
    if spec in ("auto", "cuda") and torch.cuda.is_available():
        return torch.device(f"cuda:{local_rank}")
    return torch.device("cpu" if spec == "auto" else spec)


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state(device: torch.device) -> dict[str, Any]:
    """Every RNG's state as tensors, ints and tuples only, so the state loads with ``weights_only=True``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    st = {"torch": torch.get_rng_state(), "python": random.getstate(),
          "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                    "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _set_rng_state(st: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(st["torch"])
    random.setstate(st["python"])
    n = st["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    if "cuda" in st and device.type == "cuda":
        torch.cuda.set_rng_state(st["cuda"], device)


class Trainer:
    def __init__(self, cfg: TrainConfig, resume: bool = False, progress: bool = True):
        self.cfg, self.resume = cfg, resume
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo")
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        self.device = _device(cfg.device, self.local_rank)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.progress = progress and self.rank == 0
        self.out = Path(cfg.out_dir)
        self.ckdir = self.out / "checkpoints"
        _seed_all(cfg.seed * 1000 + self.rank)

        d = cfg.data
        common = dict(split="train", weights=d.weights, obs_norm=d.obs_norm, samples_per_epoch=d.samples_per_epoch,
                      seed=cfg.seed, preload=d.preload, domain_share=d.domain_share, late_windows=d.late_windows,
                      late_fraction=d.late_fraction)
        self.layout = layout_class(cfg.model.layout)  # what a sequence is: the layout's dataset and collate
        self.dataset, self.collate = self.layout.training_data(cfg.model, d, **common)
        self.metadata = metadata_for_checkpoint(self.dataset.all_tasks, d.obs_norm)
        groups = {t.group: [t.obs_dim, t.action_dim] for t in self.dataset.all_tasks}
        if cfg.model.groups and cfg.model.groups != groups:
            cfg.model.groups.update(groups)
        else:
            cfg.model.groups = groups
        self.model = build_model(cfg.model).to(self.device)
        self.optimizer = configure_optimizer(self.model, cfg.optim.lr, cfg.optim.betas, cfg.optim.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, warmup_cosine(cfg.steps, cfg.optim.warmup_ratio, cfg.optim.min_lr_ratio))
        self.step = 0
        if resume:
            self._resume()
        net = self.model
        if self.distributed:
            net = DDP(net, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                      find_unused_parameters=len(groups) > 1)
        self.net = torch.compile(net) if cfg.compile else net
        bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and self.device.type == "cuda")
        self.autocast = (lambda: torch.autocast(self.device.type, dtype=torch.bfloat16)) if bf16 else nullcontext
        self.batch_sampler = DPTBatchSampler(self.dataset, cfg.batch_size, rank=self.rank, world_size=self.world)
        if len(self.batch_sampler) == 0:
            n = len(self.dataset)
            fit = f"lower batch_size to {n // self.world} or less, or " if n >= self.world else ""
            raise DatasetError(f"{cfg.data.root}: an epoch of {n} samples gives no batch of {cfg.batch_size} per "
                               f"process ({self.world} process(es)); {fit}raise data.samples_per_epoch to "
                               f"{cfg.batch_size * self.world} or more (or collect more data)")

    # ------------------------------------------------------------------------------------ checkpoints
    def _resume(self) -> None:
        try:
            ck = resolve_checkpoint(self.out)
        except FlowDPTError:
            ckdir = self.out / "checkpoints"
            if os.path.lexists(ckdir / "latest") or any(not p.name.endswith(".tmp") for p in ckdir.glob("step-*")):
                raise  # checkpoints that cannot be resumed (a bad `latest`): never silently start over
            if self.rank == 0:
                print(f"no checkpoint in {self.out}; starting from scratch")
            return
        config = read_checkpoint_info(ck)[0]
        load_weights(ck, self.model, config, self.device)  # checksum, keys, shapes, dtypes, finite
        verify_file(ck, STATE_FILE, config)
        st = load_training_state(ck / STATE_FILE, self.device)
        try:  # a state of the right format but the wrong content: one line naming the file, no traceback
            self.optimizer.load_state_dict(st["optimizer"])
            self.scheduler.load_state_dict(st["scheduler"])
            self.step = int(st["step"])
            rng = st["rng"][self.rank] if self.rank < len(st["rng"]) else st["rng"][0]
            _set_rng_state(rng, self.device)
            for prm in (p for group in self.optimizer.param_groups for p in group["params"]):
                for k, v in self.optimizer.state.get(prm, {}).items():
                    if k != "step" and torch.is_tensor(v) and v.shape != prm.shape:
                        raise ValueError(f"optimizer {k} of shape {tuple(v.shape)} for a parameter of "
                                         f"shape {tuple(prm.shape)}")
        except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as e:
            raise FlowDPTError(f"{ck / STATE_FILE}: the training state does not fit this run "
                               f"({describe(e, 160)})") from None
        if self.rank == 0:
            print(f"resumed from {ck} at step {self.step}")

    def save(self) -> Path | None:
        rng = _rng_state(self.device)
        states = [rng]
        if self.distributed:
            states = [None] * self.world
            dist.all_gather_object(states, rng)
        path = None
        if self.rank == 0:
            state = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                     "step": self.step, "rng": states}
            path = save_checkpoint(self.ckdir / f"step-{self.step:07d}", self.model, self.cfg.to_dict(),
                                   self.metadata, state)
            prune_checkpoints(self.ckdir, self.cfg.keep_checkpoints)
        if self.distributed:
            dist.barrier()
        return path

    # ------------------------------------------------------------------------------------------- loop
    def _batches(self):
        epoch, skip = divmod(self.step, len(self.batch_sampler))
        while True:
            self.batch_sampler.set_epoch(epoch)
            self.batch_sampler.skip = skip
            nw = self.cfg.data.num_workers
            # The loader's own generator: creating an iterator draws a base seed from it, which would otherwise
            # come from the global RNG and shift the flow noise of a run resumed mid-epoch by one draw.
            gen = torch.Generator().manual_seed(self.cfg.seed * 1000 + self.rank + 7919 * epoch)
            loader = DataLoader(self.dataset, batch_sampler=self.batch_sampler, collate_fn=self.collate,
                                num_workers=nw, pin_memory=self.device.type == "cuda",
                                prefetch_factor=4 if nw else None, generator=gen)
            yield from loader
            epoch, skip = epoch + 1, 0

    def train(self, resume: bool | None = None, fresh: bool = False) -> Path | None:
        """``resume``: continue the folder's run (default: as built or loaded); ``fresh``: replace it; else refused."""
        # numpy's BLAS threads (task augmentation's per-sample QR) keep spinning after each call on the cores torch
        # computes on: with Kinetix augmented, one BLAS thread took a step from 0.39 to 0.32 s (0.30 unaugmented)
        with threadpool_limits(limits=1, user_api="blas"):
            if self.rank != 0:
                return self._train()
            if resume is None:
                resume = self.resume or self.step > 0
            with exclusive(self.out, "flowdpt train"):  # a second run into the same directory refuses
                claim_run_dir(self.out, resume, fresh)
                return self._train()

    def _train(self) -> Path | None:
        cfg = self.cfg
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write(self.out / "train_config.json", json.dumps(cfg.to_dict(), indent=2))
            trim_metrics(self.out / "metrics.jsonl", self.step)  # a resumed run logs the steps after its own
        metrics = open_append(self.out / "metrics.jsonl") if self.rank == 0 else None
        tb = None
        if cfg.tensorboard and self.rank == 0:
            from torch.utils.tensorboard import SummaryWriter
            tb = SummaryWriter(str(self.out / "tb"))
        tokens_per_step = cfg.batch_size * self.layout.tokens_per_sequence(cfg.model) * self.world
        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", unit="step", disable=not self.progress)
        self.model.train()
        t_last, n_last = time.perf_counter(), self.step
        acc = dict.fromkeys(LOSSES, 0.0)
        curve = ContextCurve()
        try:
            for batch in self._batches():
                if self.step >= cfg.steps:
                    break
                batch = [g.to(self.device, non_blocking=True) for g in batch]
                with self.autocast():
                    out = self.net(batch)
                self.optimizer.zero_grad(set_to_none=True)
                out["loss"].backward()
                gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.optim.clip_grad)
                self.optimizer.step()
                self.scheduler.step()
                self.step += 1
                for k in LOSSES:
                    acc[k] += float(out[k].detach())
                curve.add([g.group for g in batch], [len(g) for g in batch], out["per_position"])
                bar.update()
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    dt = time.perf_counter() - t_last
                    row = {k: acc[k] / (self.step - n_last) for k in LOSSES}
                    if self.distributed:
                        v = torch.tensor([row[k] for k in LOSSES], device=self.device)
                        dist.all_reduce(v)
                        row = dict(zip(row, (v / self.world).tolist()))
                    row.update(step=self.step, lr=self.scheduler.get_last_lr()[0], grad_norm=float(gnorm),
                               tokens_per_s=tokens_per_step * (self.step - n_last) / max(dt, 1e-9),
                               time=time.time(), context_curve=curve.flush())
                    saving = (cfg.save_every and self.step % cfg.save_every == 0) or self.step == cfg.steps
                    if saving and self.rank == 0 and self.layout.has_query:
                        # does the model read its context? (training tasks only; the training RNG is untouched)
                        row["other_context_gain"] = other_context_gain(self.model, self.dataset, self.collate,
                                                                       self.device, self.autocast)
                    if self.rank == 0:
                        metrics.write(json.dumps(row) + "\n")
                        metrics.flush()
                        if tb:
                            for k in (*LOSSES, "lr", "tokens_per_s"):
                                tb.add_scalar(k, row[k], self.step)
                    bar.set_postfix(loss=f"{row['loss']:.4f}", tok_s=f"{row['tokens_per_s']:.0f}")
                    t_last, n_last = time.perf_counter(), self.step
                    acc = dict.fromkeys(LOSSES, 0.0)
                if cfg.save_every and self.step % cfg.save_every == 0 and self.step < cfg.steps:
                    self.save()
        except KeyboardInterrupt:
            if self.rank == 0:
                print(f"\ninterrupted at step {self.step}; saving a checkpoint to resume from")
            self.save()
            raise
        finally:
            bar.close()
            if metrics:
                metrics.close()
            if tb:
                tb.close()
        return self.save()


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, fresh: bool = False) -> Path | None:
    """Train; the final checkpoint directory on rank 0, None elsewhere (``resume``, ``fresh``: ``Trainer.train``)."""
    trainer = Trainer(cfg, resume=resume, progress=progress)
    path = trainer.train(resume=resume, fresh=fresh)
    if trainer.distributed:
        dist.destroy_process_group()
    return path
