#!/usr/bin/env python3
"""A BCQ-L policy written by `rci policy export`, as a plain PyTorch `nn.Module`.

    pip install torch safetensors
    rci policy export --checkpoint out/my-run --out policy.safetensors

    from rci_policy import BcqlPolicy
    policy = BcqlPolicy.load("policy.safetensors")
    obs = torch.as_tensor(observations, dtype=torch.float32)   # [n, obs_dim]
    actions = policy(obs)          # z = 0: deterministic, one candidate per state
    actions = policy.act(obs)      # as the training evaluated it (`latent_rule`: best of 10 by
                                   # the critics in rci's presets, OSRL's sampled act otherwise)

The file holds the VAE decoder and the perturbation actor in `nn.Linear` layout, and the reward
and cost critics stacked (the table in services/rci-bcql/src/export.rs); the sizes come from
the tensors' shapes, the scalars from the header's metadata (`obs_dim`, `act_dim`,
`latent_dim`, `max_action`, `phi`, `latent_clip`, `lambda`, `reward_nets`, `cost_nets`,
`latent_rule`, `run_id`, `updates`, `env`). Loading is strict: every tensor of the file is a
parameter of the module and the reverse.
"""

import json

import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch import nn

FORMAT = "rci-bcql-policy/1"


class Decoder(nn.Module):
    """OSRL's VAE decoder: `max_action * tanh(d3(relu(d2(relu(d1([s, z]))))))`."""

    def __init__(self, obs_dim, latent_dim, hidden, act_dim, max_action):
        super().__init__()
        self.d1 = nn.Linear(obs_dim + latent_dim, hidden)
        self.d2 = nn.Linear(hidden, hidden)
        self.d3 = nn.Linear(hidden, act_dim)
        self.max_action = max_action

    def forward(self, obs, z):
        h = torch.relu(self.d1(torch.cat([obs, z], 1)))
        h = torch.relu(self.d2(h))
        return self.max_action * torch.tanh(self.d3(h))


class PerturbationActor(nn.Module):
    """OSRL's `MLPGaussianPerturbationActor`: `clip(a + phi * max_action * pi([s, a]))`, tanh
    after every layer of `pi`."""

    def __init__(self, sizes, phi, max_action):
        super().__init__()
        layers = []
        for i, o in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(i, o), nn.Tanh()]
        self.pi = nn.Sequential(*layers)
        self.phi = phi
        self.max_action = max_action

    def forward(self, obs, a):
        p = self.phi * self.max_action * self.pi(torch.cat([obs, a], 1))
        return (a + p).clamp(-self.max_action, self.max_action)


class QEnsemble(nn.Module):
    """E Q-nets with stacked weights `w[l]: [E, in, out]`, `b[l]: [E, 1, out]`, relu between
    layers; `forward(x: [n, S + A]) -> [E, n]`."""

    def __init__(self, w_shapes, b_shapes):
        super().__init__()
        self.w = nn.ParameterList([nn.Parameter(torch.empty(s)) for s in w_shapes])
        self.b = nn.ParameterList([nn.Parameter(torch.empty(s)) for s in b_shapes])

    def forward(self, x):
        e, (n, inp) = self.w[0].shape[0], x.shape
        h = x.unsqueeze(0).expand(e, n, inp)
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            h = torch.baddbmm(b, h, w)
            if i < len(self.w) - 1:
                h = torch.relu(h)
        return h.squeeze(-1)


class BcqlPolicy(nn.Module):
    def __init__(self, meta, shapes):
        super().__init__()
        self.meta = meta
        self.obs_dim = int(meta["obs_dim"])
        self.act_dim = int(meta["act_dim"])
        self.latent_dim = int(meta["latent_dim"])
        self.max_action = float(meta["max_action"])
        self.latent_clip = float(meta["latent_clip"])
        hidden = shapes["decoder.d1.weight"][0]
        self.decoder = Decoder(self.obs_dim, self.latent_dim, hidden, self.act_dim, self.max_action)
        n_layers = sum(1 for k in shapes if k.startswith("actor.pi.") and k.endswith(".weight"))
        sizes = [shapes["actor.pi.0.weight"][1]] + [shapes[f"actor.pi.{2 * i}.weight"][0] for i in range(n_layers)]
        self.actor = PerturbationActor(sizes, float(meta["phi"]), self.max_action)
        layers = sum(1 for k in shapes if k.startswith("critics.w."))
        self.critics = QEnsemble(
            [shapes[f"critics.w.{i}"] for i in range(layers)], [shapes[f"critics.b.{i}"] for i in range(layers)]
        )
        self.reward_nets = int(meta["reward_nets"])
        self.lam = float(meta["lambda"])
        rule = meta["latent_rule"]
        self.candidates = int(rule.split(":")[1]) if rule.startswith("best:") else 1
        self.sampled = rule != "zero"

    @classmethod
    def load(cls, path, device="cpu"):
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        tensors = load_file(path)
        policy = cls(meta, {k: list(t.shape) for k, t in tensors.items()})
        policy.load_state_dict(tensors, strict=True)
        return policy.to(device).eval()

    @property
    def env(self):
        """The environment config the policy was trained on (a dict), or None."""
        return json.loads(self.meta["env"]) if "env" in self.meta else None

    def sample_latent(self, n, generator=None):
        """OSRL's decoder latent: N(0, 1), clipped to +-latent_clip."""
        z = torch.randn(n, self.latent_dim, generator=generator)
        return z.clamp(-self.latent_clip, self.latent_clip)

    @torch.no_grad()
    def forward(self, obs, z=None):
        """One candidate per state: `z` ([n, latent_dim]) or 0."""
        if z is None:
            z = torch.zeros(obs.shape[0], self.latent_dim, dtype=obs.dtype, device=obs.device)
        return self.actor(obs, self.decoder(obs, z))

    @torch.no_grad()
    def act(self, obs, z=None, generator=None):
        """The policy as its training evaluated it (`latent_rule`): with `best:K`, K sampled
        candidates per state (`z`: [n * K, latent_dim], state-major, or drawn here) and the one
        maximizing min(Q_r) - lambda * min(Q_c); with `sampled`, one drawn latent per state."""
        n, k = obs.shape[0], self.candidates
        if z is None:
            z = self.sample_latent(n * k, generator) if self.sampled else None
        if k == 1:
            return self(obs, z)
        o = obs.repeat_interleave(k, 0)
        a = self(o, z)
        q = self.critics(torch.cat([o, a], 1))
        r = self.reward_nets
        score = q[:r].amin(0) - self.lam * q[r:].amin(0)
        best = score.reshape(n, k).argmax(1) + torch.arange(n) * k
        return a[best]
