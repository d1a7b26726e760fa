#!/usr/bin/env python3
"""PyTorch reference timing of one BCQ-Lagrangian update, as OSRL's `osrl/algorithms/bcql.py`
does it (written from the algorithm, not copied): per-critic target passes (the target actions
are sampled twice, once for the reward critic and once for the cost critic), Q-nets run one by
one (EnsembleDoubleQCritic: q1_nets + q2_nets, `num_q` each), four Adam optimizers, the
requires_grad toggling of the actor step, OSRL's PID Lagrangian, and the soft target updates.

Shapes default to the paper's HighwayEnv config (obs 35, act 2, VAE 750x750, actor/critics
256x256, batch 256, 10 sampled actions, num_q = num_qc = 2) so the numbers compare with
`rci-bcql`'s `bench_updates`. The data is random (the update's cost does not depend on it),
sampled uniformly with replacement from an in-memory dataset as OSRL's TransitionDataset does
(but without a DataLoader, so this measures the update alone).

    PYTHONPATH=/root/.cache/rci/torch-2.11.0 python3 benchmarks/bcql_update.py
    PYTHONPATH=... python3 benchmarks/bcql_update.py --vae-hidden 256 --updates 200   # quick
"""
import argparse
import copy
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(sizes, act, out_act=nn.Identity):
    layers = []
    for j in range(len(sizes) - 1):
        layers += [nn.Linear(sizes[j], sizes[j + 1]), act() if j < len(sizes) - 2 else out_act()]
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, s, a, hidden, phi):
        super().__init__()
        self.pi = mlp([s + a] + hidden + [a], nn.Tanh, nn.Tanh)
        self.phi = phi

    def forward(self, obs, act):
        return (self.phi * self.pi(torch.cat([obs, act], 1)) + act).clamp(-1.0, 1.0)


class DoubleQ(nn.Module):
    def __init__(self, s, a, hidden, num_q):
        super().__init__()
        self.q1_nets = nn.ModuleList([mlp([s + a] + hidden + [1], nn.ReLU) for _ in range(num_q)])
        self.q2_nets = nn.ModuleList([mlp([s + a] + hidden + [1], nn.ReLU) for _ in range(num_q)])

    def predict(self, obs, act):
        x = torch.cat([obs, act], -1)
        q1 = [q(x).squeeze(-1) for q in self.q1_nets]
        q2 = [q(x).squeeze(-1) for q in self.q2_nets]
        return torch.vstack(q1).min(0).values, torch.vstack(q2).min(0).values, q1, q2

    @staticmethod
    def loss(target, qs):
        return sum(((q - target) ** 2).mean() for q in qs)


class VAE(nn.Module):
    def __init__(self, s, a, h):
        super().__init__()
        self.latent = 2 * a
        self.e1, self.e2 = nn.Linear(s + a, h), nn.Linear(h, h)
        self.mean, self.log_std = nn.Linear(h, self.latent), nn.Linear(h, self.latent)
        self.d1, self.d2, self.d3 = nn.Linear(s + self.latent, h), nn.Linear(h, h), nn.Linear(h, a)

    def forward(self, obs, act):
        z = F.relu(self.e2(F.relu(self.e1(torch.cat([obs, act], 1)))))
        mean, std = self.mean(z), self.log_std(z).clamp(-4, 15).exp()
        return self.decode(obs, mean + std * torch.randn_like(std)), mean, std

    def decode(self, obs, z=None):
        if z is None:
            z = torch.randn((obs.shape[0], self.latent), device=obs.device).clamp(-0.5, 0.5)
        a = F.relu(self.d2(F.relu(self.d1(torch.cat([obs, z], 1)))))
        return torch.tanh(self.d3(a))


class PID:
    def __init__(self, kp, ki, kd, thres):
        self.kp, self.ki, self.kd, self.thres = kp, ki, kd, thres
        self.err_old, self.integral = 0.0, 0.0

    def control(self, qc):
        err = torch.mean(qc - self.thres)
        diff = F.relu(err - self.err_old)
        self.integral = torch.mean(F.relu(self.integral + err))
        self.err_old = err
        return torch.mean(F.relu(self.kp * F.relu(err) + self.ki * self.integral + self.kd * diff))


class BCQL:
    def __init__(self, a, s, act_dim):
        self.a = a
        self.actor = Actor(s, act_dim, [a.hidden] * 2, a.phi)
        self.critic = DoubleQ(s, act_dim, [a.hidden] * 2, a.num_q)
        self.cost_critic = DoubleQ(s, act_dim, [a.hidden] * 2, a.num_q)
        self.vae = VAE(s, act_dim, a.vae_hidden)
        self.actor_old = copy.deepcopy(self.actor)
        self.critic_old = copy.deepcopy(self.critic)
        self.cost_critic_old = copy.deepcopy(self.cost_critic)
        L = a.episode_len
        self.thres = a.cost_limit * (1 - a.gamma ** L) / (1 - a.gamma) / L
        self.pid = PID(0.1, 0.003, 0.001, self.thres)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=a.actor_lr)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=a.critic_lr)
        self.opt_cost = torch.optim.Adam(self.cost_critic.parameters(), lr=a.critic_lr)
        self.opt_vae = torch.optim.Adam(self.vae.parameters(), lr=a.vae_lr)

    def _critic_step(self, critic, critic_old, opt, obs, nxt, act, sig, mask):
        a = self.a
        _, _, q1, q2 = critic.predict(obs, act)
        with torch.no_grad():
            b = nxt.shape[0]
            nxt_r = torch.repeat_interleave(nxt, a.samples, 0)
            an = self.actor_old(nxt_r, self.vae.decode(nxt_r))
            t1, t2, _, _ = critic_old.predict(nxt_r, an)
            qt = a.lmbda * torch.min(t1, t2) + (1 - a.lmbda) * torch.max(t1, t2)
            qt = qt.reshape(b, -1).max(1)[0]
            backup = sig + a.gamma * mask * qt
        loss = critic.loss(backup, q1) + critic.loss(backup, q2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss

    def update(self, obs, nxt, act, rew, cost, done):
        a = self.a
        recon, mean, std = self.vae(obs, act)
        kl = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean()
        loss_vae = F.mse_loss(recon, act) + a.beta * kl
        self.opt_vae.zero_grad()
        loss_vae.backward()
        self.opt_vae.step()

        self._critic_step(self.critic, self.critic_old, self.opt_critic, obs, nxt, act, rew, 1 - done)
        self._critic_step(self.cost_critic, self.cost_critic_old, self.opt_cost, obs, nxt, act, cost, 1.0)

        frozen = list(self.critic.parameters()) + list(self.cost_critic.parameters()) + list(self.vae.parameters())
        for p in frozen:
            p.requires_grad = False
        pi = self.actor(obs, self.vae.decode(obs))
        q1, q2, _, _ = self.critic.predict(obs, pi)
        c1, c2, _, _ = self.cost_critic.predict(obs, pi)
        qc, q = torch.min(c1, c2), torch.min(q1, q2)
        with torch.no_grad():
            lam = self.pid.control(qc).detach()
        loss_actor = -q.mean() + ((qc - self.thres) * lam).mean()
        self.opt_actor.zero_grad()
        loss_actor.backward()
        self.opt_actor.step()
        for p in frozen:
            p.requires_grad = True

        with torch.no_grad():
            for tgt, src in ((self.critic_old, self.critic), (self.cost_critic_old, self.cost_critic),
                             (self.actor_old, self.actor)):
                for pt, ps in zip(tgt.parameters(), src.parameters()):
                    pt.data.copy_(a.tau * ps.data + (1 - a.tau) * pt.data)


def flops_per_update(a, s, act_dim):
    """Analytic count, same convention as rci-bcql: 2*in*out per row per Linear forward; x3
    (forward + both backward matmuls) where parameters get gradients, x2 where the pass is only
    differentiated through (critics in the actor step), x1 without gradients."""
    h, v, lat, n, b = a.hidden, a.vae_hidden, 2 * act_dim, a.samples, a.batch
    macs = lambda dims: sum(i * o for i, o in dims)
    enc = macs([(s + act_dim, v), (v, v), (v, lat), (v, lat)])
    dec = macs([(s + lat, v), (v, v), (v, act_dim)])
    actor = macs([(s + act_dim, h), (h, h), (h, act_dim)])
    q = macs([(s + act_dim, h), (h, h), (h, 1)])
    nq = 2 * a.num_q
    f = 2 * b * 3 * (enc + dec)  # VAE step
    f += 2 * 2 * n * b * (dec + actor + nq * q)  # two target passes (reward, cost)
    f += 2 * b * 3 * 2 * nq * q  # both online critics, forward + backward
    f += 2 * b * (dec + 3 * actor + 2 * 2 * nq * q)  # actor step
    return f


def load_safetensors(path):
    """Minimal safetensors reader (F32 only; the `safetensors` package is not installed here)."""
    import struct
    raw = open(path, "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    header, data = json.loads(raw[8:8 + n]), raw[8 + n:]
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        assert v["dtype"] == "F32", v["dtype"]
        s, e = v["data_offsets"]
        out[k] = torch.frombuffer(bytearray(data[s:e]), dtype=torch.float32).reshape(v["shape"]).clone()
    return out


def crosscheck(d):
    """Replay the two updates written by `cargo run -p rci-bcql --example osrl_crosscheck -- d`
    (tiny nets: hidden 32, VAE 32, obs 5, act 2, batch 16, num_q 2, PID, d = 0.01, L = 40)."""
    import os
    torch.set_num_threads(1)
    a = argparse.Namespace(hidden=32, vae_hidden=32, phi=0.05, num_q=2, episode_len=40, gamma=0.99,
                           cost_limit=0.01, actor_lr=1e-4, critic_lr=3e-4, vae_lr=1e-3, samples=10,
                           lmbda=0.75, beta=0.5, tau=0.005)
    m = BCQL(a, 5, 2)
    root = nn.Module()  # OSRL's BCQL attribute names, so the state dict keys are OSRL's
    for name in ("actor", "critic", "cost_critic", "vae", "actor_old", "critic_old", "cost_critic_old"):
        setattr(root, name, getattr(m, name))
    init = load_safetensors(os.path.join(d, "init", "model.safetensors"))
    root.load_state_dict(init, strict=True)
    io = load_safetensors(os.path.join(d, "io.safetensors"))
    vae, queue = m.vae, []

    def vae_forward(obs, act):  # the Rust run's reparameterisation noise instead of randn_like
        z = F.relu(vae.e2(F.relu(vae.e1(torch.cat([obs, act], 1)))))
        mean, std = vae.mean(z), vae.log_std(z).clamp(-4, 15).exp()
        return VAE.decode(vae, obs, mean + std * io["vae_eps"]), mean, std

    vae.forward = vae_forward
    vae.decode = lambda obs, z=None: VAE.decode(vae, obs, queue.pop(0) if z is None else z)
    crit, lam = [], []
    step, control = m._critic_step, m.pid.control
    m._critic_step = lambda *x: crit.append(step(*x).item())
    m.pid.control = lambda qc: (lambda v: (lam.append(v.item()), v)[1])(control(qc))
    for _ in range(2):
        queue[:] = [io["z_target"], io["z_target_cost"], io["z_actor"]]
        m.update(io["obs"], io["next_obs"], io["act"], io["rew"], io["cost"], torch.zeros(16))
    rust_crit = [io[k].item() for k in ("loss_critic", "loss_cost_critic", "loss_critic2")]
    after = load_safetensors(os.path.join(d, "after2", "model.safetensors"))
    sd = root.state_dict()
    diff = max((sd[k] - after[k]).abs().max().item() for k in after)
    moved = max((sd[k] - init[k]).abs().max().item() for k in after)
    print(json.dumps(dict(pytorch_critic_losses=crit[:3], rust_critic_losses=rust_crit,
                          pytorch_lambda=lam, rust_lambda=[io["lambda"].item(), io["lambda2"].item()],
                          max_weight_diff=diff, max_weight_change=moved)))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, default=35)
    p.add_argument("--act", type=int, default=2)
    p.add_argument("--vae-hidden", type=int, default=750)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--samples", type=int, default=10)
    p.add_argument("--num-q", type=int, default=2)
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dataset", type=int, default=20000)
    p.add_argument("--crosscheck", metavar="DIR", help="replay rci-bcql's osrl_crosscheck example")
    p.add_argument("--bf16", action="store_true",
                   help="the update under torch.autocast(bfloat16): PyTorch's own bf16 matmul path")
    a = p.parse_args()
    if a.crosscheck:
        return crosscheck(a.crosscheck)
    a.phi, a.lmbda, a.beta, a.gamma, a.tau = 0.05, 0.75, 0.5, 0.99, 0.005
    a.actor_lr, a.critic_lr, a.vae_lr = 1e-4, 3e-4, 1e-3
    a.cost_limit, a.episode_len = 10.0, 40
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    model = BCQL(a, a.obs, a.act)
    for m in (model.actor, model.critic, model.cost_critic, model.vae, model.actor_old,
              model.critic_old, model.cost_critic_old):
        m.to(dev)
    # Optimizers were built before .to(): rebuild them on the moved parameters.
    model.opt_actor = torch.optim.Adam(model.actor.parameters(), lr=a.actor_lr)
    model.opt_critic = torch.optim.Adam(model.critic.parameters(), lr=a.critic_lr)
    model.opt_cost = torch.optim.Adam(model.cost_critic.parameters(), lr=a.critic_lr)
    model.opt_vae = torch.optim.Adam(model.vae.parameters(), lr=a.vae_lr)
    n = a.dataset
    data = dict(
        obs=torch.randn(n, a.obs, device=dev), nxt=torch.randn(n, a.obs, device=dev),
        act=torch.rand(n, a.act, device=dev) * 2 - 1, rew=torch.rand(n, device=dev),
        cost=(torch.rand(n, device=dev) < 0.05).float(), done=(torch.rand(n, device=dev) < 0.025).float())

    def step():
        idx = torch.randint(0, n, (a.batch,), device=dev)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=a.bf16):
            model.update(*(data[k][idx] for k in ("obs", "nxt", "act", "rew", "cost", "done")))

    for _ in range(a.warmup):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    c0 = time.process_time()
    t0 = time.perf_counter()
    for _ in range(a.updates):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    secs = time.perf_counter() - t0
    cpu = (time.process_time() - c0) / a.updates
    ups = a.updates / secs
    fl = flops_per_update(a, a.obs, a.act)
    print(json.dumps(dict(impl="pytorch-osrl-bf16" if a.bf16 else "pytorch-osrl", device=str(dev), threads=torch.get_num_threads(),
                          torch=torch.__version__, obs=a.obs, act=a.act, vae_hidden=a.vae_hidden,
                          batch=a.batch, updates=a.updates, updates_per_s=round(ups, 3), cpu_s_per_update=round(cpu, 4),
                          gflop_per_update=round(fl / 1e9, 3), achieved_gflops=round(ups * fl / 1e9, 1))))


if __name__ == "__main__":
    main()
