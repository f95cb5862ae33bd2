"""``dawam train``: one readable step loop with all resumable state explicit.

Per step: encode the two history frames once, let the proposal module pick N vocabulary candidates, look up their
labels (precomputed by the label stage, or computed in the loader), append the scene's hard negatives, match the
expert to the nearest generated candidate, score every candidate with its own predicted future, and optimise
L = λ_pred L_pred + λ_factor L_factor + λ_score L_score + λ_rank L_rank + λ_proposal L_proposal.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bank.io import load_vocab
from dawam import dist
from dawam.batch import ModelInput, TrainTargets
from dawam.checkpoint import list_checkpoints, load_checkpoint, resolve, save_checkpoint
from dawam.config import TrainConfig
from dawam.data import DataPaths, PlanningDataset
from dawam.losses import compute_losses, match_expert
from dawam.model.dawam import DAWAM
from dawam_core.config import to_dict
from dawam_core.io import atomic_write_json
from dawam_core.manifest import write_manifest
from pipeline.formats.shard import list_shards


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class _TrainForward(nn.Module):
    """Encode → propose → (labels, negatives) → score, inside one forward so DDP sees every parameter use."""

    def __init__(self, model: DAWAM, cfg: TrainConfig, vocab_neighbours: torch.Tensor | None = None):
        super().__init__()
        self.model = model
        self.cfg = cfg
        # (V, k) nearest vocabulary entries of each entry (ADE), for online hard negatives
        self.register_buffer("vocab_neighbours", vocab_neighbours, persistent=False)

    def forward(self, inp: ModelInput, batch: dict[str, torch.Tensor]) -> tuple[Any, TrainTargets, torch.Tensor]:
        m, cfg = self.model, self.cfg
        n = m.cfg.num_candidates
        enc = m.encode(inp)
        prop = m.propose(enc, n)
        idx = prop.indices.detach()
        vocab = m.proposal.vocabulary
        expert = batch["expert"]
        if cfg.train_candidates == "topk_plus_nearest":
            ade = (vocab[None, :, :, :2] - expert[:, None, :, :2]).norm(dim=-1).mean(-1)  # (B, V)
            nearest = ade.argmin(dim=1)
            present = (idx == nearest[:, None]).any(dim=1)
            idx = idx.clone()
            idx[:, -1] = torch.where(present, idx[:, -1], nearest)
        cands = vocab[idx]
        labels = torch.gather(batch["vocab_labels"], 1,
                              idx[..., None].expand(-1, -1, batch["vocab_labels"].shape[-1]))
        valid = torch.ones(idx.shape, dtype=torch.bool, device=idx.device)
        is_neg = torch.zeros_like(valid)
        if cfg.hard_negatives == "on":
            if cfg.negatives == "online":
                neg_poses, neg_labels, neg_valid = self._online_negatives(idx, batch["vocab_labels"])
            else:
                neg_poses, neg_labels, neg_valid = batch["neg_poses"], batch["neg_labels"], batch["neg_valid"]
            if neg_poses.shape[1] > 0:
                cands = torch.cat([cands, neg_poses], 1)
                labels = torch.cat([labels, neg_labels], 1)
                valid = torch.cat([valid, neg_valid], 1)
                is_neg = torch.cat([is_neg, neg_valid], 1)
        targets = TrainTargets(future_frame=batch["future_frame"], candidates=cands, candidate_valid=valid,
                               is_negative=is_neg, labels=labels, expert=expert)
        i_exp = match_expert(cands, expert, valid, is_neg, cfg.loss.expert_match)
        out = m.score(enc, cands, valid, future_frame=batch["future_frame"], expert_index=i_exp)
        out.proposal_logits = prop.logits
        return out, targets, i_exp


    def _online_negatives(self, idx: torch.Tensor, vocab_labels: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Vocabulary neighbours of the top proposals whose PDMS is ``online_pdms_gap`` below their anchor's.

        Anchor-major, nearest first; up to ``data.max_negatives`` per scene (fewer are marked invalid).
        """
        cfg, vocab = self.cfg, self.model.proposal.vocabulary
        b = idx.shape[0]
        h = max(1, cfg.data.max_negatives)
        anchors = idx[:, : min(cfg.online_anchors, idx.shape[1])]  # (B, A)
        neigh = self.vocab_neighbours[anchors].flatten(1)  # (B, A*k)
        pdms = vocab_labels[..., -1]  # (B, V)
        k = self.vocab_neighbours.shape[1]
        gap = torch.gather(pdms, 1, anchors).repeat_interleave(k, dim=1) - torch.gather(pdms, 1, neigh)
        ok = gap >= cfg.online_pdms_gap
        pos = torch.arange(neigh.shape[1], device=idx.device).expand(b, -1)
        order = torch.argsort(torch.where(ok, pos, pos + neigh.shape[1]), dim=1)[:, :h]
        sel, sel_ok = torch.gather(neigh, 1, order), torch.gather(ok, 1, order)
        labels = torch.gather(vocab_labels, 1, sel[..., None].expand(-1, -1, vocab_labels.shape[-1]))
        return vocab[sel], labels, sel_ok


def vocab_neighbours(vocab: np.ndarray, k: int) -> torch.Tensor:
    """(V, k) indices of each vocabulary entry's nearest other entries by ADE (exact, via bank.Retriever)."""
    from bank.retrieval import Retriever

    k = min(k, len(vocab) - 1)
    _, idx = Retriever(vocab, "ade").knn(vocab, k + 1)
    return torch.from_numpy(np.ascontiguousarray(idx[:, 1:]).astype(np.int64))


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or "norm" in name or "pos" in name or "embed" in name.split(".")[-1] else
         decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class Trainer:
    """Holds model, optimiser, scheduler, data order and RNG state; :meth:`fit` is the loop."""

    def __init__(self, cfg: TrainConfig, dist_info: dist.DistInfo | None = None, log: Any = print):
        if cfg.hard_negatives == "off" and cfg.loss.hard_negatives:
            cfg = replace(cfg, loss=replace(cfg.loss, hard_negatives=False))
        self.cfg = cfg
        self.dist = dist_info or dist.DistInfo()
        self.device = resolve_device(cfg.device)
        self.log = log if self.dist.is_main else (lambda *a, **k: None)
        self.run_dir = Path(cfg.out_dir)
        if cfg.threads > 0 and self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        self._seed_everything(cfg.seed + self.dist.rank)
        d = cfg.data
        for key in ("shards", "vocab"):
            if not getattr(d, key):
                raise ValueError(f"data.{key} is required (see `dawam train --help`)")
        self.vocab = load_vocab(d.vocab)  # bank.io: (K, 8, 3) float32, validated
        use_mined = d.negatives and cfg.hard_negatives == "on" and cfg.negatives == "mined"
        self.paths = DataPaths(shards=Path(d.shards), labels=Path(d.labels) if d.labels else None,
                               negatives=Path(d.negatives) if use_mined else None)
        self.has_val_split = bool(list_shards(d.shards, d.val_split))
        self.train_ds = PlanningDataset(self.paths, d.train_split, self.vocab, image_hw=cfg.model.image_hw,
                                        factors=cfg.model.factors, max_negatives=d.max_negatives, cache=d.cache)
        self.model = DAWAM(cfg.model, self.vocab).to(self.device)
        if cfg.init_from:
            src = Path(cfg.init_from)
            ckpt = resolve(src, "best") if (src / "ckpt").exists() else src
            state, _, _ = load_checkpoint(ckpt, with_train_state=False)
            self.model.load_state_dict(state)
            self.log(f"initialised the model from {ckpt}")
        if cfg.trainable == "scorer":
            self.model.requires_grad_(False)
            self.model.scorer.requires_grad_(True)
        neigh = vocab_neighbours(self.vocab, cfg.online_neighbours) if cfg.negatives == "online" else None
        self.forward_module: nn.Module = _TrainForward(self.model, cfg, neigh).to(self.device)
        if self.dist.enabled:
            self.forward_module = nn.parallel.DistributedDataParallel(
                self.forward_module, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True)
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(_param_groups(self.model, o.weight_decay), lr=o.lr, betas=o.betas)
        per_epoch = max(1, len(self.train_ds) // (o.batch_size * self.dist.world_size))
        self.steps_per_epoch = per_epoch
        self.max_steps = o.max_steps if o.max_steps > 0 else o.epochs * per_epoch
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_lambda)
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.best_val: float | None = None

    # -- schedule, seeds, data order ------------------------------------------------------------------------------
    def _lr_lambda(self, step: int) -> float:
        o = self.cfg.optim
        if step < o.warmup_steps:
            return (step + 1) / max(1, o.warmup_steps)
        t = (step - o.warmup_steps) / max(1, self.max_steps - o.warmup_steps)
        return o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))

    @staticmethod
    def _seed_everything(seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed % (2**32))
        torch.manual_seed(seed)

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        """This rank's batches of ``epoch``: a seeded permutation, dropped remainder, strided over ranks."""
        g = torch.Generator().manual_seed(self.cfg.seed * 100_003 + epoch)
        perm = torch.randperm(len(self.train_ds), generator=g).tolist()
        bs, world = self.cfg.optim.batch_size, self.dist.world_size
        per_step = bs * world
        batches = []
        for s in range(len(perm) // per_step):
            chunk = perm[s * per_step:(s + 1) * per_step]
            batches.append(chunk[self.dist.rank::world][:bs])
        return batches or [perm[:bs]]

    def _loader(self, batches: list[list[int]]) -> torch.utils.data.DataLoader:
        nw = self.cfg.data.num_workers
        return torch.utils.data.DataLoader(self.train_ds, batch_sampler=batches, num_workers=nw,
                                           persistent_workers=False, pin_memory=self.device.type == "cuda",
                                           multiprocessing_context="fork" if nw > 0 and os.name == "posix"
                                           else None)

    # -- one step ---------------------------------------------------------------------------------------------------
    def _autocast(self) -> Any:
        p = self.cfg.precision
        use_bf16 = p == "bf16" or (p == "auto" and self.device.type == "cuda")
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=use_bf16)

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        self.model.train()
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        inp = ModelInput(frames=batch["frames"], ego_status=batch["ego_status"], command=batch["command"])
        with self._autocast():
            out, targets, i_exp = self.forward_module(inp, batch)
            terms = compute_losses(out, targets, self.cfg.loss, self.model.cfg.factors,
                                   self.model.cfg.continuous_factors, i_exp, self.model.proposal.vocabulary)
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        gnorm = 0.0
        if self.cfg.optim.grad_clip > 0:
            params = [p for p in self.model.parameters() if p.requires_grad]
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, self.cfg.optim.grad_clip))
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        momentum = self.model.after_optimizer_step(self.step)
        logs = {k: float(v.detach()) for k, v in terms.items()}
        logs["grad_norm"] = gnorm
        logs["lr"] = self.optimizer.param_groups[0]["lr"]
        if momentum is not None:
            logs["ema_momentum"] = momentum
        return logs

    # -- validation -----------------------------------------------------------------------------------------------
    def evaluate(self) -> dict[str, float] | None:
        from dawam.evaluate import evaluate

        d = self.cfg.data
        if not self.has_val_split:
            return None
        self.model.eval()
        res = evaluate(self.model, d.shards, d.val_split, self.vocab, image_hw=self.cfg.model.image_hw,
                       device=str(self.device), max_scenes=d.val_max_scenes or None, baselines=False)
        return {f"val_{k}": v for k, v in res.table["dawam"].items()}

    # -- state ------------------------------------------------------------------------------------------------------
    def train_state(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
            "best_val": -1.0 if self.best_val is None else self.best_val,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def load_train_state(self, st: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.step, self.epoch, self.batch_in_epoch = int(st["step"]), int(st["epoch"]), int(st["batch_in_epoch"])
        self.best_val = None if float(st["best_val"]) < 0 else float(st["best_val"])
        torch.set_rng_state(st["torch_rng"])
        if st.get("cuda_rng") and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(st["cuda_rng"])

    def save(self, metrics: dict[str, float] | None = None) -> Path:
        meta = {"config": to_dict(self.cfg), "metrics": metrics or {}, "epoch": self.epoch,
                "vocab": self.cfg.data.vocab, "vocab_shape": list(self.vocab.shape)}
        protect = ()
        best = self.run_dir / "best.json"
        if best.exists():
            protect = (Path(json.loads(best.read_text())["path"]),)
        return save_checkpoint(self.run_dir, self.step, self.model.state_dict(), self.train_state(), meta,
                               keep_last=self.cfg.keep_last, protect=protect)

    def resume(self, which: str = "latest") -> bool:
        if not list_checkpoints(self.run_dir):
            return False
        path = resolve(self.run_dir, which)
        model_state, train_state, _ = load_checkpoint(path)
        self.model.load_state_dict(model_state)
        self.load_train_state(train_state)
        self.log(f"resumed from {path} (step {self.step})")
        return True

    # -- the loop ---------------------------------------------------------------------------------------------------
    def fit(self, stop_at_step: int | None = None) -> dict[str, Any]:
        """Train to ``max_steps`` (or stop early at ``stop_at_step`` with a checkpoint, as an interruption would)."""
        cfg = self.cfg
        main = self.dist.is_main
        if main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.run_dir / "config.json", to_dict(cfg))
        metrics_path = self.run_dir / "metrics.jsonl"
        tb = _tensorboard(self.run_dir) if main else None
        counts = self.model.parameter_counts()
        self.log(f"train: {len(self.train_ds)} scenes, {self.steps_per_epoch} steps/epoch, {self.max_steps} steps, "
                 f"{counts['trainable']:,} trainable / {counts['total']:,} parameters, device {self.device}")
        last: dict[str, float] = {}
        t_last, seen = time.perf_counter(), 0
        while self.step < self.max_steps:
            batches = self._epoch_batches(self.epoch)
            remaining = batches[self.batch_in_epoch:]
            for batch in self._loader(remaining):
                logs = self.train_step(batch)
                self.batch_in_epoch += 1
                seen += batch["frames"].shape[0] * self.dist.world_size
                last = logs
                end = self.step >= self.max_steps
                if main and cfg.log_every and (self.step % cfg.log_every == 0 or end or self.step == 1):
                    dt = time.perf_counter() - t_last
                    logs["samples_per_s"] = seen / max(dt, 1e-9)
                    t_last, seen = time.perf_counter(), 0
                    self._log_line(logs, metrics_path, tb)
                if (cfg.val_every and self.step % cfg.val_every == 0) or end:
                    val = self.evaluate() if main else None
                    if val is not None and main:
                        self._log_line(val, metrics_path, tb, prefix="val")
                        is_best = self.best_val is None or val["val_PDMS"] > self.best_val
                        if is_best:
                            self.best_val = val["val_PDMS"]
                        path = self.save(val)
                        if is_best:
                            atomic_write_json(self.run_dir / "best.json",
                                              {"path": str(path), "step": self.step, "val_PDMS": self.best_val})
                    elif main and end:
                        self.save()
                    dist.barrier(self.dist)
                elif cfg.ckpt_every and self.step % cfg.ckpt_every == 0 and main:
                    self.save()
                if stop_at_step is not None and self.step >= stop_at_step and not end:
                    if main:
                        self.save()
                    return {"step": self.step, "last": last, "best_val_PDMS": self.best_val, "stopped": True}
                if end:
                    break
            if self.step >= self.max_steps:
                break
            self.epoch += 1
            self.batch_in_epoch = 0
        if main:
            best_path = self.run_dir / "best.json"
            if not best_path.exists():
                path = resolve(self.run_dir, "latest")
                atomic_write_json(best_path, {"path": str(path), "step": self.step, "val_PDMS": None})
            write_manifest(self.run_dir, stage="train", config=to_dict(cfg), inputs={},
                           counts={"steps": self.step, "train_scenes": len(self.train_ds),
                                   "best_val_PDMS": self.best_val, "parameters": counts})
        if tb is not None:
            tb.close()
        return {"step": self.step, "last": last, "best_val_PDMS": self.best_val}

    def _log_line(self, logs: dict[str, float], path: Path, tb: Any, prefix: str = "train") -> None:
        rec = {"step": self.step, "kind": prefix} | {k: round(v, 6) if isinstance(v, float) else v
                                                     for k, v in logs.items()}
        with open(path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if tb is not None:
            for k, v in logs.items():
                tb.add_scalar(f"{prefix}/{k}", v, self.step)
        if prefix == "train":
            keys = ("total", "pred", "factor", "score", "rank", "proposal")
            terms = " ".join(f"{k} {logs[k]:.4f}" for k in keys if k in logs)
            self.log(f"step {self.step:>6}/{self.max_steps} | {terms} | lr {logs['lr']:.2e} | "
                     f"{logs.get('samples_per_s', 0):.1f} samples/s")
        else:
            self.log(f"step {self.step:>6} | validation PDMS {logs['val_PDMS']:.1f} (NC {logs['val_NC']:.1f}, "
                     f"DAC {logs['val_DAC']:.1f}, EP {logs['val_EP']:.1f}, TTC {logs['val_TTC']:.1f}, "
                     f"C {logs['val_C']:.1f})")


def _tensorboard(run_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # noqa: BLE001 - tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tb"))


def train(cfg: TrainConfig, resume: str | None = None) -> dict[str, Any]:
    """Entry point of ``dawam train`` (also under torchrun)."""
    info = dist.init(resolve_device(cfg.device).type)
    try:
        trainer = Trainer(cfg, info)
        if resume:
            trainer.resume(resume)
        return trainer.fit()
    finally:
        dist.cleanup(info)
