"""CoRAL's model-free update of mmrl-learner (learner/src/agents/coral.rs, networks in
shared/src/nets/rssm.rs) written in PyTorch, for benchmarks/coral/run.sh: the same
networks layer by layer (the 4 x 4x4 stride-2 conv encoder, the ELU proprio MLP, the RSSM
with a GRUCell and prior/posterior MLPs with softplus + min std, the InfoNCE projections
with LayerNorm and a learnable temperature, the proprio MLP and up-conv image decoders,
the reward head, the SAC actor (ELU) and twin tanh critics with a Polyak target), the same
losses (KL balancing with free nats, symmetric InfoNCE over all B*L pairs, unit-variance
Gaussian NLL, SAC with a learned temperature), the same random crop (one window per
sub-sequence), gradient-norm clipping per optimiser, Adam, and the same update order.

The configs come from `coral-bench --dump-configs` (the tch side's resolved presets), so
both sides build from one source; the parameter count of every top-level module is
printed in the same `group:count` form, and run.sh refuses to compare when they differ.

Prints key=value lines like coral-bench: <case>_params, <case>_update_ms, _cpu_ms,
_repr_ms, _sac_ms. With `--lockstep <coral-bench command>` it alternates single updates
with coral-bench's (tch) instead, pair by pair, and prints <case>_lockstep_* medians and
the median per-pair ratio PyTorch/tch with its quartiles.

`--device cpu|cuda|cuda:N` (default cpu) puts the networks and the fixed batch there, as
`coral-bench --device` does; on CUDA every timer is read after torch.cuda.synchronize.
"""

import argparse
import json
import math
import subprocess
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def dense(inp, layers, hidden, out, act):
    """rssm.rs DenseNet: `layers` x (Linear -> act), then an optional Linear output."""
    mods, width = [], inp
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), act()]
        width = hidden
    if out is not None:
        mods.append(nn.Linear(width, out))
    return nn.Sequential(*mods)


ACT = {"elu": nn.ELU, "tanh": nn.Tanh, "relu": nn.ReLU}


def head(cfg, inp, out):
    assert not cfg["layer_norm"], "layer_norm heads are not mirrored here"
    return dense(inp, cfg["layers"], cfg["hidden_dim"], out, ACT[cfg["activation"]])


class ConvEncoder(nn.Module):
    def __init__(self, channels, depth):
        super().__init__()
        mods, inp = [], channels
        for m in [1, 2, 4, 8]:
            mods += [nn.Conv2d(inp, depth * m, 4, stride=2), nn.ELU()]
            inp = depth * m
        self.convs = nn.Sequential(*mods)

    def forward(self, images):
        return self.convs(images.float() / 255.0 - 0.5).flatten(1)


class ConvDecoder(nn.Module):
    def __init__(self, latent, channels, depth):
        super().__init__()
        self.depth = depth
        self.fc = nn.Linear(latent, 32 * depth)
        widths = [(32 * depth, 4 * depth, 5), (4 * depth, 2 * depth, 5), (2 * depth, depth, 6), (depth, channels, 6)]
        self.deconvs = nn.ModuleList(nn.ConvTranspose2d(i, o, k, stride=2) for i, o, k in widths)

    def forward(self, latent):
        x = self.fc(latent).view(latent.shape[0], 32 * self.depth, 1, 1)
        for index, deconv in enumerate(self.deconvs):
            x = deconv(x)
            if index < len(self.deconvs) - 1:
                x = F.elu(x)
        return x


class Rssm(nn.Module):
    def __init__(self, cfg, embed, action):
        super().__init__()
        d, s, w, layers = cfg["deter_dim"], cfg["stoch_dim"], cfg["hidden_dim"], cfg["hidden_layers"]
        self.input = dense(s + action, layers, w, None, nn.ELU)
        self.gru = nn.GRUCell(w, d)
        self.prior = dense(d, layers, w, 2 * s, nn.ELU)
        self.posterior = dense(d + embed, layers, w, 2 * s, nn.ELU)
        self.deter, self.stoch, self.min_std = d, s, cfg["min_std"]

    def gaussian(self, out):
        mean, std = out.chunk(2, -1)
        return mean, F.softplus(std) + self.min_std

    def observe(self, embed, action, first, post_noise, prior_noise):
        b, l = embed.shape[:2]
        deter = embed.new_zeros(b, self.deter)
        stoch = embed.new_zeros(b, self.stoch)
        outs = [[] for _ in range(7)]
        for t in range(l):
            keep = (1.0 - first[:, t]).unsqueeze(-1)
            deter, stoch = deter * keep, stoch * keep
            x = self.input(torch.cat([stoch, action[:, t] * keep], -1))
            deter = self.gru(x, deter)
            pm, ps = self.gaussian(self.posterior(torch.cat([deter, embed[:, t]], -1)))
            stoch = pm + ps * post_noise[:, t]
            qm, qs = self.gaussian(self.prior(deter))
            prior_sample = qm + qs * prior_noise[:, t]
            for out, part in zip(outs, [deter, pm, ps, qm, qs, stoch, prior_sample]):
                out.append(part)
        return [torch.stack(o, 1) for o in outs]


class Contrastive(nn.Module):
    def __init__(self, cfg, embed, latent):
        super().__init__()
        d = cfg["projection_dim"]
        self.obs_projection = nn.Linear(embed, d)
        self.obs_norm = nn.LayerNorm(d)
        self.state_projection = dense(latent, cfg["state_layers"], cfg["state_hidden_dim"], d, nn.ELU)
        self.state_norm = nn.LayerNorm(d)
        self.log_temperature = nn.Parameter(torch.full((1,), math.log(cfg["initial_temperature"])))

    def forward(self, embed, latent):
        obs = self.obs_norm(self.obs_projection(embed))
        state = self.state_norm(self.state_projection(latent))
        logits = obs @ state.t() / self.log_temperature.exp()
        labels = torch.arange(logits.shape[0], device=logits.device)
        return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))


def kl(mean, std, other_mean, other_std):
    """KL(N(mean, std) || N(other_mean, other_std)) summed over the last dimension."""
    ratio = (std / other_std).square()
    return 0.5 * (ratio + ((mean - other_mean) / other_std).square() - 1.0 - ratio.log()).sum(-1)


def gaussian_nll(mean, target):
    return 0.5 * (mean - target).square().sum() / mean.shape[0]


class Critic(nn.Module):
    def __init__(self, cfg, inp):
        super().__init__()
        self.q1 = head(cfg, inp, 1)
        self.q2 = head(cfg, inp, 1)

    def forward(self, features, action):
        x = torch.cat([features, action], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def sync(device):
    """Waits for the device's queued work (nothing to wait for on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Coral:
    def __init__(self, case, device=torch.device("cpu")):
        self.device = device
        cfg = case["config"]
        net = cfg["network"]
        assert cfg.get("behavior", "sac") == "sac", "only the SAC (model-free) update is mirrored"
        assert not net["concat_proprio"], "Concat is not mirrored here"
        assert net["modalities"] == ["image", "proprio"], net["modalities"]
        self.cfg, self.kl_cfg = cfg, case["kl"]
        channels, _, self.render = case["image"]
        self.size = net["encoder"]["image_size"]
        proprio, self.action_dim = case["proprio"], case["action"]
        enc, rssm = net["encoder"], net["rssm"]
        latent = rssm["deter_dim"] + rssm["stoch_dim"]
        # policy: encoders, RSSM, actor
        self.image_encoder = ConvEncoder(channels, enc["conv_depth"])
        self.proprio_encoder = dense(proprio, enc["vector_layers"], enc["vector_hidden_dim"], None, nn.ELU)
        image_embed = 32 * enc["conv_depth"]
        proprio_embed = enc["vector_hidden_dim"]
        self.rssm = Rssm(rssm, image_embed + proprio_embed, self.action_dim)
        self.actor = head(net["actor"], latent, 2 * self.action_dim)
        self.log_std_bounds = net["log_std_bounds"]
        # model: per-modality heads, reward
        self.heads = {}
        for modality, embed in [("image", image_embed), ("proprio", proprio_embed)]:
            loss = cfg["image_loss"] if modality == "image" else cfg["proprio_loss"]
            if loss == "contrastive":
                self.heads[modality] = (f"{modality}_nce", Contrastive(cfg["contrastive"], embed, latent))
            elif modality == "image":
                self.heads[modality] = ("image_decoder", ConvDecoder(latent, channels, enc["conv_depth"]))
            else:
                h = cfg["heads"]
                decoder = dense(latent, h["proprio_decoder_layers"], h["proprio_decoder_hidden_dim"], proprio, nn.ELU)
                self.heads[modality] = ("proprio_decoder", decoder)
        h = cfg["heads"]
        self.reward = dense(latent, h["reward_layers"], h["reward_hidden_dim"], 1, nn.ELU)
        sac = cfg["sac"]
        self.critic = Critic(sac["critic"], latent + self.action_dim)
        self.target = Critic(sac["critic"], latent + self.action_dim)
        for module in [self.image_encoder, self.proprio_encoder, self.rssm, self.actor, self.reward,
                       self.critic, self.target, *[mod for _, mod in self.heads.values()]]:
            module.to(device)
        self.target.load_state_dict(self.critic.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.log_alpha = torch.tensor([math.log(sac["initial_temperature"])], device=device, requires_grad=True)
        m = cfg["model_optim"]
        self.model_params = [
            *self.image_encoder.parameters(), *self.proprio_encoder.parameters(), *self.rssm.parameters(),
            *[p for _, mod in self.heads.values() for p in mod.parameters()], *self.reward.parameters(),
        ]
        self.model_opt = torch.optim.Adam(self.model_params, lr=m["lr"], betas=(m["beta1"], m["beta2"]), eps=m["eps"])
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=sac["critic_lr"])
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=sac["actor_lr"])
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=sac["alpha_lr"])

    def param_groups(self):
        """Parameter count per top-level module, named as coral-bench names them."""
        count = lambda m: sum(p.numel() for p in m.parameters())
        groups = {
            "policy.image_encoder": count(self.image_encoder),
            "policy.proprio_encoder": count(self.proprio_encoder),
            "policy.rssm": count(self.rssm),
            "policy.actor": count(self.actor),
            "model.reward": count(self.reward),
            "critic.q1": count(self.critic.q1),
            "critic.q2": count(self.critic.q2),
            "target": count(self.target),
            "log_alpha": self.log_alpha.numel(),
        }
        for name, module in self.heads.values():
            groups[f"model.{name}"] = count(module)
        return groups

    def crop(self, frames, augment):
        b, _, _, h, w = frames.shape
        size = self.size
        if h == size and w == size:
            return frames
        if augment and self.cfg["image_loss"] == "contrastive":
            tops = torch.randint(h - size + 1, (b,)).tolist()
            lefts = torch.randint(w - size + 1, (b,)).tolist()
        else:
            tops, lefts = [(h - size) // 2] * b, [(w - size) // 2] * b
        return torch.stack([frames[i, :, :, t:t + size, l:l + size] for i, (t, l) in enumerate(zip(tops, lefts))])

    def update_model(self, batch):
        frames, proprio, action, reward, first = batch["frames"], batch["proprio"], batch["action"], batch["reward"], batch["first"]
        b, l = action.shape[:2]
        s = self.rssm.stoch
        embeds = {
            "image": self.image_encoder(self.crop(frames, True).flatten(0, 1)),
            "proprio": self.proprio_encoder(proprio.flatten(0, 1)),
        }
        embed = torch.cat([embeds["image"], embeds["proprio"]], -1).view(b, l, -1)
        post_noise, prior_noise = torch.randn(b, l, s, device=self.device), torch.randn(b, l, s, device=self.device)
        deter, post_m, post_s, prior_m, prior_s, post_sample, prior_sample = self.rssm.observe(
            embed, action, first, post_noise, prior_noise)
        posterior_latent = torch.cat([deter, post_sample], -1).flatten(0, 1)
        if self.cfg["objective"] == "variational":
            objective_latent = posterior_latent
        else:
            objective_latent = torch.cat([deter, prior_sample], -1).flatten(0, 1)
        metrics, total = {}, torch.zeros((), device=self.device)
        for modality in ["image", "proprio"]:
            name, module = self.heads[modality]
            if name.endswith("_nce"):
                loss = module(embeds[modality], objective_latent)
            elif name == "image_decoder":
                target = self.crop(frames, False).flatten(0, 1).float() / 255.0 - 0.5
                loss = gaussian_nll(module(objective_latent), target)
            else:
                loss = gaussian_nll(module(objective_latent), proprio.flatten(0, 1))
            metrics[name] = loss.item()
            total = total + loss
        reward_loss = gaussian_nll(self.reward(posterior_latent), reward.flatten(0, 1).unsqueeze(-1))
        k = self.kl_cfg
        # KL(sg(q) || p) and KL(q || sg(p)), q the posterior, p the prior
        lhs = kl(post_m.detach(), post_s.detach(), prior_m, prior_s)
        rhs = kl(post_m, post_s, prior_m.detach(), prior_s.detach())
        kl_loss = (lhs.clamp_min(k["free_nats"]).mean() * k["balance"]
                   + rhs.clamp_min(k["free_nats"]).mean() * (1.0 - k["balance"])) * k["scale"]
        total = total + reward_loss + kl_loss
        metrics.update(reward_nll=reward_loss.item(), kl=lhs.detach().mean().item(), kl_loss=kl_loss.item(),
                       loss=total.item(), posterior_std=post_s.mean().item())
        features = torch.cat([deter, post_m], -1).detach()
        self.model_opt.zero_grad()
        total.backward()
        metrics["grad_norm"] = nn.utils.clip_grad_norm_(self.model_params, self.cfg["model_optim"]["grad_clip"]).item()
        self.model_opt.step()
        for name, module in self.heads.values():
            if name.endswith("_nce"):
                metrics[f"{name}_temperature"] = module.log_temperature.exp().item()
        return metrics, features

    def sample(self, features):
        out = self.actor(features)
        mean, raw = out[..., :self.action_dim], out[..., self.action_dim:]
        lo, hi = self.log_std_bounds
        log_std = (raw.tanh() + 1.0) * (0.5 * (hi - lo)) + lo
        eps = torch.randn_like(mean)
        action = (mean + log_std.exp() * eps).tanh()
        gaussian = (eps.square() * -0.5 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        squash = (1.0 - action.square() + 1e-6).log().sum(-1)
        return action, gaussian - squash

    def update_sac(self, batch, features):
        sac = self.cfg["sac"]
        now = lambda t: t[:, :-1].flatten(0, 1)
        nxt = lambda t: t[:, 1:].flatten(0, 1)
        feat, next_feat = now(features), nxt(features)
        action, reward, discount = nxt(batch["action"]), nxt(batch["reward"]), nxt(batch["discount"])
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_log_prob = self.sample(next_feat)
            tq1, tq2 = self.target(next_feat, next_action)
            target = reward + discount * sac["gamma"] * (torch.min(tq1, tq2) - alpha * next_log_prob)
        q1, q2 = self.critic(feat, action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        critic_grad = nn.utils.clip_grad_norm_(self.critic.parameters(), sac["critic_grad_clip"])
        self.critic_opt.step()
        a, log_prob = self.sample(feat)
        pq1, pq2 = self.critic(feat, a)
        actor_loss = (alpha * log_prob - torch.min(pq1, pq2)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        actor_grad = nn.utils.clip_grad_norm_(self.actor.parameters(), sac["actor_grad_clip"])
        self.actor_opt.step()
        target_entropy = sac["target_entropy_per_dim"] * self.action_dim
        alpha_loss = -(self.log_alpha * (log_prob.detach() + target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target.parameters()):
                tp.lerp_(p, sac["tau"])
        return {
            "critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "q1_mean": q1.mean().item(),
            "target_q_mean": target.mean().item(), "critic_grad_norm": critic_grad.item(),
            "actor_grad_norm": actor_grad.item(), "entropy": -log_prob.mean().item(),
            "alpha": self.log_alpha.exp().item(), "reward_mean": reward.mean().item(),
        }

    def update(self, batch):
        metrics, features = self.update_model(batch)
        metrics.update(self.update_sac(batch, features))
        return metrics


def median(values):
    """The upper median, as coral-bench takes it."""
    return sorted(values)[len(values) // 2]


def random_sequences(case, b, l, device=torch.device("cpu")):
    """learner/src/data/sequences.rs random_sequences: first flags at step 0 of every other row;
    made on the CPU and uploaded once, like coral-bench's batch."""
    first = torch.zeros(b, l)
    first[::2, 0] = 1.0
    c, h, w = case["image"]
    batch = {
        "frames": torch.randint(0, 256, (b, l, c, h, w), dtype=torch.uint8),
        "proprio": torch.randn(b, l, case["proprio"]),
        "action": (torch.rand(b, l, case["action"]) * 2 - 1) * (1.0 - first).unsqueeze(-1),
        "reward": torch.rand(b, l),
        "discount": torch.ones(b, l),
        "first": first,
    }
    return {k: v.to(device) for k, v in batch.items()}


def timed_update(agent, batch, name):
    """One full update: (wall ms, process CPU ms); fails on a non-finite metric."""
    start, cpu_start = time.perf_counter(), time.process_time()
    metrics = agent.update(batch)
    sync(agent.device)
    wall, cpu = (time.perf_counter() - start) * 1e3, (time.process_time() - cpu_start) * 1e3
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise SystemExit(f"{name}: metrics {bad} are not finite")
    return wall, cpu


def lockstep(name, case, agent, batch, command):
    """Alternates single updates with `coral-bench --lockstep name` (one `go` line per
    update), tch first on even pairs and PyTorch first on odd ones, so both sides of a
    pair meet the same load; prints the medians and the median of the per-pair ratios."""
    tch = subprocess.Popen([*command, "--lockstep", name], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if tch.stdout.readline().strip() != "ready":
            raise SystemExit(f"{name}: coral-bench --lockstep did not start")

        def tch_update():
            tch.stdin.write("go\n")
            tch.stdin.flush()
            line = tch.stdout.readline()
            if not line.startswith("ms="):
                raise SystemExit(f"{name}: coral-bench --lockstep answered {line!r}")
            fields = dict(kv.split("=") for kv in line.split())
            return float(fields["ms"]), float(fields["cpu"])

        pairs = []
        for i in range(case["repeats"]):
            if i % 2 == 0:
                t = tch_update()
                p = timed_update(agent, batch, name)
            else:
                p = timed_update(agent, batch, name)
                t = tch_update()
            pairs.append((t, p))
    finally:
        tch.stdin.close()
        tch.wait()
    ms = lambda side, k: median([pair[side][k] for pair in pairs])
    ratios = sorted(p[0] / t[0] for t, p in pairs)
    ratio = median(ratios)
    q1, q3 = ratios[len(ratios) // 4], ratios[(3 * len(ratios)) // 4]
    cpu_ratio = median([p[1] / t[1] for t, p in pairs])
    print(f"{name}_lockstep_tch_ms={ms(0, 0):.2f} {name}_lockstep_pt_ms={ms(1, 0):.2f} "
          f"{name}_lockstep_ratio={ratio:.3f} {name}_lockstep_ratio_q1={q1:.3f} {name}_lockstep_ratio_q3={q3:.3f} "
          f"{name}_lockstep_tch_cpu_ms={ms(0, 1):.2f} "
          f"{name}_lockstep_pt_cpu_ms={ms(1, 1):.2f} {name}_lockstep_cpu_ratio={cpu_ratio:.3f} "
          f"{name}_lockstep_pairs={len(pairs)}", flush=True)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--configs", required=True, help="JSON written by coral-bench --dump-configs")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (as coral-bench --device)")
    parser.add_argument("--lockstep", nargs=argparse.REMAINDER,
                        help="the coral-bench command (same sizes, variants, threads) to alternate with")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch={torch.__version__} threads={args.threads} torch_threads={torch.get_num_threads()} device={device}")
    with open(args.configs) as f:
        cases = json.load(f)
    for name, case in cases.items():
        torch.manual_seed(0)
        agent = Coral(case, device)
        groups = agent.param_groups()
        listed = ",".join(f"{k}:{v}" for k, v in sorted(groups.items()))
        print(f"{name}_params={listed}")
        print(f"{name}_params_total={sum(groups.values())}")
        b, l = case["config"]["batch_size"], case["config"]["sequence_len"]
        batch = random_sequences(case, b, l, device)
        for _ in range(case["warmup"]):
            agent.update(batch)
        sync(device)
        if args.lockstep:
            lockstep(name, case, agent, batch, args.lockstep)
            continue
        times, cpu_times = [], []
        for _ in range(case["repeats"]):
            wall, cpu = timed_update(agent, batch, name)
            times.append(wall)
            cpu_times.append(cpu)
        repr_ms, sac_ms = [], []
        for _ in range(-(-case["repeats"] // 2)):
            start = time.perf_counter()
            _, features = agent.update_model(batch)
            sync(device)
            middle = time.perf_counter()
            agent.update_sac(batch, features)
            sync(device)
            repr_ms.append((middle - start) * 1e3)
            sac_ms.append((time.perf_counter() - middle) * 1e3)
        print(f"{name}_update_ms={median(times):.2f} {name}_cpu_ms={median(cpu_times):.2f} {name}_repr_ms={median(repr_ms):.2f} "
              f"{name}_sac_ms={median(sac_ms):.2f} {name}_batch={b}x{l}", flush=True)


if __name__ == "__main__":
    main()
