#!/usr/bin/env python3
"""PyTorch reference for `cargo xtask bench --torch`: the same workloads as `cobimo bench`,
written the way the PyTorch peers (OfflineRL-Kit, CORL) write them, computing what our
code computes, on the same shapes, threads and repeat scheme.

- ensemble_train_steps_per_s: one Adam step of the 7 x (14 -> 200x4 -> 2*12) swish
  ensemble (MBPO's Gaussian NLL with inverse-variance weighting, soft log-variance bounds,
  the bound penalty 0.01 and per-layer weight decay), batch 256 per member.
- ensemble_forward_rows_per_s: means and variances of all 7 members for 50k rows each.
- rollout_transitions_per_s: COBiMO's conservative bidirectional rollout (B = 10,000
  starts, C = 5 candidates, k1 = k2 = 5, one reconstruction sample per step) with BCQ-size
  CVAEs; as the peers do, every member is evaluated for every row and the row's elite
  picked afterwards. Counted as ours: every candidate step plus every reconstruction query.
- cql_updates_per_s: one CQL(H) update at batch 256 on hopper dimensions with 3 x 256
  actor and twin critics, 10 actions per group, in the order and batching of cobimo-cql
  (actor and temperature first, one no-grad actor pass for the target and both penalty
  groups, one critic pass per critic over data + uniform + current + next actions), and
  in CORL's order (`@corl`: a call per group, eight critic calls).

- td3bc_updates_per_s, iql_updates_per_s: one update as CORL's `td3_bc.py` and `iql.py`
  write it, at their defaults (256-256, batch 256).
- bcq_updates_per_s: one update of BCQ's authors' `BCQ.py` (batch 100).
- bear_updates_per_s: one BEAR update past its warm-up, as cobimo-cql computes it, at
  d3rlpy's defaults.

--device cuda runs the same workloads on a GPU (`scripts/device-bench.sh`).

Each learner is timed in every formulation PyTorch offers for it (`NAME@FORM`: the batched
layer as baddbmm, bmm + add or einsum; Adam's default multi-tensor step or its fused CPU
kernel), and `cargo xtask bench` takes each ratio against the fastest of them.

Prints one line per figure and, with --out FILE, writes the figures as objects with
name, value, unit, median, min, max, repeats (names prefixed "torch/").
"""

import argparse
import contextlib
import json
import math
import sys
import time

import torch
import torch.nn.functional as F

OBS, ACT = 11, 3

# How Adam steps: PyTorch's default (`foreach`, on the CPU a loop of multi-tensor ops) or
# its fused CPU kernel (`fused=True`, PyTorch ≥ 2.4). Each learner is timed both ways and
# the ratios are taken against the faster.
ADAM = {}


def adam(params, lr):
    return torch.optim.Adam(params, lr=lr, **ADAM)


ADAM_FORMS = ("foreach", "fused-adam")


@contextlib.contextmanager
def adam_form(form):
    """Optimisers made inside step the `form` way."""
    ADAM.clear()
    if form == "fused-adam":
        ADAM["fused"] = True
    try:
        yield
    finally:
        ADAM.clear()


# The ways a batched layer can be written: `baddbmm` (one fused call, MBPO's layout), `bmm`
# then a broadcast add, and `einsum` then the add (OfflineRL-Kit's `EnsembleLinear`).
LAYER_FORMS = ("baddbmm", "bmm", "einsum")


def measure(name, unit, units, repeats, work):
    def run():
        work()
        if torch.cuda.is_available() and torch.get_default_device().type == "cuda":
            torch.cuda.synchronize()  # a GPU runs asynchronously: time finished work
    run()
    run()
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        rates.append(units / (time.perf_counter() - t))
    rates.sort()
    fig = {
        "name": "torch/" + name,
        "value": rates[len(rates) // 2],
        "unit": unit,
        "median": rates[len(rates) // 2],
        "min": rates[0],
        "max": rates[-1],
        "repeats": repeats,
    }
    print(f"{fig['name']:<42} {fig['median']:>12.1f} {unit:<16} "
          f"(min {fig['min']:.1f}, max {fig['max']:.1f}, {repeats} repeats)", flush=True)
    return fig


class Ensemble(torch.nn.Module):
    """E members as one batched matmul per layer ([E, in, out] weights), MBPO's layout."""

    def __init__(self, members, din, dout, hidden=(200, 200, 200, 200),
                 weight_decay=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), form="baddbmm"):
        super().__init__()
        self.form = form
        sizes = [din, *hidden, 2 * dout]
        self.w = torch.nn.ParameterList()
        self.b = torch.nn.ParameterList()
        for i, o in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(members, i, o)
            torch.nn.init.trunc_normal_(w, std=1 / (2 * math.sqrt(i)), a=-2 / (2 * math.sqrt(i)),
                                        b=2 / (2 * math.sqrt(i)))
            self.w.append(torch.nn.Parameter(w))
            self.b.append(torch.nn.Parameter(torch.zeros(members, 1, o)))
        self.dout = dout
        self.wd = weight_decay
        self.max_logvar = torch.nn.Parameter(torch.full((1, 1, dout), 0.5))
        self.min_logvar = torch.nn.Parameter(torch.full((1, 1, dout), -10.0))

    def forward(self, x):
        h = x
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            if self.form == "baddbmm":
                h = torch.baddbmm(b, h, w)
            elif self.form == "bmm":
                h = torch.bmm(h, w) + b
            else:
                h = torch.einsum("eni,eio->eno", h, w) + b
            if i + 1 < len(self.w):
                h = F.silu(h)
        mean, raw = h[..., :self.dout], h[..., self.dout:]
        lv = self.max_logvar - F.softplus(self.max_logvar - raw)
        lv = self.min_logvar + F.softplus(lv - self.min_logvar)
        return mean, lv

    def loss(self, x, y):
        mean, lv = self(x)
        fit = ((mean - y) ** 2 * torch.exp(-lv)).mean(-1).mean(-1)
        spread = lv.mean(-1).mean(-1)
        loss = (fit + spread).sum()
        loss = loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        for w, wd in zip(self.w, self.wd):
            loss = loss + 0.5 * wd * (w ** 2).sum()
        return loss


def mlp(sizes):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(torch.nn.Linear(a, b))
        if i + 2 < len(sizes):
            layers.append(torch.nn.ReLU())
    return torch.nn.Sequential(*layers)


class Cvae(torch.nn.Module):
    """BCQ's VAE decoder (750-750), used for sampling only here."""

    def __init__(self, od, ad, hidden=(750, 750)):
        super().__init__()
        self.ld = 2 * ad
        self.enc = mlp([od + ad, *hidden, 2 * self.ld])
        self.dec = mlp([od + self.ld, *hidden, ad])

    def sample(self, s):
        z = torch.randn(s.shape[0], self.ld).clamp(-0.5, 0.5)
        return torch.tanh(self.dec(torch.cat([s, z], 1)))


def ensemble_step(model, s, a, elites):
    """Every member on every row, then each row's random elite: (next, member)."""
    x = torch.cat([s, a], 1).unsqueeze(0).expand(model.w[0].shape[0], -1, -1)
    mean, lv = model(x)
    pick = elites[torch.randint(len(elites), (s.shape[0],))]
    rows = torch.arange(s.shape[0])
    mean, lv = mean[pick, rows], lv[pick, rows]
    out = mean + torch.exp(0.5 * lv) * torch.randn_like(mean)
    return s + out[:, :OBS], out[:, OBS]


def mopo_rollout(model, policy, starts, horizon, elites, coef=0.5):
    """MOPO's rollouts as OfflineRL-Kit's `EnsembleDynamics.step` makes them: every member
    on every row, each row's sample from a random elite, the reward lowered by coef times the
    largest member's std norm."""
    s = starts
    for _ in range(horizon):
        a, _ = policy(s)
        x = torch.cat([s, a], 1).unsqueeze(0).expand(model.w[0].shape[0], -1, -1)
        mean, lv = model(x)
        std = torch.exp(0.5 * lv)
        samples = mean + torch.randn_like(mean) * std
        pick = elites[torch.randint(len(elites), (s.shape[0],))]
        out = samples[pick, torch.arange(s.shape[0])]
        _reward = out[:, OBS] - coef * std.norm(dim=2).amax(0)
        s = s + out[:, :OBS]
    return s


def cobimo_rollout(fm, bm, fp, bp, starts, c, k1, k2, elites):
    """Algorithm 4: C candidates per start and direction, the least reconstruction error
    kept, both sides joined at the start. Returns the joined states."""
    b = starts.shape[0]
    s0 = starts.repeat_interleave(c, 0)
    chosen = []
    for model, other, policy, k in ((fm, bm, fp, k1), (bm, fm, bp, k2)):
        s, err, traj = s0, torch.zeros(b * c), []
        for _ in range(k):
            a = policy.sample(s)
            s2, _r = ensemble_step(model, s, a, elites)
            rec, _ = ensemble_step(other, s2, a, elites)
            err += (rec - s).norm(dim=1)
            traj.append(s2)
            s = s2
        best = (err / k).view(b, c).argmin(1) + torch.arange(b) * c
        chosen.append(torch.stack(traj, 1)[best])
    return torch.cat([chosen[1].flip(1), starts.unsqueeze(1), chosen[0]], 1)


class Cql:
    """CQL(H) on SAC, as cobimo-cql's `Cql::update` computes it."""

    def __init__(self, od, ad, hidden=(256, 256, 256)):
        self.ad = ad
        self.actor = mlp([od, *hidden, 2 * ad])
        self.q = [mlp([od + ad, *hidden, 1]) for _ in range(2)]
        self.q_t = [mlp([od + ad, *hidden, 1]) for _ in range(2)]
        for t, q in zip(self.q_t, self.q):
            t.load_state_dict(q.state_dict())
            t.requires_grad_(False)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.actor_opt = adam(self.actor.parameters(), lr=1e-4)
        self.critic_opt = adam([p for q in self.q for p in q.parameters()], lr=3e-4)
        self.alpha_opt = adam([self.log_alpha], lr=1e-4)

    def policy(self, s):
        h = self.actor(s)
        mu, log_std = h[:, :self.ad], h[:, self.ad:].clamp(-20, 2)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        a = torch.tanh(u)
        logp = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)
                - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp

    def qv(self, net, s, a):
        return net(torch.cat([s, a], 1)).squeeze(1)

    def actor_and_alpha_step(self, s):
        """The actor and temperature updates (both orders share them); returns the new α."""
        a_pi, logp_pi = self.policy(s)
        alpha = self.log_alpha.exp().detach()
        q_pi = torch.min(self.qv(self.q[0], s, a_pi), self.qv(self.q[1], s, a_pi))
        actor_loss = (alpha * logp_pi - q_pi).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = -(self.log_alpha * (logp_pi.detach() - self.ad)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        return self.log_alpha.exp().detach()

    def critic_step(self, loss, tau):
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        for t, q in zip(self.q_t, self.q):
            polyak(t, q, tau)

    def update(self, s, a, r, s2, d, n=10, gamma=0.99, tau=0.005, weight=5.0):
        b = s.shape[0]
        alpha = self.actor_and_alpha_step(s)

        s_rep = s.repeat_interleave(n, 0)
        s2_rep = s2.repeat_interleave(n, 0)
        with torch.no_grad():
            acts, logps = self.policy(torch.cat([s2, s_rep, s2_rep], 0))
            a2, logp2 = acts[:b], logps[:b]
            a_curr, logp_curr = acts[b:b + b * n], logps[b:b + b * n].view(b, n)
            a_next, logp_next = acts[b + b * n:], logps[b + b * n:].view(b, n)
            q_next = torch.min(self.qv(self.q_t[0], s2, a2), self.qv(self.q_t[1], s2, a2))
            y = r + gamma * (1 - d) * (q_next - alpha * logp2)
        a_rand = torch.empty(b * n, self.ad).uniform_(-1, 1)
        log_u = -self.ad * math.log(2.0)
        s_all = torch.cat([s, s_rep, s_rep, s_rep], 0)
        a_all = torch.cat([a, a_rand, a_curr, a_next], 0)
        loss = 0
        for net in self.q:
            q = self.qv(net, s_all, a_all)
            q_data = q[:b]
            q_rand = q[b:b + b * n].view(b, n)
            q_curr = q[b + b * n:b + 2 * b * n].view(b, n)
            q_nxt = q[b + 2 * b * n:].view(b, n)
            cat = torch.cat([q_rand - log_u, q_nxt - logp_next, q_curr - logp_curr], 1)
            pen = torch.logsumexp(cat, 1).mean() - q_data.mean()
            loss = loss + F.mse_loss(q_data, y) + weight * pen
        self.critic_step(loss, tau)


class SacKit(Cql):
    """SAC as OfflineRL-Kit's `SACPolicy.learn` writes it (the learner of its MOPO and
    MOBILE): 2 × 256, each critic its own loss and optimiser, then the actor and the
    temperature, then the targets."""

    def __init__(self, od, ad, hidden=(256, 256)):
        super().__init__(od, ad, hidden)
        self.critic_opts = [adam(q.parameters(), lr=3e-4) for q in self.q]

    def update(self, s, a, r, s2, d, gamma=0.99, tau=0.005):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.policy(s2)
            q_next = torch.min(self.qv(self.q_t[0], s2, a2), self.qv(self.q_t[1], s2, a2))
            y = r + gamma * (1 - d) * (q_next - alpha * logp2)
        for net, opt in zip(self.q, self.critic_opts):
            loss = ((self.qv(net, s, a) - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.actor_and_alpha_step(s)
        for t, q in zip(self.q_t, self.q):
            polyak(t, q, tau)


class CqlCorl(Cql):
    """The same CQL(H) update in CORL's `cql.py` order: a separate actor call for each of
    the state, the next state and the two repeated groups, and a separate critic call for
    the data actions and each of the three penalty groups (each critic, eight in all), where
    `Cql.update` batches them into one pass per critic."""

    def update(self, s, a, r, s2, d, n=10, gamma=0.99, tau=0.005, weight=5.0):
        b = s.shape[0]
        alpha = self.actor_and_alpha_step(s)

        with torch.no_grad():
            a2, logp2 = self.policy(s2)
            q_next = torch.min(self.qv(self.q_t[0], s2, a2), self.qv(self.q_t[1], s2, a2))
            y = r + gamma * (1 - d) * (q_next - alpha * logp2)
        s_rep, s2_rep = s.repeat_interleave(n, 0), s2.repeat_interleave(n, 0)
        a_rand = torch.empty(b * n, self.ad).uniform_(-1, 1)
        with torch.no_grad():
            a_curr, logp_curr = self.policy(s_rep)
            a_next, logp_next = self.policy(s2_rep)
        log_u = -self.ad * math.log(2.0)
        loss = 0
        for net in self.q:
            q_data = self.qv(net, s, a)
            q_rand = self.qv(net, s_rep, a_rand).view(b, n)
            q_curr = self.qv(net, s_rep, a_curr).view(b, n)
            q_nxt = self.qv(net, s_rep, a_next).view(b, n)
            cat = torch.cat([q_rand - log_u, q_nxt - logp_next.view(b, n),
                             q_curr - logp_curr.view(b, n)], 1)
            pen = torch.logsumexp(cat, 1).mean() - q_data.mean()
            loss = loss + F.mse_loss(q_data, y) + weight * pen
        self.critic_step(loss, tau)


def polyak(target, source, tau):
    with torch.no_grad():
        for pt, ps in zip(target.parameters(), source.parameters()):
            pt.mul_(1 - tau).add_(ps, alpha=tau)


def copy_of(net):
    import copy
    t = copy.deepcopy(net)
    t.requires_grad_(False)
    return t


class Td3Bc:
    """TD3+BC as CORL's `td3_bc.py` writes it (the authors' algorithm): 256-256, lr 3e-4."""

    def __init__(self, od, ad, hidden=(256, 256)):
        self.actor = torch.nn.Sequential(mlp([od, *hidden, ad]), torch.nn.Tanh())
        self.actor_t = copy_of(self.actor)
        self.q = [mlp([od + ad, *hidden, 1]) for _ in range(2)]
        self.q_t = [copy_of(q) for q in self.q]
        self.actor_opt = adam(self.actor.parameters(), lr=3e-4)
        self.critic_opt = adam([p for q in self.q for p in q.parameters()], lr=3e-4)
        self.it = 0

    def update(self, s, a, r, s2, d, gamma=0.99, tau=0.005, alpha=2.5):
        self.it += 1
        with torch.no_grad():
            noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
            a2 = (self.actor_t(s2) + noise).clamp(-1, 1)
            x2 = torch.cat([s2, a2], 1)
            q2 = torch.min(self.q_t[0](x2), self.q_t[1](x2)).squeeze(1)
            y = r + (1 - d) * gamma * q2
        x = torch.cat([s, a], 1)
        loss = F.mse_loss(self.q[0](x).squeeze(1), y) + F.mse_loss(self.q[1](x).squeeze(1), y)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        if self.it % 2 == 0:
            pi = self.actor(s)
            q = self.q[0](torch.cat([s, pi], 1))
            lmbda = alpha / q.abs().mean().detach()
            actor_loss = -lmbda * q.mean() + F.mse_loss(pi, a)
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            for t, q in zip(self.q_t, self.q):
                polyak(t, q, tau)
            polyak(self.actor_t, self.actor, tau)


class Iql:
    """IQL as CORL's `iql.py` writes it: twin Q, V, Gaussian actor with a
    state-independent log-std, cosine-decayed actor rate; V, then Q, then the actor."""

    def __init__(self, od, ad, hidden=(256, 256), steps=1_000_000):
        self.q = [mlp([od + ad, *hidden, 1]) for _ in range(2)]
        self.q_t = [copy_of(q) for q in self.q]
        self.v = mlp([od, *hidden, 1])
        self.actor = torch.nn.Sequential(mlp([od, *hidden, ad]), torch.nn.Tanh())
        self.log_std = torch.zeros(ad, requires_grad=True)
        self.q_opt = adam([p for q in self.q for p in q.parameters()], lr=3e-4)
        self.v_opt = adam(self.v.parameters(), lr=3e-4)
        self.actor_opt = adam([*self.actor.parameters(), self.log_std], lr=3e-4)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_opt, steps)

    def update(self, s, a, r, s2, d, gamma=0.99, tau=0.005, expectile=0.7, beta=3.0):
        x = torch.cat([s, a], 1)
        with torch.no_grad():
            target_q = torch.min(self.q_t[0](x), self.q_t[1](x)).squeeze(1)
            next_v = self.v(s2).squeeze(1)
        v = self.v(s).squeeze(1)
        adv = target_q - v
        v_loss = (torch.abs(expectile - (adv < 0).float()) * adv ** 2).mean()
        self.v_opt.zero_grad()
        v_loss.backward()
        self.v_opt.step()
        y = r + (1 - d) * gamma * next_v
        q_loss = sum(F.mse_loss(q(x).squeeze(1), y) for q in self.q) / 2
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        for t, q in zip(self.q_t, self.q):
            polyak(t, q, tau)
        w = torch.exp(beta * adv.detach()).clamp(max=100.0)
        dist = torch.distributions.Normal(self.actor(s), self.log_std.clamp(-20, 2).exp())
        actor_loss = (w * -dist.log_prob(a).sum(-1)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        self.sched.step()


class Vae(torch.nn.Module):
    """BCQ's VAE (750-750, latent 2|A|), as its authors' `BCQ.py`."""

    def __init__(self, od, ad, hidden=(750, 750)):
        super().__init__()
        self.ld = 2 * ad
        self.enc = mlp([od + ad, *hidden, 2 * self.ld])
        self.dec = mlp([od + self.ld, *hidden, ad])

    def forward(self, s, a):
        h = self.enc(torch.cat([s, a], 1))
        mean, log_std = h[:, :self.ld], h[:, self.ld:].clamp(-4, 15)
        std = log_std.exp()
        z = mean + std * torch.randn_like(std)
        return self.decode(s, z), mean, std

    def decode(self, s, z=None):
        if z is None:
            z = torch.randn(s.shape[0], self.ld).clamp(-0.5, 0.5)
        return torch.tanh(self.dec(torch.cat([s, z], 1)))

    def loss(self, s, a):
        rec, mean, std = self(s, a)
        kl = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean()
        return F.mse_loss(rec, a) + 0.5 * kl


class Bcq:
    """BCQ as its authors' `BCQ.py`: VAE 750-750, perturbation and critics 400-300,
    lr 1e-3, batch 100, 10 proposals per next state, λ = 0.75, Φ = 0.05."""

    def __init__(self, od, ad):
        self.actor = mlp([od + ad, 400, 300, ad])
        self.actor_t = copy_of(self.actor)
        self.q = [mlp([od + ad, 400, 300, 1]) for _ in range(2)]
        self.q_t = [copy_of(q) for q in self.q]
        self.vae = Vae(od, ad)
        self.actor_opt = adam(self.actor.parameters(), lr=1e-3)
        self.critic_opt = adam([p for q in self.q for p in q.parameters()], lr=1e-3)
        self.vae_opt = adam(self.vae.parameters(), lr=1e-3)

    def perturb(self, net, s, a, phi=0.05):
        return (a + phi * torch.tanh(net(torch.cat([s, a], 1)))).clamp(-1, 1)

    def update(self, s, a, r, s2, d, gamma=0.99, tau=0.005, lmbda=0.75, n=10):
        vae_loss = self.vae.loss(s, a)
        self.vae_opt.zero_grad()
        vae_loss.backward()
        self.vae_opt.step()
        with torch.no_grad():
            s2r = torch.repeat_interleave(s2, n, 0)
            a2 = self.perturb(self.actor_t, s2r, self.vae.decode(s2r))
            x2 = torch.cat([s2r, a2], 1)
            q1, q2 = self.q_t[0](x2), self.q_t[1](x2)
            tq = lmbda * torch.min(q1, q2) + (1 - lmbda) * torch.max(q1, q2)
            tq = tq.reshape(s.shape[0], -1).max(1)[0]
            y = r + (1 - d) * gamma * tq
        x = torch.cat([s, a], 1)
        loss = F.mse_loss(self.q[0](x).squeeze(1), y) + F.mse_loss(self.q[1](x).squeeze(1), y)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        with torch.no_grad():
            sampled = self.vae.decode(s)
        pert = self.perturb(self.actor, s, sampled)
        actor_loss = -self.q[0](torch.cat([s, pert], 1)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        for t, q in zip(self.q_t, self.q):
            polyak(t, q, tau)
        polyak(self.actor_t, self.actor, tau)


class Bear:
    """BEAR as cobimo-cql's `Bear::update` computes it (d3rlpy's defaults): tanh-Gaussian
    actor and twin critics 256-256, BCQ's VAE as imitator, 10 target samples, 4 MMD samples
    (Laplacian, σ = 20), learned temperature and multiplier; past the warm-up."""

    def __init__(self, od, ad, hidden=(256, 256)):
        self.ad = ad
        self.actor = mlp([od, *hidden, 2 * ad])
        self.q = [mlp([od + ad, *hidden, 1]) for _ in range(2)]
        self.q_t = [copy_of(q) for q in self.q]
        self.vae = Vae(od, ad)
        self.log_temp = torch.zeros(1, requires_grad=True)
        self.log_mult = torch.zeros(1, requires_grad=True)
        self.actor_opt = adam(self.actor.parameters(), lr=1e-4)
        self.critic_opt = adam([p for q in self.q for p in q.parameters()], lr=3e-4)
        self.vae_opt = adam(self.vae.parameters(), lr=3e-4)
        self.temp_opt = adam([self.log_temp], lr=1e-4)
        self.mult_opt = adam([self.log_mult], lr=1e-3)

    def sample(self, s):
        h = self.actor(s)
        mu, log_std = h[:, :self.ad], h[:, self.ad:].clamp(-20, 2)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        logp = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)
                - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), logp, u

    def update(self, s, a, r, s2, d, gamma=0.99, tau=0.005, lmbda=0.75, n=10, k=4):
        b = s.shape[0]
        vae_loss = self.vae.loss(s, a)
        self.vae_opt.zero_grad()
        vae_loss.backward()
        self.vae_opt.step()
        temp = self.log_temp.exp().detach()
        with torch.no_grad():
            s2r = torch.repeat_interleave(s2, n, 0)
            a2, logp2, _ = self.sample(s2r)
            x2 = torch.cat([s2r, a2], 1)
            q1, q2 = self.q_t[0](x2), self.q_t[1](x2)
            tq = (lmbda * torch.min(q1, q2) + (1 - lmbda) * torch.max(q1, q2)).view(b, n)
            best = tq.argmax(1, keepdim=True)
            v2 = tq.gather(1, best).squeeze(1) - temp * logp2.view(b, n).gather(1, best).squeeze(1)
            y = r + (1 - d) * gamma * v2
        x = torch.cat([s, a], 1)
        loss = F.mse_loss(self.q[0](x).squeeze(1), y) + F.mse_loss(self.q[1](x).squeeze(1), y)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        sr = torch.repeat_interleave(s, k, 0)
        with torch.no_grad():
            z = torch.randn(b * k, self.vae.ld).clamp(-0.5, 0.5)
            behaviour = self.vae.dec(torch.cat([sr, z], 1)).view(b, k, self.ad)
        _, _, raw = self.sample(sr)
        raw = raw.view(b, k, self.ad)
        kern = lambda x, y: torch.exp(-(x.unsqueeze(2) - y.unsqueeze(1)).abs().sum(-1) / 40.0).mean((1, 2))
        dist = (kern(raw, raw) - 2 * kern(raw, behaviour) + kern(behaviour, behaviour) + 1e-6).sqrt()
        mult = self.log_mult.exp()
        a_pi, logp, _ = self.sample(s)
        xa = torch.cat([s, a_pi], 1)
        q_pi = torch.min(self.q[0](xa), self.q[1](xa)).squeeze(1)
        actor_loss = (temp * logp - q_pi + mult.detach() * (dist - 0.05)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        temp_loss = -(self.log_temp.exp() * (logp.detach() - self.ad)).mean()
        self.temp_opt.zero_grad()
        temp_loss.backward()
        self.temp_opt.step()
        mult_loss = -(mult * (dist.detach() - 0.05)).mean()
        self.mult_opt.zero_grad()
        mult_loss.backward()
        self.mult_opt.step()
        with torch.no_grad():
            self.log_mult.clamp_(-5, 10)
        for t, q in zip(self.q_t, self.q):
            polyak(t, q, tau)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only")
    ap.add_argument("--out", help="write the figures as JSON to this file")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # Every tensor and parameter below is made on this device.
    torch.set_default_device(args.device)
    torch.manual_seed(0)
    want = lambda n: args.only is None or args.only in n
    r = max(1, args.repeats)

    class Figures(list):
        """Rewrites --out after every figure, so a run stopped by a time limit keeps the
        figures it finished."""

        def append(self, fig):
            super().append(fig)
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(self, f, indent=2)

    figs = Figures()
    e, bs = 7, 256

    if want("ensemble_train_steps_per_s"):
        x, y = torch.randn(e, bs, OBS + ACT), torch.randn(e, bs, OBS + 1)
        for form, optim in ((f, o) for f in LAYER_FORMS for o in ADAM_FORMS):
            with adam_form(optim):
                model = Ensemble(e, OBS + ACT, OBS + 1, form=form)
                opt = adam(model.parameters(), lr=1e-3)

            def work():
                for _ in range(20):
                    opt.zero_grad()
                    model.loss(x, y).backward()
                    opt.step()
            figs.append(measure(f"ensemble_train_steps_per_s@{form}+{optim}", "steps/s", 20, r,
                                work))

    if want("ensemble_forward_rows_per_s"):
        rows = 50_000
        x = torch.rand(rows, OBS + ACT) * 2 - 1
        for form in LAYER_FORMS:
            model = Ensemble(e, OBS + ACT, OBS + 1, form=form)

            def work():
                with torch.no_grad():
                    model(x.unsqueeze(0).expand(e, -1, -1))
            figs.append(measure(f"ensemble_forward_rows_per_s@{form}", "rows·members/s",
                                rows * e, r, work))

    if want("rollout_transitions_per_s"):
        fm, bm = Ensemble(e, OBS + ACT, OBS + 1), Ensemble(e, OBS + ACT, OBS + 1)
        fp, bp = Cvae(OBS, ACT), Cvae(OBS, ACT)
        starts = torch.rand(10_000, OBS) * 2 - 1
        elites = torch.arange(5)
        b, c, k1, k2 = 10_000, 5, 5, 5
        queries = b * c * (k1 + k2) * 2

        def work():
            with torch.no_grad():
                cobimo_rollout(fm, bm, fp, bp, starts, c, k1, k2, elites)
        figs.append(measure("rollout_transitions_per_s", "transitions/s", queries, min(r, 3), work))

    if want("mopo_rollout_transitions_per_s"):
        fm, sac = Ensemble(e, OBS + ACT, OBS + 1), SacKit(OBS, ACT)
        starts = torch.rand(10_000, OBS) * 2 - 1
        elites = torch.arange(5)

        def work():
            with torch.no_grad():
                mopo_rollout(fm, sac.policy, starts, 5, elites)
        figs.append(measure("mopo_rollout_transitions_per_s", "transitions/s", 10_000 * 5,
                            min(r, 3), work))

    for name, hidden in (("cql_updates_per_s", (256, 256, 256)),
                         ("cql_updates_per_s/2x128", (128, 128))):
        if not want(name):
            continue
        n_data = 10_000
        data = (torch.rand(n_data, OBS) * 2 - 1, torch.rand(n_data, ACT) * 2 - 1,
                torch.rand(n_data), torch.zeros(n_data))
        for (layout, make), optim in ((m, o) for m in (("batched", Cql), ("corl", CqlCorl))
                                      for o in ADAM_FORMS):
            with adam_form(optim):
                cql = make(OBS, ACT, hidden)

            def work():
                for _ in range(5):
                    idx = torch.randint(n_data, (256,))
                    s, a, rew, d = (t[idx] for t in data)
                    cql.update(s, a, rew, s, d)
            figs.append(measure(f"{name}@{layout}+{optim}", "updates/s", 5, r, work))

    for name, make, batch in (("sac_updates_per_s", lambda: SacKit(OBS, ACT), 256),
                              ("td3bc_updates_per_s", lambda: Td3Bc(OBS, ACT), 256),
                              ("iql_updates_per_s", lambda: Iql(OBS, ACT), 256),
                              ("bcq_updates_per_s", lambda: Bcq(OBS, ACT), 100),
                              ("bear_updates_per_s", lambda: Bear(OBS, ACT), 256)):
        if not want(name):
            continue
        n_data = 10_000
        data = (torch.rand(n_data, OBS) * 2 - 1, torch.rand(n_data, ACT) * 2 - 1,
                torch.rand(n_data), torch.zeros(n_data))
        for optim in ADAM_FORMS:
            with adam_form(optim):
                learner = make()

            def work():
                for _ in range(20):
                    idx = torch.randint(n_data, (batch,))
                    s, a, rew, d = (t[idx] for t in data)
                    learner.update(s, a, rew, s, d)
            figs.append(measure(f"{name}@{optim}", "updates/s", 20, r, work))

    return 0


if __name__ == "__main__":
    sys.exit(main())
