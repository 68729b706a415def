"""The APG/SHAC trainer (`diffquad.optim.apg`): its gradient on a linear system with a quadratic cost equals
the analytic one (with the critic's bootstrap, the state-gradient decay and the observations' gradient scaled
by the `inputs` map), and no gradient crosses a reset."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from diffquad.optim.apg import APGConfig, APGTrainer, scale_grad


class _Sim:
    def __init__(self, x: torch.Tensor) -> None:
        self.state = x


class LinearTask:
    """x' = a x + b u, reward −(q x² + ρ u²); a bool mask `reset_at` [steps, B] restarts envs at x = 1 (truncated)."""

    def __init__(self, x0: torch.Tensor, a=0.9, b=0.5, q=1.0, rho=0.1, reset_at=None) -> None:
        self.num_envs, self.device = x0.shape[0], torch.device("cpu")
        self.generator = torch.Generator().manual_seed(0)
        self.max_episode_length = 1000
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        self.sim = _Sim(x0.clone())
        self.state_hook = None
        self.a, self.b, self.q, self.rho, self.reset_at, self.k = a, b, q, rho, reset_at, 0

    def detach_(self):
        self.sim.state = self.sim.state.detach()
        return self

    def observations(self):
        return {"x": self.sim.state[:, None]}

    def step(self, u):
        x, u = self.sim.state, u[:, 0]
        r = -(self.q * x ** 2 + self.rho * u ** 2)
        nxt = self.a * x + self.b * u
        trunc = torch.zeros(self.num_envs, dtype=torch.bool)
        if self.reset_at is not None:
            trunc = self.reset_at[self.k]
            nxt = torch.where(trunc, torch.ones_like(nxt), nxt)
        self.k += 1
        self.sim.state = nxt if self.state_hook is None else self.state_hook(nxt)
        return self.observations(), r, torch.zeros_like(trunc), trunc


class QuadraticCritic(nn.Module):
    def __init__(self, c: float) -> None:
        super().__init__()
        self.c = nn.Parameter(torch.tensor(c))

    def forward(self, obs):
        return -self.c * obs["x"][:, 0] ** 2


def analytic_grad(k, x0, W, gamma, a, b, q, rho, c=0.0, decay=1.0, s=1.0):
    """d/dk of the SHAC actor loss −1/(W B) Σ_envs [Σ_t γ^t r_t + γ^W V(x_W)] for u = −k x, V = −c x², with the
    state gradient scaled by `decay` per period and the observation's gradient by `s` (the actor and the critic
    read x with its gradient × s): du_t/dk = −x_t − k s dx_t, dx_{t+1}/dk = decay (a dx_t + b du_t/dk)."""
    m = a - b * k
    x = [x0 * m ** t for t in range(W + 1)]
    dx = [0 * x0]
    for t in range(W):
        dx.append(decay * ((a - b * k * s) * dx[t] - b * x[t]))
    ret_grad = 0.0
    for t in range(W):  # r_t = −(q x_t² + ρ u_t²), u_t = −k x_t
        ret_grad = ret_grad + gamma ** t * (-2 * q * x[t] * dx[t] - 2 * rho * k * x[t] * (x[t] + k * s * dx[t]))
    ret_grad = ret_grad + gamma ** W * (-c * 2 * x[W] * s * dx[W])
    return float(-(ret_grad.sum()) / (W * x0.numel()))


def _trainer(task, critic, inputs=None, penalty=None, **kw):
    actor = nn.Linear(1, 1, bias=False).double()
    with torch.no_grad():
        actor.weight.fill_(-0.7)  # u = −k x, k = 0.7
    cfg = APGConfig(random_start=False, clip=1e6, **kw)
    return actor, APGTrainer(task, _Wrap(actor), critic, cfg, inputs=inputs, penalty=penalty)


class _Wrap(nn.Module):
    def __init__(self, lin: nn.Linear) -> None:
        super().__init__()
        self.lin = lin

    def forward(self, obs):
        return self.lin(obs["x"])


@pytest.mark.parametrize("critic_c, decay", [(None, 1.0), (2.0, 1.0), (2.0, 0.8)])
def test_gradient_equals_the_analytic_one(critic_c, decay):
    torch.manual_seed(0)
    x0 = torch.randn(5, dtype=torch.float64)
    task = LinearTask(x0)
    critic = None if critic_c is None else QuadraticCritic(critic_c).double()
    actor, tr = _trainer(task, critic, horizon=12, gamma=0.95, decay=decay)
    loss, _ = tr._rollout()
    loss.backward()
    got = -float(actor.weight.grad)  # the loss's derivative in k = −w
    want = analytic_grad(0.7, x0, 12, 0.95, 0.9, 0.5, 1.0, 0.1, c=critic_c or 0.0, decay=decay)
    assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("s", [0.0, 0.3])
def test_the_inputs_map_scales_the_observations_gradient(s):
    """`inputs` = x with its gradient × s (`scale_grad`): the actor's and the critic's path back into the state
    is scaled, the weights' own gradient and every value are not."""
    torch.manual_seed(1)
    x0 = torch.randn(4, dtype=torch.float64)
    inputs = lambda obs: {"x": scale_grad(obs["x"], s)}
    actor, tr = _trainer(LinearTask(x0), QuadraticCritic(1.5).double(), inputs=inputs, horizon=9, gamma=0.9)
    loss, data = tr._rollout()
    loss.backward()
    want = analytic_grad(0.7, x0, 9, 0.9, 0.9, 0.5, 1.0, 0.1, c=1.5, s=s)
    assert -float(actor.weight.grad) == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert want != pytest.approx(analytic_grad(0.7, x0, 9, 0.9, 0.9, 0.5, 1.0, 0.1, c=1.5), rel=1e-3)
    _, ref = _trainer(LinearTask(x0), QuadraticCritic(1.5).double(), horizon=9, gamma=0.9)
    loss_ref, data_ref = ref._rollout()
    assert float(loss.detach()) == pytest.approx(float(loss_ref.detach()), rel=1e-12)
    assert torch.equal(data["reward"], data_ref["reward"])


def test_the_action_penalty_enters_the_actor_loss_only():
    """penalty(u) = 0.3 u² is the linear system's ρ raised by 0.3 in the actor's gradient; the rewards the critic
    regresses and the trainer reports are the task's."""
    torch.manual_seed(2)
    x0 = torch.randn(3, dtype=torch.float64)
    actor, tr = _trainer(LinearTask(x0), QuadraticCritic(1.0).double(), penalty=lambda u: 0.3 * u[:, 0] ** 2,
                         horizon=7, gamma=0.9)
    loss, data = tr._rollout()
    loss.backward()
    want = analytic_grad(0.7, x0, 7, 0.9, 0.9, 0.5, 1.0, 0.1 + 0.3, c=1.0)
    assert -float(actor.weight.grad) == pytest.approx(want, rel=1e-9, abs=1e-12)
    _, ref = _trainer(LinearTask(x0), QuadraticCritic(1.0).double(), horizon=7, gamma=0.9)
    _, data_ref = ref._rollout()
    assert torch.equal(data["reward"], data_ref["reward"])


def test_no_gradient_crosses_a_reset():
    """Env 0 is reset (truncated) after period 4: its loss terms after the reset do not depend on x0[0]."""
    x0 = torch.tensor([0.8, -0.5], dtype=torch.float64, requires_grad=True)
    reset_at = torch.zeros(10, 2, dtype=torch.bool)
    reset_at[4, 0] = True
    task = LinearTask(x0, reset_at=reset_at)
    _, tr = _trainer(task, None, horizon=10, gamma=1.0)
    task.detach_ = lambda: task  # keep x0's graph to look at d loss / d x0
    loss, _ = tr._rollout()
    (g,) = torch.autograd.grad(loss, x0)
    m, k = 0.9 - 0.5 * 0.7, 0.7
    # env 0 contributes −1/(W B) Σ_{t ≤ 4} r_t with r_t = −(q + ρ k²) m^(2t) x0²: d/dx0 = 2 (q + ρ k²) x0 Σ m^(2t) / 20
    want0 = 2 * (1 + 0.1 * k ** 2) * 0.8 * sum(m ** (2 * t) for t in range(5)) / 20
    assert float(g[0]) == pytest.approx(want0, rel=1e-9)


def test_bad_config_is_refused():
    for bad in ({"horizon": 0}, {"gamma": 1.5}, {"decay": 0.0}, {"clip": -1.0}, {"betas": (0.9,)}):
        with pytest.raises(ValueError, match="APGConfig|decay"):
            APGConfig(**bad)


def test_reward_gradient_floor_keeps_the_values_and_bounds_the_slope():
    from diffquad.envs.task import RewardWeights, reward_kernel

    x = torch.tensor([0.0, 0.5, 3.0, 10.0], dtype=torch.float64, requires_grad=True)
    y = reward_kernel(x, 0.2)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert torch.equal(y.detach(), torch.exp(-x.detach()))
    assert torch.allclose(g, -torch.exp(-x.detach()).clamp_min(0.2))
    (g0,) = torch.autograd.grad(reward_kernel(x, 0.0).sum(), x)
    assert torch.allclose(g0, -torch.exp(-x.detach()))
    with pytest.raises(ValueError, match="grad_floor"):
        RewardWeights(grad_floor=1.5)
