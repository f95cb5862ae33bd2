"""Per-scene planning latency (encode + proposals + 32 candidate futures + scoring) for the tiny config on CPU and,
when a GPU is present, ViT-L in bf16.

    python benchmarks/plan_latency.py [--reps 20]
"""

from __future__ import annotations

import argparse
import time

import torch


def random_vocab(size: int, seed: int = 0) -> torch.Tensor:
    """(size, 8, 3) trajectories with driving-like spreads (x 10 m, y 2 m, yaw 0.1 rad)."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(size, 8, 3, generator=g) * torch.tensor([10.0, 2.0, 0.1])


def random_inputs(cfg, batch: int, device: str):
    """A ModelInput of random frames / ego status at the config's image size."""
    from dawam.batch import ModelInput

    h, w = cfg.image_hw
    return ModelInput(frames=torch.rand(batch, 2, 3, h, w), ego_status=torch.randn(batch, 5),
                      command=torch.ones(batch, dtype=torch.long)).to(device)


def bf16_on_cuda(device: str) -> torch.autocast:
    return torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=device == "cuda")


def seconds_per_call(fn, device: str, reps: int, warmup: int = 3) -> float:
    """Mean wall seconds of ``fn()`` after ``warmup`` calls, synchronising CUDA around the timed loop."""
    for _ in range(warmup):
        fn()
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    if device == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / reps


def latency_ms(cfg, device: str, reps: int, vocab_size: int) -> float:
    from dawam.model.dawam import DAWAM

    model = DAWAM(cfg, random_vocab(vocab_size)).to(device).eval()
    inp = random_inputs(cfg, 1, device)
    def plan() -> None:
        with bf16_on_cuda(device):
            model.plan(inp)

    return 1000 * seconds_per_call(plan, device, reps)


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
