"""``dawam train``: one readable step loop with all resumable state explicit.

Per step: encode the two history frames once, let the proposal module pick N vocabulary candidates, look up their
labels (precomputed by the label stage, or computed in the loader), append the scene's hard negatives, match the
expert to the nearest generated candidate, score every candidate with its own predicted future, and optimise
L = λ_pred L_pred + λ_factor L_factor + λ_score L_score + λ_rank L_rank + λ_proposal L_proposal.

The run directory is locked for the whole training (a second ``dawam train --out SAME`` fails naming the holder),
holds a copy of the vocabulary it was trained with, and is written so that a run killed at any moment and resumed
ends with the same ``metrics.jsonl``, ``best.json`` and checkpoint tensors as an uninterrupted one (CPU, same
threads): checkpoints are atomic, ``metrics.jsonl`` is cut back to the resumed step, and every RNG and the position
in the data order are saved. A non-finite loss term stops training before the optimiser step, naming the step and
the term.
"""

from __future__ import annotations

import copy
import json
import math
import random
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bank.io import load_vocab
from dawam import dist
from dawam.batch import ModelInput, TrainTargets
from dawam.checkpoint import (
    clean_stale,
    list_checkpoints,
    load_checkpoint,
    resolve,
    save_checkpoint,
    step_dir,
    write_best,
)
from dawam.config import EGO_NOISE_SCALE, AugmentConfig, TrainConfig
from dawam.data import DataPaths, PlanningDataset
from dawam.dist import resolve_device
from dawam.losses import LOSS_TERMS, compute_losses, match_expert
from dawam.model.dawam import DAWAM
from dawam.model.ema import ema_pairs, ema_update_
from dawam.run import RUN_VOCAB
from dawam_core.config import ConfigError, from_dict, to_dict
from dawam_core.io import (
    ArtifactError,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    locked_dir,
    sha256_file,
)
from dawam_core.manifest import write_manifest
from pipeline.formats.shard import list_shards

__all__ = ["NonFiniteLossError", "TrainForward", "Trainer", "forward_losses", "resolve_device", "train"]

class NonFiniteLossError(RuntimeError):
    """A loss term or the gradient norm went NaN/inf; training stopped before the optimiser step."""


class TrainForward(nn.Module):
    """The one training forward: encode → propose → (labels, negatives) → match the expert → score, inside one
    forward so DDP sees every parameter use. :func:`forward_losses` adds the loss terms.

    ``forward(inp, batch)`` builds the candidates from the model's proposals, the batch's vocabulary labels and its
    hard negatives (``dawam train``); ``forward(inp, targets=tt)`` scores given candidates (tests and probes) on the
    same path. Returns ``(ModelOutput with proposal_logits, TrainTargets, expert index (B,))``.
    """

    def __init__(self, model: DAWAM, cfg: TrainConfig, vocab_neighbours: torch.Tensor | None = None):
        super().__init__()
        self.model = model
        self.cfg = cfg
        # (V, k) nearest vocabulary entries of each entry (ADE), for online hard negatives
        self.register_buffer("vocab_neighbours", vocab_neighbours, persistent=False)

    def forward(self, inp: ModelInput, batch: dict[str, torch.Tensor] | None = None,
                targets: TrainTargets | None = None) -> tuple[Any, TrainTargets, torch.Tensor]:
        m, cfg = self.model, self.cfg
        enc = m.encode(inp)
        if targets is None:
            if batch is None:
                raise ValueError("TrainForward: pass a training batch or TrainTargets")
            prop = m.propose(enc, m.cfg.num_candidates)
            targets = self._targets(prop.indices.detach(), batch)
            logits, label_logits = prop.logits, prop.label_logits
        elif m.proposal is not None:
            logits, label_logits = m.proposal.forward_with_labels(enc.context, enc.ego)
        else:
            logits, label_logits = None, None
        i_exp = match_expert(targets.candidates, targets.expert, targets.candidate_valid, targets.is_negative,
                             cfg.loss.expert_match)
        out = m.score(enc, targets.candidates, targets.candidate_valid, future_frame=targets.future_frame,
                      expert_index=i_exp, vocab_logits=logits)
        out.proposal_logits, out.vocab_label_logits = logits, label_logits
        return out, targets, i_exp

    def _targets(self, idx: torch.Tensor, batch: dict[str, torch.Tensor]) -> TrainTargets:
        """Candidates = proposals (+ the entry nearest the expert) with their labels, then the hard negatives."""
        cfg, vocab = self.cfg, self.model.proposal.vocabulary
        expert = batch["expert"]
        if cfg.train_candidates == "topk_plus_nearest":
            ade = (vocab[None, :, :, :2] - expert[:, None, :, :2]).norm(dim=-1).mean(-1)  # (B, V)
            nearest = ade.argmin(dim=1)
            present = (idx == nearest[:, None]).any(dim=1)
            idx = idx.clone()
            idx[:, -1] = torch.where(present, idx[:, -1], nearest)
        extra = cfg.augment.random_candidates
        if extra > 0:  # uniformly drawn vocabulary entries, scored and supervised with their labels too
            rand = torch.randint(0, vocab.shape[0], (idx.shape[0], extra), device=idx.device)
            idx = torch.cat([idx, rand], dim=1)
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
        return TrainTargets(future_frame=batch["future_frame"], candidates=cands, candidate_valid=valid,
                            is_negative=is_neg, labels=labels, expert=expert, vocab_labels=batch["vocab_labels"])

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


def augment_input(inp: ModelInput, aug: AugmentConfig) -> ModelInput:
    """Training augmentation of the planner's inputs (``augment.*``); draws from the global torch RNG, whose state
    the checkpoints save, so a resumed run draws the same noise. Identity when every knob is 0."""
    frames, ego = inp.frames, inp.ego_status
    b = frames.shape[0]
    if aug.frame_jitter > 0:
        a = aug.frame_jitter
        gain = 1.0 + a * (2.0 * torch.rand(b, 1, 1, 1, 1, device=frames.device) - 1.0)
        offset = a * (torch.rand(b, 1, frames.shape[2], 1, 1, device=frames.device) - 0.5)
        frames = (frames * gain + offset).clamp(0.0, 1.0)
    if aug.ego_noise > 0:
        scale = torch.tensor(EGO_NOISE_SCALE, device=ego.device, dtype=ego.dtype)[: ego.shape[1]]
        ego = ego + aug.ego_noise * scale * torch.randn_like(ego)
    if frames is inp.frames and ego is inp.ego_status:
        return inp
    return replace(inp, frames=frames, ego_status=ego)


def vocab_neighbours(vocab: np.ndarray, k: int) -> torch.Tensor:
    """(V, k) indices of each vocabulary entry's nearest other entries by ADE (exact, via bank.Retriever)."""
    from bank.retrieval import Retriever

    k = min(k, len(vocab) - 1)
    _, idx = Retriever(vocab, "ade").knn(vocab, k + 1)
    return torch.from_numpy(np.ascontiguousarray(idx[:, 1:]).astype(np.int64))


def forward_losses(forward_module: nn.Module, inp: ModelInput, *, batch: dict[str, torch.Tensor] | None = None,
                   targets: TrainTargets | None = None) -> tuple[Any, dict[str, torch.Tensor]]:
    """The training path: :class:`TrainForward` (or its DDP wrapper) then every loss term (``compute_losses``)."""
    core: TrainForward = getattr(forward_module, "module", forward_module)
    out, targets, i_exp = forward_module(inp, batch, targets)
    m = core.model
    vocab = m.proposal.vocabulary if m.proposal is not None else None
    return out, compute_losses(out, targets, core.cfg.loss, m.cfg.factors, m.cfg.continuous_factors, i_exp, vocab)


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or "norm" in name or "pos" in name or "embed" in name.split(".")[-1] else
         decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _absolute(p: str) -> str:
    return str(Path(p).expanduser().resolve()) if p else p


def _absolute_paths(cfg: TrainConfig) -> TrainConfig:
    """Data paths as absolute paths: the stored config then works from any working directory."""
    d = cfg.data
    data = replace(d, shards=_absolute(d.shards), vocab=_absolute(d.vocab), labels=_absolute(d.labels),
                   negatives=_absolute(d.negatives))
    return replace(cfg, data=data, init_from=_absolute(cfg.init_from))


def _check_vocab_arg(path: str) -> None:
    p = Path(path)
    if p.is_dir():
        raise ArtifactError(f"data.vocab (--vocab) {p}: is a directory; pass a vocabulary file such as "
                            "BANK/vocab_256.npy")
    if not p.exists():
        raise FileNotFoundError(f"data.vocab (--vocab) {p}: no such vocabulary file")


def _worker_error(e: BaseException) -> BaseException:
    """An exception a DataLoader worker re-raised carries the worker's whole traceback in its message; keep the
    original error's last line, so the CLI still prints one line."""
    text = str(e.args[0]) if e.args else str(e)
    if "DataLoader worker" not in text or "Traceback" not in text:
        return e
    last = [ln for ln in text.strip().splitlines() if ln.strip()][-1]
    name, sep, msg = last.partition(": ")
    if sep and name.replace(".", "").replace("_", "").isalnum():
        last = msg
    try:
        return type(e)(last)
    except Exception:  # noqa: BLE001 - exception types with other constructors
        return RuntimeError(last)


# Keys a resumed run may change: how long it trains, how often it logs, validates and checkpoints, where it runs, and
# where its inputs now lie (their contents are checked by hash when training starts). Any other change would make the
# checkpoints a mix of two configurations, so resuming refuses it.
RESUMABLE_KEYS: frozenset[str] = frozenset({
    "optim.max_steps", "optim.epochs", "log_every", "val_every", "ckpt_every", "keep_last", "threads", "device",
    "data.num_workers", "data.cache", "data.shards", "data.vocab", "data.labels", "data.negatives", "out_dir",
    "init_from"})


def config_changes(stored: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """``key: old -> new`` for every leaf of two config dicts (``to_dict``, JSON-normalised) that differs, outside
    :data:`RESUMABLE_KEYS`."""
    out = []
    for k in sorted(set(stored) | set(current)):
        key = f"{prefix}{k}"
        a, b = stored.get(k), current.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_changes(a, b, key + ".")
        elif a != b and key not in RESUMABLE_KEYS:
            out.append(f"{key}: {a!r} -> {b!r}")
    return out


def check_run_config(run_dir: Path, cfg: TrainConfig) -> None:
    """Refuse, in one line naming the keys, to continue (or reuse) ``run_dir`` when its ``config.json`` differs from
    ``cfg`` outside :data:`RESUMABLE_KEYS`; a run directory without one passes."""
    stored_cfg = Path(run_dir) / "config.json"
    if not stored_cfg.exists():
        return
    try:
        # read as a checkpoint's config is (from_dict): a key the file lacks was added after the run, and its default
        # is the behaviour the run was trained with
        stored = from_dict(TrainConfig, json.loads(stored_cfg.read_text()))
    except ValueError as e:  # not JSON, or a key or value TrainConfig rejects (ConfigError)
        raise ArtifactError(f"{stored_cfg}: not a readable run configuration ({e})") from None
    as_json = [json.loads(json.dumps(to_dict(c))) for c in (stored, cfg)]  # tuples and lists compare alike
    changes = config_changes(*as_json)
    if changes:
        more = f"; {len(changes) - 4} more" if len(changes) > 4 else ""
        raise ArtifactError(f"{stored_cfg}: the run was trained with another configuration ({'; '.join(changes[:4])}"
                            f"{more}): resume with the run's configuration or use another --out")


class Trainer:
    """Holds model, optimiser, scheduler, data order and RNG state; :meth:`fit` is the loop."""

    def __init__(self, cfg: TrainConfig, dist_info: dist.DistInfo | None = None, log: Any = print):
        if cfg.hard_negatives == "off" and cfg.loss.hard_negatives:
            cfg = replace(cfg, loss=replace(cfg.loss, hard_negatives=False))
        d = cfg.data
        for key in ("shards", "vocab"):
            if not getattr(d, key):
                raise ConfigError(f"data.{key} is required (--{key}; see `dawam train --help`)")
        cfg = _absolute_paths(cfg)
        self.cfg = cfg
        self.dist = dist_info or dist.DistInfo()
        self.device = resolve_device(cfg.device)
        self.log = log if self.dist.is_main else (lambda *a, **k: None)
        self.run_dir = Path(cfg.out_dir)
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise ConfigError(f"out_dir (--out) {self.run_dir}: exists and is not a directory")
        if cfg.threads > 0 and self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        self._seed_everything(cfg.seed + self.dist.rank)
        d = cfg.data
        _check_vocab_arg(d.vocab)
        self.vocab = load_vocab(d.vocab)  # bank.io: (K, 8, 3) float32, validated
        self.vocab_sha256 = sha256_file(d.vocab)
        use_mined = d.negatives and cfg.hard_negatives == "on" and cfg.negatives == "mined"
        self.paths = DataPaths(shards=Path(d.shards), labels=Path(d.labels) if d.labels else None,
                               negatives=Path(d.negatives) if use_mined else None, vocab_sha256=self.vocab_sha256)
        self.has_val_split = bool(list_shards(d.shards, d.val_split))
        if not self.has_val_split:
            splits = sorted({s.split for s in list_shards(d.shards)})
            self.log(f"train: warning: no validation split {d.val_split!r} in {d.shards} (it has {splits}): no "
                     "validation; the last checkpoint counts as best. Set data.val_split (--set data.val_split=NAME)")
        self.train_ds = PlanningDataset(self.paths, d.train_split, self.vocab, image_hw=cfg.model.image_hw,
                                        factors=cfg.model.factors, max_negatives=d.max_negatives, cache=d.cache,
                                        camera_crop=cfg.model.camera_crop)
        self.model = DAWAM(cfg.model, self.vocab).to(self.device)
        if cfg.init_from:
            src = Path(cfg.init_from)
            ckpt = resolve(src, "best") if (src / "ckpt").exists() else src
            state, _, meta = load_checkpoint(ckpt, with_train_state=False)
            want = meta.get("vocab_sha256")
            if want and want != self.vocab_sha256:  # the state would overwrite the proposal module's vocabulary
                raise ArtifactError(f"init_from {ckpt}: trained with another vocabulary (sha256 {want[:12]}…) than "
                                    f"data.vocab {d.vocab} (sha256 {self.vocab_sha256[:12]}…)")
            self.model.load_state_dict(state)
            self.log(f"initialised the model from {ckpt}")
        if cfg.trainable == "scorer":
            self.model.requires_grad_(False)
            self.model.scorer.requires_grad_(True)
        # the weight average (optim.weight_average) is a second copy that validation, checkpoints and inference use
        self.averaged: DAWAM | None = None
        if cfg.optim.weight_average > 0:
            self.averaged = copy.deepcopy(self.model).requires_grad_(False)
        neigh = vocab_neighbours(self.vocab, cfg.online_neighbours) if cfg.negatives == "online" else None
        self.forward_module: nn.Module = TrainForward(self.model, cfg, neigh).to(self.device)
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
        self.best_step: int | None = None
        self._continuing = False  # True once this trainer's state matches the run directory's (resumed or fitted)
        self._saved_step: int | None = None
        # PDM contexts of the validation scenes, built at the first validation and reused (they depend only on the
        # scenes); the process-wide dawam.evaluate.CONTEXT_CACHE instead when a caller has switched it on
        self._val_contexts: dict[tuple[str, str, str], Any] | None = None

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
        if not batches:  # fewer scenes than one step needs: one short batch per rank, never the same scenes twice
            if len(perm) < world:
                raise ConfigError(f"data.train_split {self.cfg.data.train_split!r} has {len(perm)} scenes, fewer than "
                                  f"the {world} ranks; add scenes or use fewer processes")
            batches = [perm[self.dist.rank::world][:bs]]
            if world > 1 and epoch == 0:
                self.log(f"train: warning: {len(perm)} training scenes < batch_size {bs} × {world} ranks: each rank "
                         "trains on its own short batch")
        return batches

    def _loader(self, batches: list[list[int]]) -> torch.utils.data.DataLoader:
        nw = self.cfg.data.num_workers
        # its own generator: creating a loader must not draw from the global RNG (a resumed run creates one
        # mid-epoch, an uninterrupted run does not)
        g = torch.Generator().manual_seed((self.cfg.seed * 100_003 + self.epoch) * 100_003 + self.batch_in_epoch)
        return torch.utils.data.DataLoader(self.train_ds, batch_sampler=batches, num_workers=nw,
                                           persistent_workers=False, pin_memory=self.device.type == "cuda",
                                           generator=g, multiprocessing_context="fork" if nw > 0 else None)

    @staticmethod
    def _batches(loader: torch.utils.data.DataLoader) -> Iterator[dict[str, torch.Tensor]]:
        it = iter(loader)
        while True:
            try:
                batch = next(it)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - re-raised with the worker's traceback cut to its last line
                err = _worker_error(e)
                if err is e:
                    raise
                raise err from None
            yield batch

    # -- one step ---------------------------------------------------------------------------------------------------
    def _autocast(self) -> Any:
        p = self.cfg.precision
        use_bf16 = p == "bf16" or (p == "auto" and self.device.type == "cuda")
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=use_bf16)

    def _check_finite(self, terms: dict[str, torch.Tensor]) -> None:
        """Stop (on every rank alike) when any loss term is NaN/inf, naming the step and the first bad term."""
        names = [k for k in LOSS_TERMS if k in terms] + sorted(k for k in terms if k.startswith("factor_"))
        names.append("total")
        vals = torch.stack([terms[k].detach().float().reshape(()) for k in names])
        ok = dist.all_true(torch.isfinite(vals), self.dist).cpu().tolist()
        if all(ok):
            return
        bad = [n for n, good in zip(names, ok) if not good]
        local = vals.cpu().tolist()
        first = bad[0]
        value = local[names.index(first)]
        what = f"is {value}" if not math.isfinite(value) else "is non-finite on another rank"
        ckpts = list_checkpoints(self.run_dir)
        last = f"last checkpoint: step {ckpts[-1][0]}" if ckpts else "no checkpoint was written"
        raise NonFiniteLossError(f"step {self.step + 1}: loss term '{first}' {what} (non-finite: {', '.join(bad)}); "
                                 f"training stopped before the optimiser step, weights unchanged ({last}); lower "
                                 "optim.lr or check the inputs")

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        self.model.train()
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        inp = augment_input(ModelInput(frames=batch["frames"], ego_status=batch["ego_status"],
                                       command=batch["command"]), self.cfg.augment)
        with self._autocast():
            _, terms = forward_losses(self.forward_module, inp, batch=batch)
        self._check_finite(terms)
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        params = [p for p in self.model.parameters() if p.requires_grad]
        if self.cfg.optim.grad_clip > 0:
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, self.cfg.optim.grad_clip))
        else:
            grads = [p.grad for p in params if p.grad is not None]
            gnorm = float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0
        if not math.isfinite(gnorm):  # gradients are all-reduced, so every rank sees the same norm
            raise NonFiniteLossError(f"step {self.step + 1}: gradient norm is {gnorm} although every loss term is "
                                     "finite; training stopped before the optimiser step, weights unchanged")
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        momentum = self.model.after_optimizer_step(self.step)
        if self.averaged is not None:
            decay = min(self.cfg.optim.weight_average, (1 + self.step) / (10 + self.step))
            ema_update_(*ema_pairs(self.model, self.averaged), decay)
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
        from dawam import evaluate as ev

        if self._val_contexts is None:
            self._val_contexts = ev.CONTEXT_CACHE if ev.CONTEXT_CACHE is not None else {}
        model = self.inference_model()
        model.eval()
        res = evaluate(model, d.shards, d.val_split, self.vocab, image_hw=self.cfg.model.image_hw,
                       device=str(self.device), max_scenes=d.val_max_scenes or None, baselines=False,
                       context_cache=self._val_contexts)
        return {f"val_{k}": v for k, v in res.table["dawam"].items()}

    def inference_model(self) -> DAWAM:
        """What validation, ``model.pt`` and so eval/plan use: the weight average when on (its target encoder
        synced first), else the model."""
        if self.averaged is None:
            return self.model
        # the EMA target encoder is not averaged (it is an average already); keep the averaged copy's in step with it
        if self.averaged.target_encoder is not None:
            self.averaged.target_encoder.load_state_dict(self.model.target_encoder.state_dict())
        return self.averaged

    # -- state ------------------------------------------------------------------------------------------------------
    def train_state(self) -> dict[str, Any]:
        np_state = np.random.get_state()
        py_state = random.getstate()
        online = {} if self.averaged is None else {"online_model": self.model.state_dict()}
        return online | {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
            "best_val": -1.0 if self.best_val is None else self.best_val,
            "best_step": -1 if self.best_step is None else self.best_step,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "numpy_rng": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                          "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
            "python_rng": {"version": int(py_state[0]), "state": list(py_state[1]), "gauss": py_state[2]},
        }

    def load_train_state(self, st: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.step, self.epoch, self.batch_in_epoch = int(st["step"]), int(st["epoch"]), int(st["batch_in_epoch"])
        self.best_val = None if float(st["best_val"]) < 0 else float(st["best_val"])
        best_step = int(st.get("best_step", -1))
        self.best_step = None if best_step < 0 else best_step
        torch.set_rng_state(st["torch_rng"])
        if st.get("cuda_rng") and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(st["cuda_rng"])
        if "numpy_rng" in st:
            n = st["numpy_rng"]
            np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                                 n["gauss"]))
        if "python_rng" in st:
            p = st["python_rng"]
            random.setstate((p["version"], tuple(p["state"]), p["gauss"]))

    def save(self, metrics: dict[str, float] | None = None) -> Path:
        meta = {"config": to_dict(self.cfg), "metrics": metrics or {}, "epoch": self.epoch,
                "vocab": RUN_VOCAB, "vocab_sha256": self.vocab_sha256, "vocab_source": self.cfg.data.vocab,
                "vocab_shape": list(self.vocab.shape)}
        protect = (step_dir(self.run_dir, self.best_step),) if self.best_step is not None else ()
        path = save_checkpoint(self.run_dir, self.step, self.inference_model().state_dict(), self.train_state(), meta,
                               keep_last=self.cfg.keep_last, protect=protect)
        self._saved_step = self.step
        return path

    def resume(self, which: str = "latest") -> bool:
        """Restore model, optimiser, scheduler, RNGs and data position from a checkpoint; False if there is none."""
        if not list_checkpoints(self.run_dir):
            return False
        path = resolve(self.run_dir, which)
        check_run_config(self.run_dir, self.cfg)
        model_state, train_state, meta = load_checkpoint(path)
        want = meta.get("vocab_sha256")
        if want and want != self.vocab_sha256:
            raise ArtifactError(f"{path}: the run was trained with another vocabulary (sha256 {want[:12]}…, kept as "
                                f"{self.run_dir / RUN_VOCAB}); data.vocab {self.cfg.data.vocab} has sha256 "
                                f"{self.vocab_sha256[:12]}…: resume with the run's vocabulary or use another --out")
        if self.averaged is not None:
            if "online_model" not in train_state:
                raise ArtifactError(f"{path}: optim.pt has no online_model (the weights as trained, which "
                                    "optim.weight_average keeps beside the average in model.pt)")
            self.averaged.load_state_dict(model_state)
            model_state = train_state["online_model"]
        self.model.load_state_dict(model_state)
        self.load_train_state(train_state)
        self._continuing = True
        self._saved_step = self.step
        self.log(f"resumed from {path} (step {self.step})")
        return True

    # -- the run directory ------------------------------------------------------------------------------------------
    @contextmanager
    def _run_lock(self) -> Iterator[None]:
        if not self.dist.is_main:  # only rank 0 writes to the run directory
            yield
            return
        with locked_dir(self.run_dir, "dawam train"):
            yield

    def _prepare_run_dir(self, metrics_path: Path) -> None:
        """(rank 0, under the lock) refuse to mix runs, link the vocabulary, cut metrics back to the resumed step."""
        ckpts = list_checkpoints(self.run_dir)
        if ckpts and not self._continuing:
            raise ValueError(f"out_dir (--out) {self.run_dir} already holds a run (checkpoints up to step "
                             f"{ckpts[-1][0]}); pass --resume to continue it or choose another --out")
        run_vocab = self.run_dir / RUN_VOCAB
        if not run_vocab.exists() or sha256_file(run_vocab) != self.vocab_sha256:
            atomic_write_bytes(run_vocab, Path(self.cfg.data.vocab).read_bytes())
        atomic_write_json(self.run_dir / "config.json", to_dict(self.cfg))
        self._truncate_metrics(metrics_path)
        if self.best_step is not None:
            write_best(self.run_dir, self.best_step, self.best_val)
        else:
            (self.run_dir / "best.json").unlink(missing_ok=True)

    def _truncate_metrics(self, path: Path) -> None:
        """Keep the records up to the current step: what a killed run logged after its last checkpoint is redone."""
        if not path.exists():
            return
        lines = path.read_text().splitlines(keepends=True)
        keep = []
        for n, line in enumerate(lines):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if n == len(lines) - 1:  # a line cut short by a kill
                    break
                raise ArtifactError(f"{path}: line {n + 1} is not JSON") from None
            if isinstance(rec, dict) and int(rec.get("step", 0)) <= self.step:
                keep.append(line if line.endswith("\n") else line + "\n")
        if len(keep) != len(lines):
            atomic_write_text(path, "".join(keep))

    def _inputs(self) -> dict[str, str]:
        d = self.cfg.data
        out = {d.vocab: self.vocab_sha256}
        for p in (d.shards, d.labels, self.paths.negatives):
            if p and (Path(p) / "manifest.json").exists():
                out[str(Path(p) / "manifest.json")] = sha256_file(Path(p) / "manifest.json")
        return out

    # -- the loop ---------------------------------------------------------------------------------------------------
    def fit(self, stop_at_step: int | None = None, resume: str | None = None) -> dict[str, Any]:
        """Train to ``max_steps`` (or stop early at ``stop_at_step`` with a checkpoint, as an interruption would).

        ``resume`` (``latest``, ``best`` or a step) continues from a checkpoint of the run directory when it has one.
        The run directory is locked from before the resume to the end.
        """
        with self._run_lock():
            main = self.dist.is_main
            if main:
                clean_stale(self.run_dir)
            if resume:
                self.resume(resume)
            metrics_path = self.run_dir / "metrics.jsonl"
            if main:
                self._prepare_run_dir(metrics_path)
            self._continuing = True
            return self._loop(stop_at_step, metrics_path)

    def _loop(self, stop_at_step: int | None, metrics_path: Path) -> dict[str, Any]:
        cfg = self.cfg
        main = self.dist.is_main
        tb = _tensorboard(self.run_dir, self.step) if main else None
        counts = self.model.parameter_counts()
        self.log(f"train: {len(self.train_ds)} scenes, {self.steps_per_epoch} steps/epoch, {self.max_steps} steps, "
                 f"{counts['trainable']:,} trainable / {counts['total']:,} parameters, device {self.device}")
        last: dict[str, float] = {}
        t_last, seen = time.perf_counter(), 0
        try:
            while self.step < self.max_steps:
                batches = self._epoch_batches(self.epoch)
                remaining = batches[self.batch_in_epoch:]
                for batch in self._batches(self._loader(remaining)):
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
                                self.best_val, self.best_step = val["val_PDMS"], self.step
                            self.save(val)  # the checkpoint records the best so far, so a resume restores best.json
                            if is_best:
                                write_best(self.run_dir, self.best_step, self.best_val)
                        elif main and end:
                            self.save()
                        dist.barrier(self.dist)
                    elif cfg.ckpt_every and self.step % cfg.ckpt_every == 0 and main:
                        self.save()
                    if stop_at_step is not None and self.step >= stop_at_step and not end:
                        if main and self._saved_step != self.step:
                            self.save()
                        return {"step": self.step, "last": last, "best_val_PDMS": self.best_val, "stopped": True}
                    if end:
                        break
                if self.step >= self.max_steps:
                    break
                self.epoch += 1
                self.batch_in_epoch = 0
            if main:
                if self._saved_step != self.step:  # resumed at max_steps from a checkpoint of another step
                    self.save()
                if self.best_step is None:
                    write_best(self.run_dir, self.step, None)
                write_manifest(self.run_dir, stage="train", config=to_dict(cfg), inputs=self._inputs(),
                               counts={"steps": self.step, "train_scenes": len(self.train_ds),
                                       "best_val_PDMS": self.best_val, "parameters": counts},
                               extra={"vocab": RUN_VOCAB, "vocab_sha256": self.vocab_sha256})
        finally:
            if tb is not None:
                tb.close()
        return {"step": self.step, "last": last, "best_val_PDMS": self.best_val}

    def _log_line(self, logs: dict[str, float], path: Path, tb: Any, prefix: str = "train") -> None:
        # metrics.jsonl holds only what the computation determines (no timing), so a resumed run writes the same file
        rec = {"step": self.step, "kind": prefix} | {k: round(v, 6) if isinstance(v, float) else v
                                                     for k, v in logs.items() if k != "samples_per_s"}
        try:
            with open(path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        except OSError as e:
            raise OSError(e.errno, f"cannot append to the metrics log ({e.strerror or e})", str(path)) from None
        if tb is not None:
            for k, v in logs.items():
                tb.add_scalar(f"{prefix}/{k}", v, self.step)
        if prefix == "train":
            keys = ("total",) + LOSS_TERMS
            terms = " ".join(f"{k} {logs[k]:.4f}" for k in keys if k in logs)
            self.log(f"step {self.step:>6}/{self.max_steps} | {terms} | lr {logs['lr']:.2e} | "
                     f"{logs.get('samples_per_s', 0):.1f} samples/s")
        else:
            self.log(f"step {self.step:>6} | validation PDMS {logs['val_PDMS']:.1f} (NC {logs['val_NC']:.1f}, "
                     f"DAC {logs['val_DAC']:.1f}, EP {logs['val_EP']:.1f}, TTC {logs['val_TTC']:.1f}, "
                     f"C {logs['val_C']:.1f})")


def _tensorboard(run_dir: Path, step: int) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # noqa: BLE001 - tensorboard is optional
        return None
    # purge_step drops the events a killed run logged after the checkpoint this one resumed from
    return SummaryWriter(str(run_dir / "tb"), purge_step=step + 1 if step else None)


def train(cfg: TrainConfig, resume: str | None = None) -> dict[str, Any]:
    """Entry point of ``dawam train`` (also under torchrun)."""
    info = dist.init(resolve_device(cfg.device).type)
    try:
        return Trainer(cfg, info).fit(resume=resume)
    finally:
        dist.cleanup(info)
