"""The MERL update of mmrl-learner (learner/src/agents/merl.rs) written in PyTorch, for the
learner benchmark: the same networks (DrQ-v2 conv encoder, per-modality Linear ->
LayerNorm -> tanh fusion, decoupled for actor and critic, LayerNorm MLPs, twin Q, Polyak
target of the Q MLPs), the same update order and losses, Adam, random-shift augmentation
as the same clamped-index crop (and DrQ-v2's grid_sample for comparison).

Prints key=value lines like learner-bench: paper_update_ms, paper_aug_ms, cpu_update_ms.
`--device cpu|cuda|cuda:N` as learner-bench's; on CUDA every timer is read after
torch.cuda.synchronize. `--paper-batch` (256) and `--paper-only` as learner-bench's.
"""

import argparse
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def orthogonal_init(m):
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        m.bias.data.fill_(0.0)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight.data, nn.init.calculate_gain("relu"))
        m.bias.data.fill_(0.0)


def shift_crop(x, pad):
    b, c, h, w = x.shape
    shifts = torch.randint(0, 2 * pad + 1, (b, 2), device=x.device)
    rows = (torch.arange(h, device=x.device)[None] + shifts[:, 1:2] - pad).clamp(0, h - 1)
    cols = (torch.arange(w, device=x.device)[None] + shifts[:, 0:1] - pad).clamp(0, w - 1)
    x = x.gather(2, rows[:, None, :, None].expand(b, c, h, w))
    return x.gather(3, cols[:, None, None, :].expand(b, c, h, w))


def shift_grid_sample(x, pad):  # DrQ-v2's RandomShiftsAug, verbatim
    n, c, h, w = x.size()
    x = F.pad(x, (pad, pad, pad, pad), "replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=x.device)[:h]
    arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
    base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2)
    base_grid = base_grid.unsqueeze(0).repeat(n, 1, 1, 1)
    shift = torch.randint(0, 2 * pad + 1, size=(n, 1, 1, 2), device=x.device, dtype=x.dtype)
    shift *= 2.0 / (h + 2 * pad)
    return F.grid_sample(x, base_grid + shift, padding_mode="zeros", align_corners=False)


class Encoder(nn.Module):
    """DrQ-v2's conv encoder: `conv_layers` 3×3 convolutions of `filters` channels (stride 2
    then 1), ReLU after each, on `pixels / 255 − 0.5` (shared/src/nets/modules.rs)."""

    def __init__(self, channels, size, conv_layers=4, filters=32):
        super().__init__()
        mods, c = [], channels
        for index in range(conv_layers):
            mods += [nn.Conv2d(c, filters, 3, stride=2 if index == 0 else 1), nn.ReLU()]
            c = filters
        self.convs = nn.Sequential(*mods)
        side = (size - 3) // 2 + 1 - 2 * (conv_layers - 1)
        self.out_dim = filters * side * side

    def forward(self, obs):
        return self.convs(obs.float() / 255.0 - 0.5).flatten(1)


class Fusion(nn.Module):
    """MERL's fusion: per modality Linear → LayerNorm → tanh, concatenated to `latent`."""

    def __init__(self, inputs, latent, layer_norm=True, tanh=True):
        super().__init__()
        share = latent // len(inputs)
        widths = [share + latent - share * len(inputs)] + [share] * (len(inputs) - 1)
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Linear(i, o), nn.LayerNorm(o) if layer_norm else nn.Identity(),
                          nn.Tanh() if tanh else nn.Identity())
            for i, o in zip(inputs, widths)
        )

    def forward(self, features):
        return torch.cat([b(f) for b, f in zip(self.branches, features)], 1)


ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


def mlp(inp, hidden, layers, out, layer_norm=True, activation="relu"):
    """`layers − 1` × (Linear → LayerNorm → activation), then a Linear (modules.rs `Mlp`)."""
    mods, width = [], inp
    for _ in range(layers - 1):
        mods += [nn.Linear(width, hidden), nn.LayerNorm(hidden) if layer_norm else nn.Identity(), ACTIVATIONS[activation]()]
        width = hidden
    mods.append(nn.Linear(width, out))
    return nn.Sequential(*mods)


class Merl:
    def __init__(self, channels, size, proprio, action, latent, hidden, layers, lr, pad, device):
        self.encoder = Encoder(channels, size).to(device)
        dims = [self.encoder.out_dim, proprio]
        self.actor_fusion = Fusion(dims, latent).to(device)
        self.critic_fusion = Fusion(dims, latent).to(device)
        self.actor = mlp(latent, hidden, layers, action).to(device)
        self.q1 = mlp(latent + action, hidden, layers, 1).to(device)
        self.q2 = mlp(latent + action, hidden, layers, 1).to(device)
        self.q1_target = mlp(latent + action, hidden, layers, 1).to(device)
        self.q2_target = mlp(latent + action, hidden, layers, 1).to(device)
        for m in [self.encoder, self.actor_fusion, self.critic_fusion, self.actor, self.q1, self.q2]:
            m.apply(orthogonal_init)
        self.q1_target.load_state_dict(self.q1.state_dict())
        self.q2_target.load_state_dict(self.q2.state_dict())
        critic_params = [*self.encoder.parameters(), *self.critic_fusion.parameters(), *self.q1.parameters(), *self.q2.parameters()]
        self.critic_opt = torch.optim.Adam(critic_params, lr=lr)
        self.actor_opt = torch.optim.Adam([*self.actor_fusion.parameters(), *self.actor.parameters()], lr=lr)
        self.pad, self.std, self.clip, self.tau = pad, 0.2, 0.3, 0.01

    def noisy(self, mu):
        noise = (torch.randn_like(mu) * self.std).clamp(-self.clip, self.clip)
        return (mu + noise).clamp(-1.0, 1.0)

    def update(self, obs, proprio, action, reward, discount, next_obs, next_proprio):
        obs = shift_crop(obs, self.pad)
        next_obs = shift_crop(next_obs, self.pad)
        features = [self.encoder(obs), proprio]
        with torch.no_grad():
            next_features = [self.encoder(next_obs), next_proprio]
            next_action = self.noisy(torch.tanh(self.actor(self.actor_fusion(next_features))))
            latent = self.critic_fusion(next_features)
            inp = torch.cat([latent, next_action], 1)
            target = reward + discount * torch.min(self.q1_target(inp), self.q2_target(inp)).squeeze(1)
        inp = torch.cat([self.critic_fusion(features), action], 1)
        q1, q2 = self.q1(inp).squeeze(1), self.q2(inp).squeeze(1)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        with torch.no_grad():
            for net, tgt in [(self.q1, self.q1_target), (self.q2, self.q2_target)]:
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.data.lerp_(p.data, self.tau)
        features = [f.detach() for f in features]
        a = self.noisy(torch.tanh(self.actor(self.actor_fusion(features))))
        with torch.no_grad():
            latent = self.critic_fusion(features)
        inp = torch.cat([latent, a], 1)
        actor_loss = -torch.min(self.q1(inp), self.q2(inp)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        return critic_loss.item(), actor_loss.item()


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_update(agent, batch, warmup, repeats, device):
    for _ in range(warmup):
        agent.update(*batch)
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        agent.update(*batch)
        sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def random_batch(b, channels, size, proprio, action, device):
    obs = torch.randint(0, 256, (b, channels, size, size), dtype=torch.uint8, device=device)
    next_obs = torch.randint(0, 256, (b, channels, size, size), dtype=torch.uint8, device=device)
    return (
        obs, torch.randn(b, proprio, device=device), torch.rand(b, action, device=device) * 2 - 1,
        torch.rand(b, device=device), torch.full((b,), 0.99 ** 3, device=device),
        next_obs, torch.randn(b, proprio, device=device),
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--paper-repeats", type=int, default=5)
    parser.add_argument("--cpu-repeats", type=int, default=30)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--paper-batch", type=int, default=256)
    parser.add_argument("--paper-only", action="store_true", help="skip the CPU preset")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    print(f"torch={torch.__version__} device={args.device} threads={args.threads}")
    agent = Merl(9, 84, 42, 9, 128, 1024, 6, 1e-4, 4, device)
    batch = random_batch(args.paper_batch, 9, 84, 42, 9, device)
    paper = time_update(agent, batch, 1, args.paper_repeats, device)
    print(f"paper_update_ms={paper:.1f} paper_batch={args.paper_batch}")
    images = batch[0]

    def timed(fn, repeats):
        fn()
        sync(device)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            sync(device)
            times.append((time.perf_counter() - start) * 1e3)
        return statistics.median(times)

    aug = timed(lambda: (shift_crop(images, 4), shift_crop(images, 4)), 20)
    floats = images.float()
    grid = timed(lambda: (shift_grid_sample(floats, 4), shift_grid_sample(floats, 4)), 5)
    print(f"paper_aug_ms={aug:.2f}")
    print(f"paper_grid_sample_aug_ms={grid:.2f}")
    del agent
    if args.paper_only:
        return
    # CPU preset: 24x24 RGB, proprio 2, action 2, d 64, hidden 256, 3 layers, B 128, lr 3e-4, pad 1.
    agent = Merl(3, 24, 2, 2, 64, 256, 3, 3e-4, 1, device)
    batch = random_batch(128, 3, 24, 2, 2, device)
    cpu = time_update(agent, batch, 5, args.cpu_repeats, device)
    print(f"cpu_update_ms={cpu:.2f}")


if __name__ == "__main__":
    main()
