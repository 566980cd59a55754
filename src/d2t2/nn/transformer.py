"""Causal transformer (nanoGPT style) with an incremental key/value cache.

Two models live here:

* :class:`CausalTransformer` - pre-LayerNorm blocks over a token sequence ``(B, L, C)``.
  ``forward`` is the training path; ``step`` appends tokens to a :class:`KVCache` (evaluation).
* :class:`TrajectoryTransformer` - :class:`~d2t2.nn.embeddings.StepEmbedding` (per-step tokens
  ``(cond, state, action)``, DT's ``(R, s, a)``) in front of a :class:`CausalTransformer`; it
  returns the hidden state at every *state* token, from which the stages predict ``a_t`` (policy)
  or ``G_t`` (guidance model, eq. 5).

Positions. There is no positional-index embedding: the absolute position of a step is its
*timestep* embedding (DT's design). A token's key/value therefore never depends on where it sits
in the context, which is what makes a rolling cache possible.

Sliding window. ``window`` (in tokens) bands the attention: a query at position ``p`` sees keys
in ``(p - window, p]``. A rolling :class:`KVCache` that keeps the last ``window - 1`` tokens'
keys/values of every layer gives *exactly* (up to float rounding) ``forward`` over the whole
token history with the same band: this is what ``tests/test_nn.py`` checks, also after the
window has slid. :class:`TrajectoryTransformer` sets the band so that the state token of step t
sees exactly the tokens of steps ``t-K+1 .. t`` (``window = (K-1) * tokens_per_step +
state_index + 1``); inside a training window of ``K`` steps the band then cuts nothing that
reaches a state token, so training sees an ordinary causal mask.

What the cache does *not* reproduce. Decision Transformer's evaluation recomputes the last
``K`` steps from scratch every step: the oldest step of that window then attends to nothing
before it. With a rolling cache the keys/values of layers >= 2 were computed when those tokens
could still see older tokens, so once ``t >= K`` the two differ when ``n_layer > 1`` (the
receptive field of the cached model is ``n_layer`` windows deep, as in sliding-window attention
of Mistral / Transformer-XL). Before the window fills (``t < K``), and for ``n_layer == 1`` at
every step, both are identical (tested). Callers that
need DT's exact semantics recompute the window with ``forward`` (cheap for small ``K``, and
batched over environments: the evaluation engine's default ``"window"`` mode for deeper
models, :mod:`d2t2.actors.modes`); callers that want O(window) per step use the cache.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from d2t2.nn.embeddings import StepEmbedding


def init_weights(module: nn.Module) -> None:
    """GPT-2 init: N(0, 0.02) for linear and embedding weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)


def decay_param_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW parameter groups: decay on tensors with >= 2 dims (matmul and embedding weights),
    none on biases and LayerNorm gains (nanoGPT's rule). Frozen parameters are left out."""
    params = [p for p in module.parameters() if p.requires_grad]
    return [
        {"params": [p for p in params if p.dim() >= 2], "weight_decay": weight_decay},
        {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0},
    ]


@dataclass
class KVCache:
    """Keys/values of past tokens for every layer, for :meth:`CausalTransformer.step`.

    ``keys[l]`` / ``values[l]``: (B, n_head, L_cached, head_dim). ``valid``: (B, L_cached), False
    for entries a row must no longer see (its episode ended: :meth:`reset_rows`). ``length``:
    tokens appended so far (absolute position of the next token). ``window``: None keeps every
    token, otherwise only the last ``window - 1`` (all a new query can reach) are kept.
    """

    n_layer: int
    window: int | None = None
    keys: list[torch.Tensor | None] = field(default_factory=list)
    values: list[torch.Tensor | None] = field(default_factory=list)
    valid: torch.Tensor | None = None
    length: int = 0

    def __post_init__(self) -> None:
        if not self.keys:
            self.keys = [None] * self.n_layer
            self.values = [None] * self.n_layer

    @property
    def cached(self) -> int:
        return 0 if self.valid is None else self.valid.shape[1]

    def reset_rows(self, rows: torch.Tensor) -> None:
        """Forget the history of the rows where ``rows`` (B,) is True: their next tokens start a
        new episode (exactly like a left-padded training window)."""
        if self.valid is not None:
            self.valid = self.valid & ~rows.to(self.valid.device)[:, None]


class CausalSelfAttention(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float) -> None:
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"n_embd={n_embd} must be a multiple of n_head={n_head}")
        self.n_head = n_head
        self.dropout = dropout
        self.c_attn = nn.Linear(n_embd, 3 * n_embd)
        self.c_proj = nn.Linear(n_embd, n_embd)
        self.resid_dropout = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        attn_mask: torch.Tensor | None,
        past: tuple[torch.Tensor, torch.Tensor] | None = None,
        queries: slice | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """``attn_mask``: bool (B, 1, Lq, L_past + L), True = may attend; None = plain causal.
        ``queries``: only these token positions of x query (keys/values still come from every
        token); the output is then (B, Lq, C) and ``attn_mask`` must have those rows only."""
        B, L, C = x.shape
        if queries is None:
            q, k, v = self.c_attn(x).split(C, dim=2)
        else:  # the same projection, split by rows of the weight: q only where needed
            w, b = self.c_attn.weight, self.c_attn.bias
            q = F.linear(x[:, queries], w[:C], b[:C])
            k, v = F.linear(x, w[C:], b[C:]).split(C, dim=2)
        Lq = q.shape[1]
        q = q.view(B, Lq, self.n_head, C // self.n_head).transpose(1, 2)
        k, v = (t.view(B, L, self.n_head, C // self.n_head).transpose(1, 2) for t in (k, v))
        # (B, nh, L, hs)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)  # (B, nh, L_past + L, hs)
            v = torch.cat([past[1], v], dim=2)
        y = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=attn_mask is None,
        )  # (B, nh, Lq, hs)
        y = y.transpose(1, 2).contiguous().view(B, Lq, C)  # (B, Lq, C)
        return self.resid_dropout(self.c_proj(y)), (k, v)


class Block(nn.Module):
    """Pre-LayerNorm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, n_embd: int, n_head: int, dropout: float) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(n_embd)
        self.attn = CausalSelfAttention(n_embd, n_head, dropout)
        self.ln_2 = nn.LayerNorm(n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(n_embd, 4 * n_embd), nn.GELU(), nn.Linear(4 * n_embd, n_embd)
        )
        self.mlp[-1].is_residual_proj = True  # scaled init, see CausalTransformer
        self.attn.c_proj.is_residual_proj = True
        self.mlp_dropout = nn.Dropout(dropout)

    def forward(self, x, attn_mask, past=None, queries=None):
        """``queries`` (a slice of token positions): compute outputs only there (see
        :meth:`CausalSelfAttention.forward`); returns (B, Lq, C)."""
        a, kv = self.attn(self.ln_1(x), attn_mask, past, queries)
        if queries is not None:
            x = x[:, queries]
        x = x + a
        x = x + self.mlp_dropout(self.mlp(self.ln_2(x)))
        return x, kv


def band_mask(
    query_pos: torch.Tensor,
    key_pos: torch.Tensor,
    window: int | None,
    key_valid: torch.Tensor | None,
) -> torch.Tensor:
    """Bool attention mask (B or 1, 1, Lq, Lk): key ``j`` visible from query ``i`` iff
    ``pos_i - window < pos_j <= pos_i`` and key ``j`` is valid. A query always sees itself, so a
    padded query (whose keys are all padding) gets a finite, ignored output instead of NaN."""
    q = query_pos[:, None]
    k = key_pos[None, :]
    allowed = k <= q
    if window is not None:
        allowed = allowed & (k > q - window)
    allowed = allowed[None, None]  # (1, 1, Lq, Lk)
    if key_valid is not None:
        allowed = allowed & key_valid[:, None, None, :]
    return allowed | (k == q)[None, None]


class CausalTransformer(nn.Module):
    """Stack of pre-LN blocks and a final LayerNorm over tokens (B, L, n_embd)."""

    def __init__(self, n_embd: int, n_layer: int, n_head: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.n_layer = n_layer
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(n_embd, n_head, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(n_embd)
        self.apply(init_weights)
        # GPT-2: residual projections scaled by 1/sqrt(2 * n_layer), so the residual stream's
        # variance does not grow with depth (two residual adds per block).
        for m in self.modules():
            if getattr(m, "is_residual_proj", False):
                nn.init.normal_(m.weight, mean=0.0, std=0.02 / math.sqrt(2 * n_layer))

    def param_groups(self, weight_decay: float) -> list[dict]:
        return decay_param_groups(self, weight_decay)

    def forward(
        self,
        x: torch.Tensor,
        padding_mask: torch.Tensor | None = None,
        window: int | None = None,
        queries: slice | None = None,
    ) -> torch.Tensor:
        """x: (B, L, C); padding_mask: bool (B, L), True on real tokens; window: band in tokens.
        Returns (B, L, C), or (B, Lq, C) = ``forward(x, ...)[:, queries]`` when ``queries`` (a
        slice of token positions) is given: the last block then computes its queries,
        attention output, MLP and the final LayerNorm only there (its keys/values, and every
        earlier block, still cover all tokens), which saves ~2/3 of the last block's work
        when one token in three is needed (the trajectory model's state tokens)."""
        L = x.shape[1]
        if padding_mask is None and (window is None or window >= L) and queries is None:
            mask = None  # plain causal: SDPA's fused is_causal path
        else:
            pos = torch.arange(L, device=x.device)
            mask = band_mask(pos, pos, window, padding_mask)
        x = self.drop(x)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            if queries is not None and i == last:
                x, _ = block(x, mask[:, :, queries], queries=queries)
            else:
                x, _ = block(x, mask)
        if queries is not None and not self.blocks:
            x = x[:, queries]
        return self.ln_f(x)

    def new_cache(self, window: int | None = None) -> KVCache:
        return KVCache(n_layer=self.n_layer, window=window)

    @torch.no_grad()
    def step(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Append tokens x (B, n, C) after the cached ones; returns their outputs (B, n, C).

        Equal to ``forward(all tokens so far, padding_mask, window=cache.window)[:, -n:]``.
        """
        B, n, _ = x.shape
        past = cache.cached
        key_pos = torch.arange(cache.length - past, cache.length + n, device=x.device)
        query_pos = key_pos[past:]
        new_valid = torch.ones(B, n, dtype=torch.bool, device=x.device)
        valid = new_valid if cache.valid is None else torch.cat([cache.valid, new_valid], dim=1)
        mask = band_mask(query_pos, key_pos, cache.window, valid)  # (B, 1, n, past + n)
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            layer_past = None if cache.keys[i] is None else (cache.keys[i], cache.values[i])
            x, (k, v) = block(x, mask, layer_past)
            cache.keys[i], cache.values[i] = k, v
        cache.valid = valid
        cache.length += n
        if cache.window is not None and cache.cached > cache.window - 1:
            # Only the last window - 1 tokens are reachable by the next query.
            keep = cache.window - 1
            cache.keys = [k[:, :, -keep:] for k in cache.keys]
            cache.values = [v[:, :, -keep:] for v in cache.values]
            cache.valid = cache.valid[:, -keep:]
        return self.ln_f(x)


class TrajectoryTransformer(nn.Module):
    """Per-step tokens ``(cond, state, action)`` -> causal transformer -> state-token states.

    The state token of step t sees cond_{<=t}, s_{<=t}, a_{<t}: the policy predicts a_t from it
    (DT's ``(R, s, a)`` order; eq. 6 writes the guidance after the state, which gives the
    prediction the same information). ``cond_dim=0`` drops the conditioning token (BC),
    ``use_actions=False`` drops the action token (the guidance model g_zeta(s_{t-k:t}), eq. 5).

    ``context_length`` K (steps) sets the attention band used by both ``forward`` and the
    incremental path: a state token sees the K steps ending at its own (module docstring).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete_actions: bool,
        cond_dim: int,
        use_actions: bool,
        context_length: int,
        n_embd: int,
        n_layer: int,
        n_head: int,
        dropout: float,
        max_timestep: int,
    ) -> None:
        super().__init__()
        self.embed = StepEmbedding(
            obs_dim, action_dim, discrete_actions, cond_dim, use_actions, n_embd, max_timestep
        )
        self.embed.apply(init_weights)
        self.transformer = CausalTransformer(n_embd, n_layer, n_head, dropout)
        n = self.embed.tokens_per_step
        self.window = (context_length - 1) * n + self.embed.state_index + 1

    def forward(
        self,
        observations: torch.Tensor,
        timesteps: torch.Tensor,
        mask: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """observations (B, K, obs_dim) normalised; timesteps (B, K); mask bool (B, K);
        actions (B, K) or (B, K, act_dim); cond (B, K, cond_dim). Returns (B, K, C)."""
        tokens = self.embed(observations, timesteps, actions, cond)  # (B, K * n, C)
        n = self.embed.tokens_per_step
        padding = None if mask is None else mask.repeat_interleave(n, dim=1)  # (B, K * n)
        states = slice(self.embed.state_index, None, n)  # the state token of every step
        return self.transformer(tokens, padding, window=self.window, queries=states)  # (B, K, C)

    def new_cache(self) -> KVCache:
        return self.transformer.new_cache(window=self.window)

    @torch.no_grad()
    def observe(
        self,
        cache: KVCache,
        observations: torch.Tensor,
        timesteps: torch.Tensor,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Append step t's (cond_t, s_t) tokens; returns the state token's output (B, C).
        observations (B, obs_dim) normalised, timesteps (B,), cond (B, cond_dim)."""
        tokens = self.embed.observe_tokens(observations, timesteps, cond)  # (B, n_pre, C)
        return self.transformer.step(tokens, cache)[:, -1]

    @torch.no_grad()
    def append_action(self, cache: KVCache, actions: torch.Tensor, timesteps: torch.Tensor) -> None:
        """Append a_t's token once the action is chosen. actions (B,) or (B, act_dim)."""
        if self.embed.use_actions:
            self.transformer.step(self.embed.action_token(actions, timesteps), cache)
