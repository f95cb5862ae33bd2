"""Per-scene planning latency (encode + proposals + 32 candidate futures + scoring) for the tiny config on CPU and,
when a GPU is present, ViT-L in bf16.

    python benchmarks/plan_latency.py [--reps 20]
"""

from __future__ import annotations

import argparse
import time

import torch


def latency_ms(cfg, device: str, reps: int, vocab_size: int) -> float:
    from dawam.batch import ModelInput
    from dawam.model.dawam import DAWAM

    vocab = torch.randn(vocab_size, 8, 3) * torch.tensor([10.0, 2.0, 0.1])
    model = DAWAM(cfg, vocab).to(device).eval()
    h, w = cfg.image_hw
    inp = ModelInput(frames=torch.rand(1, 2, 3, h, w), ego_status=torch.randn(1, 5),
                     command=torch.ones(1, dtype=torch.long)).to(device)
    with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=device == "cuda"):
        for _ in range(3):
            model.plan(inp)
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(reps):
            model.plan(inp)
        if device == "cuda":
            torch.cuda.synchronize()
    return (time.perf_counter() - t0) / reps * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    from dawam.model.config import tiny_model_config, vitl_model_config

    print(f"tiny, CPU ({torch.get_num_threads()} threads), 32 candidates: "
          f"{latency_ms(tiny_model_config(), 'cpu', args.reps, 256):.1f} ms/scene")
    if torch.cuda.is_available():
        print(f"ViT-L, bf16, {torch.cuda.get_device_name()}, 32 candidates: "
              f"{latency_ms(vitl_model_config(), 'cuda', args.reps, 8192):.1f} ms/scene")
    else:
        print("ViT-L: no GPU here")


if __name__ == "__main__":
    main()
