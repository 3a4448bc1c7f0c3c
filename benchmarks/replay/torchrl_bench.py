"""TorchRL baseline of benchmarks/replay: a ReplayBuffer on LazyTensorStorage holding what
TorchRL users store for pixel DDPG/DrQ — the stacked observation (3 frames of 3x84x84 =
9x84x84 uint8) and the stacked next observation, proprio 42, action 9, reward, discount —
sampled uniformly at batch 256. Prints key=value lines: insert and sample rates and the
resident memory per stored transition (RSS growth while filling / capacity)."""

import os
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler


def rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def main() -> None:
    capacity = int(os.environ.get("BENCH_TORCHRL_CAPACITY", "20000"))
    seconds = float(os.environ.get("BENCH_SECONDS", "3"))
    batch = 256
    torch.set_num_threads(os.cpu_count() or 1)
    chunk = 1000
    frames = torch.randint(0, 256, (chunk + 3, 3, 84, 84), dtype=torch.uint8)
    obs = torch.cat([frames[0:chunk], frames[1 : chunk + 1], frames[2 : chunk + 2]], dim=1)
    next_obs = torch.cat([frames[1 : chunk + 1], frames[2 : chunk + 2], frames[3 : chunk + 3]], dim=1)
    data = TensorDict(
        {
            "obs": obs,
            "proprio": torch.randn(chunk, 42),
            "action": torch.rand(chunk, 9) * 2 - 1,
            "reward": torch.randn(chunk, 1),
            "discount": torch.ones(chunk, 1),
            "next": {"obs": next_obs, "proprio": torch.randn(chunk, 42)},
        },
        batch_size=[chunk],
    )
    buffer = ReplayBuffer(storage=LazyTensorStorage(capacity), sampler=RandomSampler(), batch_size=batch)
    before = rss_bytes()
    started = time.perf_counter()
    for _ in range(capacity // chunk):
        buffer.extend(data)
    insert_s = time.perf_counter() - started
    per_transition = (rss_bytes() - before) / capacity
    buffer.sample()  # warm-up
    samples = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        sampled = buffer.sample()
        samples += sampled.batch_size[0]
    elapsed = time.perf_counter() - started
    transition_bytes = sum(v.numel() * v.element_size() for v in data[0].values(True, True))
    print(f"torchrl_capacity={capacity}")
    print(f"torchrl_threads={torch.get_num_threads()}")
    print(f"torchrl_insert_per_s={capacity / insert_s:.0f}")
    print(f"torchrl_transitions_per_s={samples / elapsed:.0f}")
    print(f"torchrl_gb_s={samples * transition_bytes / elapsed / 1e9:.2f}")
    print(f"torchrl_bytes_per_transition={per_transition:.0f}")


if __name__ == "__main__":
    main()
