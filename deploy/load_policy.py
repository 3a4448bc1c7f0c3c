#!/usr/bin/env python3
"""deploy/load_policy.py RUN_DIR [--checkpoint latest|previous|DIR] [--check RECORD.json]

Loads the policy of an mmrl MERL-family run (MERL, DrQ-v2, DDPG-state) from its
checkpoint's `agent.safetensors` into the PyTorch networks of
benchmarks/learner/merl_torch.py (`Encoder`, `Fusion`, `mlp`), so that a saved policy can
be run, inspected or fine-tuned in PyTorch:

    import sys; sys.path.insert(0, "deploy")
    from load_policy import load_policy
    policy = load_policy("runs/<id>")              # a torch.nn.Module, eval mode
    action = policy(stack_u8, proprio, state)      # [B, |A|] in [-1, 1]

It needs a Python with full PyTorch and `safetensors` (the project venv has only
libtorch): `deploy/bench.sh interop` makes one (benchmarks/.venv-interop) and checks this
loader against the Rust policy.

What the checkpoint holds (`agent.safetensors`, names `<var store>/<path>`): `policy/*` is
the network the actors run, `critic/*` and `target/*` the critics, `*_opt/m.*` and
`*_opt/v.*` Adam's moments. The policy's names map onto the PyTorch modules as:

    policy/image_encoder.conv{i}.{weight,bias}   → encoder.convs.{2i}.*
    policy/proprio_encoder.fc{i}.* (kind "mlp")  → proprio_encoder.{2i}.*
    policy/state_encoder.fc{i}.*   (kind "mlp")  → state_encoder.{2i}.*
    policy/actor_fusion.m{j}.linear.*            → fusion.branches.{j}.0.*   ("fusion." when shared)
    policy/actor_fusion.m{j}.norm.*              → fusion.branches.{j}.1.*
    policy/actor.fc{i}.*                         → actor.{3i}.*
    policy/actor.norm{i}.*                       → actor.{3i+1}.*
    policy/actor.out.*                           → actor.{3(L−1)}.*    (L = mlp.layers)

The sizes come from the run's config.toml ([learner.agent], every default filled in) and
spec.toml. Modalities are encoded in the config's order; images are the frame stack as u8
`[B, S·C, H, W]`, scaled to `x / 255 − 0.5` inside. `--check RECORD.json` (written by
`mmrl eval RUN_DIR --record N`) runs the recorded observations through the loaded policy
and exits 1 unless every action matches the Rust policy's within 1e-4.
"""
from __future__ import annotations

import json
import re
import sys
import tomllib
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks" / "learner"))
from merl_torch import Encoder, Fusion, mlp  # noqa: E402

TOLERANCE = 1e-4


class MerlPolicy(nn.Module):
    """encoders → the actor's fusion (or a concatenation) → the actor MLP → tanh."""

    def __init__(self, network: dict, spec: dict):
        super().__init__()
        self.modalities = list(network["modalities"])
        channels, height, width = spec["image"]
        stack = channels * spec["frame_stack"]
        dims = []
        vector = network["vector_encoder"]
        for modality in self.modalities:
            if modality == "image":
                if height != width:
                    raise ValueError(f"a {height}×{width} image: the PyTorch encoder takes square frames")
                conv = network["image_encoder"]
                self.encoder = Encoder(stack, height, conv["conv_layers"], conv["channels"])
                dims.append(self.encoder.out_dim)
            else:
                size = spec["proprio_size" if modality == "proprio" else "state_size"]
                if vector["kind"] == "mlp":
                    hidden = vector["hidden_dim"]
                    encoder = nn.Sequential(nn.Linear(size, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
                    setattr(self, f"{modality}_encoder", encoder)
                    dims.append(hidden)
                else:
                    dims.append(size)
        fusion = network["fusion"]
        self.concat = fusion["architecture"] == "none"
        latent = sum(dims) if self.concat else fusion["latent_dim"]
        if not self.concat:
            self.fusion = Fusion(dims, latent, fusion["layer_norm"], fusion["tanh"])
        layers = network["mlp"]
        self.actor = mlp(latent, layers["hidden_dim"], layers["layers"], len(spec["action_low"]),
                         layers["layer_norm"], layers["activation"])
        self.mlp_layers = layers["layers"]
        self.fusion_name = "fusion" if fusion["architecture"] == "shared" else "actor_fusion"

    def forward(self, stack=None, proprio=None, state=None):
        inputs = {"image": stack, "proprio": proprio, "state": state}
        features = []
        for modality in self.modalities:
            x = inputs[modality]
            if x is None:
                raise ValueError(f"the policy reads {modality}, none given")
            if modality == "image":
                features.append(self.encoder(x))
            elif hasattr(self, f"{modality}_encoder"):
                features.append(getattr(self, f"{modality}_encoder")(x.float()))
            else:
                features.append(x.float())
        latent = torch.cat(features, 1) if self.concat else self.fusion(features)
        return torch.tanh(self.actor(latent))

    def torch_name(self, rust: str) -> str:
        """The PyTorch state-dict name of a `policy/…` tensor (the table in the docstring)."""
        name = rust.removeprefix("policy/")
        rules = [
            (r"^image_encoder\.conv(\d+)\.(\w+)$", lambda m: f"encoder.convs.{2 * int(m[1])}.{m[2]}"),
            (r"^(proprio|state)_encoder\.fc(\d+)\.(\w+)$", lambda m: f"{m[1]}_encoder.{2 * int(m[2])}.{m[3]}"),
            (rf"^{self.fusion_name}\.m(\d+)\.linear\.(\w+)$", lambda m: f"fusion.branches.{m[1]}.0.{m[2]}"),
            (rf"^{self.fusion_name}\.m(\d+)\.norm\.(\w+)$", lambda m: f"fusion.branches.{m[1]}.1.{m[2]}"),
            (r"^actor\.fc(\d+)\.(\w+)$", lambda m: f"actor.{3 * int(m[1])}.{m[2]}"),
            (r"^actor\.norm(\d+)\.(\w+)$", lambda m: f"actor.{3 * int(m[1]) + 1}.{m[2]}"),
            (r"^actor\.out\.(\w+)$", lambda m: f"actor.{3 * (self.mlp_layers - 1)}.{m[1]}"),
        ]
        for pattern, to in rules:
            m = re.match(pattern, name)
            if m:
                return to(m)
        raise ValueError(f"{rust}: no PyTorch module of this loader takes it")


def checkpoint_dir(run: Path, checkpoint: str) -> Path:
    return {"latest": run / "checkpoints" / "latest",
            "previous": run / "checkpoints" / "latest.previous"}.get(checkpoint, Path(checkpoint))


def load_policy(run_dir, checkpoint: str = "latest") -> MerlPolicy:
    """The run's policy at `checkpoint`, weights loaded (every tensor placed, none left
    over), in eval mode."""
    run = Path(run_dir)
    config = tomllib.loads((run / "config.toml").read_text())
    agent = config["learner"]["agent"]
    if agent.get("kind", "merl") != "merl":
        raise ValueError(f"learner.agent.kind = {agent['kind']!r}: this loader takes MERL-family policies (kind \"merl\")")
    spec = tomllib.loads((run / "spec.toml").read_text())
    policy = MerlPolicy(agent["network"], spec)
    tensors = load_file(str(checkpoint_dir(run, checkpoint) / "agent.safetensors"))
    state = {policy.torch_name(k): v for k, v in tensors.items() if k.startswith("policy/")}
    policy.load_state_dict(state, strict=True)
    return policy.eval()


def check(policy: MerlPolicy, record: Path) -> float:
    """Largest |PyTorch action − Rust action| over the recorded steps."""
    worst = 0.0
    for step in json.loads(record.read_text()):
        stack = torch.tensor(step["stack"], dtype=torch.uint8).reshape(1, *step["stack_shape"]) if step["stack"] else None
        proprio = torch.tensor([step["proprio"]], dtype=torch.float32)
        state = torch.tensor([step["state"]], dtype=torch.float32)
        with torch.no_grad():
            action = policy(stack, proprio, state)[0]
        worst = max(worst, float((action - torch.tensor(step["action"])).abs().max()))
    return worst


def main() -> int:
    args = sys.argv[1:]
    if not args or args[0].startswith("-"):
        print(__doc__, file=sys.stderr)
        return 2
    run, checkpoint, record = args[0], "latest", None
    rest = args[1:]
    while rest:
        flag, value, rest = rest[0], rest[1] if len(rest) > 1 else None, rest[2:]
        if flag == "--checkpoint" and value:
            checkpoint = value
        elif flag == "--check" and value:
            record = Path(value)
        else:
            print(f"load_policy: unknown or incomplete option {flag}", file=sys.stderr)
            return 2
    policy = load_policy(run, checkpoint)
    parameters = sum(p.numel() for p in policy.parameters())
    print(f"load_policy: {run} ({checkpoint}): {parameters} parameters loaded into {type(policy).__name__}")
    if record is None:
        return 0
    worst = check(policy, record)
    steps = len(json.loads(record.read_text()))
    print(f"load_policy: {steps} recorded steps, max |torch − rust| = {worst:.3g} (tolerance {TOLERANCE})")
    return 0 if worst <= TOLERANCE else 1


if __name__ == "__main__":
    sys.exit(main())
