"""PyTorch reference for rci-decomp's inference benchmark (`bench_inference`).

nn.LSTM (batch_first) + Linear head, length 40, input 37, hidden 64, no grad; prints
trajectories/s at batch 1, 64 and 1024, each the best of three ~0.3 s runs after a warm-up,
the same protocol as the Rust side.

    PYTHONPATH=/root/.cache/rci/torch-2.11.0 python3 benchmarks/lstm_inference.py
"""

import time

import torch

LEN, INPUT, HIDDEN = 40, 37, 64


def main() -> None:
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(INPUT, HIDDEN, batch_first=True).to(device).eval()
    head = torch.nn.Linear(HIDDEN, 1).to(device).eval()

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    def forward(x: torch.Tensor) -> torch.Tensor:
        out, _ = lstm(x)
        return head(out).squeeze(-1)

    print(f"torch {torch.__version__} device {device} threads {torch.get_num_threads()}")
    rates = {}
    with torch.no_grad():
        for b in (1, 64, 1024):
            x = torch.randn(b, LEN, INPUT, device=device)
            start, warm = time.perf_counter(), 0
            while warm < 3 or time.perf_counter() - start < 0.05:
                forward(x)
                warm += 1
            sync()
            per = (time.perf_counter() - start) / warm
            reps = min(max(int(0.3 / per) + 1, 3), 100_000)
            best = 0.0
            for _ in range(3):
                t = time.perf_counter()
                for _ in range(reps):
                    forward(x)
                sync()
                best = max(best, b * reps / (time.perf_counter() - t))
            rates[b] = best
            print(f"batch {b:5}: {best:10.0f} traj/s ({best / rates[1]:5.1f}x batch-1)")


if __name__ == "__main__":
    main()
