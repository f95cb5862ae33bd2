"""Training samples/s for the tiny recipe on CPU and, when a GPU is present, ViT-L (bf16, 32 candidates).

    python benchmarks/train_throughput.py [--steps 20]

Uses synthetic tensors of the right shapes (no data pipeline), so it measures the model step alone.
"""

from __future__ import annotations

import argparse

import torch


def bench(cfg, device: str, batch: int, steps: int, vocab_size: int = 256) -> float:
    from plan_latency import bf16_on_cuda, random_inputs, random_vocab, seconds_per_call

    from dawam.batch import TrainTargets
    from dawam.losses import LossConfig, compute_losses, match_expert
    from dawam.model.dawam import DAWAM

    vocab = random_vocab(vocab_size)
    model = DAWAM(cfg, vocab).to(device)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    h, w = cfg.image_hw
    n = cfg.num_candidates
    inp = random_inputs(cfg, batch, device)
    targets = TrainTargets(future_frame=torch.rand(batch, 3, h, w), candidates=vocab[:n][None].repeat(batch, 1, 1, 1),
                           candidate_valid=torch.ones(batch, n, dtype=torch.bool),
                           is_negative=torch.zeros(batch, n, dtype=torch.bool),
                           labels=torch.rand(batch, n, len(cfg.factors) + 1), expert=vocab[0][None].repeat(batch, 1, 1)
                           ).to(device)
    loss_cfg = LossConfig()

    def step() -> None:
        with bf16_on_cuda(device):  # forward and loss only; backward outside autocast
            idx = match_expert(targets.candidates, targets.expert, targets.candidate_valid, targets.is_negative)
            out = model(inp, targets.candidates, targets.candidate_valid, future_frame=targets.future_frame,
                        expert_index=idx)
            loss = compute_losses(out, targets, loss_cfg, cfg.factors, cfg.continuous_factors, idx,
                                  model.proposal.vocabulary)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.after_optimizer_step(1)

    return batch / seconds_per_call(step, device, steps, warmup=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    from dawam.model.config import tiny_model_config, vitl_model_config

    print(f"tiny, CPU ({torch.get_num_threads()} threads), batch 16 × 32 candidates: "
          f"{bench(tiny_model_config(), 'cpu', 16, args.steps):.1f} samples/s")
    if torch.cuda.is_available():
        print(f"ViT-L + LoRA, bf16, {torch.cuda.get_device_name()}, batch 8 × 32 candidates: "
              f"{bench(vitl_model_config(), 'cuda', 8, args.steps, 1024):.1f} samples/s")
    else:
        print("ViT-L: no GPU here (run on a CUDA machine for the bf16 figure)")


if __name__ == "__main__":
    main()
