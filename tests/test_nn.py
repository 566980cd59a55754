"""Plain-torch networks: KV-cache equivalence, masking, parameter groups, VAE."""

import math

import pytest
import torch

from d2t2.nn import CausalTransformer, GaussianVAE, TrajectoryTransformer, decay_param_groups

TOL = 1e-5


def _stepped(model: CausalTransformer, x: torch.Tensor, chunks: list[int], window):
    cache = model.new_cache(window=window)
    outs, start = [], 0
    for n in chunks:
        outs.append(model.step(x[:, start : start + n], cache))
        start += n
    return torch.cat(outs, dim=1), cache


@pytest.mark.parametrize("window", [None, 7])
def test_cached_steps_equal_full_recompute(window):
    torch.manual_seed(0)
    model = CausalTransformer(n_embd=16, n_layer=3, n_head=2).eval()
    chunks = [2, 1, 2, 1, 2, 1, 2, 1, 3, 1]  # (cond, state) then action, as the policy does
    x = torch.randn(3, sum(chunks), 16)
    stepped, cache = _stepped(model, x, chunks, window)
    full = model(x, window=window)
    torch.testing.assert_close(stepped, full, atol=TOL, rtol=0)
    if window is not None:  # the window slid: only window - 1 tokens are kept
        assert cache.cached == window - 1 and cache.length == sum(chunks)


def test_cache_reset_rows_equals_left_padding():
    """A row reset mid-stream sees only its new tokens, like a padded training window."""
    torch.manual_seed(1)
    model = CausalTransformer(n_embd=16, n_layer=2, n_head=2).eval()
    x = torch.randn(2, 8, 16)
    cache = model.new_cache(window=6)
    model.step(x[:, :5], cache)
    cache.reset_rows(torch.tensor([True, False]))
    out = model.step(x[:, 5:], cache)
    padding = torch.ones(2, 8, dtype=torch.bool)
    padding[0, :5] = False
    full = model(x, padding_mask=padding, window=6)
    torch.testing.assert_close(out, full[:, 5:], atol=TOL, rtol=0)


@pytest.mark.parametrize("n_layer", [0, 1, 3])
@pytest.mark.parametrize("padded", [False, True])
def test_query_subset_equals_full_forward_sliced(n_layer, padded):
    """forward(queries=s) (last block computes only those tokens) == forward()[:, s], values
    and gradients: the trajectory model's training path relies on it."""
    torch.manual_seed(4)
    model = CausalTransformer(n_embd=16, n_layer=n_layer, n_head=2).eval()
    x = torch.randn(3, 12, 16, requires_grad=True)
    mask = torch.ones(3, 12, dtype=torch.bool)
    if padded:
        mask[0, :5] = False
    states = slice(1, None, 3)
    full = model(x, padding_mask=mask, window=8)[:, states]
    part = model(x, padding_mask=mask, window=8, queries=states)
    torch.testing.assert_close(part, full, atol=TOL, rtol=0)
    weights = torch.randn_like(full)
    (g_full,) = torch.autograd.grad((full * weights).sum(), x)
    (g_part,) = torch.autograd.grad((part * weights).sum(), x)
    torch.testing.assert_close(g_part, g_full, atol=TOL, rtol=0)


def test_padding_is_invisible_and_finite():
    torch.manual_seed(2)
    model = CausalTransformer(n_embd=16, n_layer=2, n_head=2).eval()
    x = torch.randn(1, 6, 16)
    padded = torch.cat([torch.randn(1, 3, 16) * 100, x], dim=1)
    mask = torch.tensor([[False] * 3 + [True] * 6])
    out = model(padded, padding_mask=mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:, 3:], model(x), atol=TOL, rtol=0)


@pytest.mark.parametrize("discrete", [True, False])
def test_trajectory_observe_act_equals_forward_over_history(discrete):
    """The policy's incremental path (observe -> act per step) over an episode longer than the
    context equals forward over the whole episode with the same attention band."""
    torch.manual_seed(3)
    T, K, B = 7, 3, 2
    model = TrajectoryTransformer(
        obs_dim=4,
        action_dim=3,
        discrete_actions=discrete,
        cond_dim=2,
        use_actions=True,
        context_length=K,
        n_embd=16,
        n_layer=2,
        n_head=2,
        dropout=0.0,
        max_timestep=10,
    ).eval()
    obs, cond = torch.randn(B, T, 4), torch.randn(B, T, 2)
    actions = torch.randint(0, 3, (B, T)) if discrete else torch.randn(B, T, 3)
    timesteps = torch.arange(T).expand(B, T)
    full = model(obs, timesteps, actions=actions, cond=cond)  # (B, T, C)
    cache = model.new_cache()
    for t in range(T):
        h = model.observe(cache, obs[:, t], timesteps[:, t], cond[:, t])
        torch.testing.assert_close(h, full[:, t], atol=TOL, rtol=0)
        model.append_action(cache, actions[:, t], timesteps[:, t])
    # Before the window fills, the cache also equals DT's recompute of the last K steps.
    recompute = model(obs[:, :K], timesteps[:, :K], actions=actions[:, :K], cond=cond[:, :K])
    torch.testing.assert_close(recompute, full[:, :K], atol=TOL, rtol=0)


def test_one_layer_cache_equals_dt_window_recompute_after_sliding():
    """With one layer, cached keys/values depend on their own token only, so the rolling cache
    reproduces DT's 'recompute the last K steps' exactly, also once the window slides."""
    torch.manual_seed(7)
    T, K = 6, 3
    model = TrajectoryTransformer(4, 3, True, 1, True, K, 16, 1, 2, 0.0, 10).eval()
    obs, cond = torch.randn(1, T, 4), torch.randn(1, T, 1)
    actions, ts = torch.randint(0, 3, (1, T)), torch.arange(T)[None]
    cache = model.new_cache()
    for t in range(T):
        h = model.observe(cache, obs[:, t], ts[:, t], cond[:, t])
        lo = max(0, t - K + 1)
        window = model(
            obs[:, lo : t + 1],
            ts[:, lo : t + 1],
            actions=actions[:, lo : t + 1],
            cond=cond[:, lo : t + 1],
        )
        torch.testing.assert_close(h, window[:, -1], atol=TOL, rtol=0)
        model.append_action(cache, actions[:, t], ts[:, t])


def test_state_token_does_not_see_its_own_action():
    torch.manual_seed(4)
    model = TrajectoryTransformer(4, 3, True, 1, True, 4, 16, 2, 2, 0.0, 10).eval()
    obs, cond = torch.randn(1, 4, 4), torch.randn(1, 4, 1)
    ts = torch.arange(4)[None]
    a = torch.tensor([[0, 1, 2, 0]])
    b = a.clone()
    b[0, -1] = 2
    h_a = model(obs, ts, actions=a, cond=cond)
    h_b = model(obs, ts, actions=b, cond=cond)
    torch.testing.assert_close(h_a, h_b, atol=0, rtol=0)


def test_param_groups_decay_only_matrices():
    model = TrajectoryTransformer(4, 3, True, 1, True, 4, 16, 2, 2, 0.0, 10)
    decay, no_decay = decay_param_groups(model, 0.1)
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert all(p.dim() >= 2 for p in decay["params"])
    assert all(p.dim() < 2 for p in no_decay["params"])
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(model.parameters()))


def test_residual_projections_have_scaled_init():
    torch.manual_seed(5)
    model = CausalTransformer(n_embd=32, n_layer=8, n_head=2)
    std = model.blocks[0].attn.c_proj.weight.std().item()
    assert std == pytest.approx(0.02 / math.sqrt(16), rel=0.15)


def test_vae_elbo_terms_and_encode():
    torch.manual_seed(6)
    vae = GaussianVAE(data_dim=3, latent_dim=2, hidden_dim=16)
    g = torch.randn(5, 3)
    log_lik, kl = vae.elbo_terms(g)
    assert log_lik.shape == kl.shape == (5,)
    assert (kl >= 0).all()
    torch.testing.assert_close(vae.encode(g), vae.posterior(g)[0])
    assert vae.encode(g, sample=True).shape == (5, 2)
