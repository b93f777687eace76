"""Flow matching exactly as SPEC 4: shifted Beta(1.5, 1) times, straight paths, 10 Euler steps."""
import torch
from torch import nn

from retouch_rl.modules.action_expert import time_embedding
from retouch_rl.modules.flow_matching import (
    euler_sample,
    flow_matching_loss,
    interpolate,
    sample_noise,
    sample_time,
    velocity_target,
)


def test_flow_time_is_shifted_beta_1_5_1():
    t = sample_time(200_000, (1.5, 1.0), 0.001, torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, CDF x^1.5.
    assert abs(t.mean().item() - (0.001 + 0.999 * 0.6)) < 3e-3
    x = (t - 0.001) / 0.999
    assert abs((x <= 0.5).float().mean().item() - 0.5**1.5) < 3e-3


def test_flow_time_is_seeded():
    a = sample_time(8, generator=torch.Generator().manual_seed(3))
    b = sample_time(8, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_interpolation_runs_from_actions_at_t0_to_noise_at_t1_with_constant_velocity():
    a, eps = torch.randn(4, 16, 18), torch.randn(4, 16, 18)
    assert torch.equal(interpolate(a, eps, torch.zeros(4)), a)
    assert torch.equal(interpolate(a, eps, torch.ones(4)), eps)
    t1, t2 = torch.full((4,), 0.3), torch.full((4,), 0.7)
    slope = (interpolate(a, eps, t2) - interpolate(a, eps, t1)) / 0.4
    torch.testing.assert_close(slope, velocity_target(a, eps), rtol=1e-4, atol=1e-4)


def test_euler_with_the_true_velocity_recovers_the_actions():
    a, eps = torch.randn(3, 16, 18), torch.randn(3, 16, 18)
    out = euler_sample(lambda x, t: velocity_target(a, eps), eps, steps=10)
    torch.testing.assert_close(out, a, rtol=1e-5, atol=1e-5)


def test_loss_mask_drops_padded_steps():
    v, u = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    u[:, 2:] = 100.0
    mask = torch.tensor([[True, True, False, False]] * 2)
    assert flow_matching_loss(v, u, mask).item() == 1.0


class ToyVelocity(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 + 16, 128), nn.SiLU(), nn.Linear(128, 128), nn.SiLU(), nn.Linear(128, 2))

    def forward(self, x, t):
        return self.net(torch.cat([x, time_embedding(t, 16)], -1))


def test_sampler_reproduces_a_2d_gaussian_after_a_short_training_run():
    # 10 Euler steps keep the mean but shrink a unit-scale variance by ~20% even with the exact
    # velocity field (the last step crosses the stiff part near t = 0), so the covariance is
    # checked at 50 steps and the 10-step sampler only for the mean.
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    mean = torch.tensor([1.5, -0.5])
    cov = torch.tensor([[1.0, 0.6], [0.6, 0.8]])
    chol = torch.linalg.cholesky(cov)
    model = ToyVelocity()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 1200)
    for _ in range(1200):
        a = mean + torch.randn(256, 2, generator=g) @ chol.T
        eps, t = sample_noise(a.shape, g), sample_time(256, generator=g)
        loss = flow_matching_loss(model(interpolate(a, eps, t), t)[:, None], velocity_target(a, eps)[:, None])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        fast = euler_sample(model, sample_noise((8000, 2), g), steps=10)
        fine = euler_sample(model, sample_noise((8000, 2), g), steps=50)
    assert (fast.mean(0) - mean).abs().max() < 0.1
    assert (fine.mean(0) - mean).abs().max() < 0.1
    assert (torch.cov(fine.T) - cov).abs().max() < 0.12


def test_masked_mean_is_the_mean_of_the_selected_elements_and_zero_when_none_is():
    from retouch_rl.modules.masked_mean import masked_mean

    values = torch.arange(24.0).reshape(2, 4, 3).requires_grad_()
    mask = torch.tensor([[True, False, True, False], [False, False, False, True]])
    assert masked_mean(values, mask).item() == values[mask].mean().item()  # (B, H) broadcast over the last dim
    per_row = masked_mean(values.mean(-1), mask, dim=-1)
    assert torch.equal(per_row, torch.stack([values[b].mean(-1)[mask[b]].mean() for b in range(2)]))
    empty = masked_mean(values, torch.zeros(2, 4, dtype=torch.bool))
    empty.backward()
    assert empty.item() == 0.0 and values.grad is not None and not values.grad.any()
