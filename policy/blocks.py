"""The transformer block all three towers share (CLIP vision, CLIP text, GPT-2 decoder).

Pre-LayerNorm attention + MLP, as both CLIP and GPT-2 are. Parameter names mirror
Hugging Face's CLIP layers so real weights load by renaming; GPT-2's fused c_attn is split
into q/k/v on load. Adapters reach the block only through `adapter` (AdapterWeights), at
the sites `<site>.q`, `.v` (parallel), `.attn_out`, `.ffn_out` (sequential), `.attn` (prefix).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def quick_gelu(x: torch.Tensor) -> torch.Tensor:  # CLIP's activation
    return x * torch.sigmoid(1.702 * x)


def gelu_new(x: torch.Tensor) -> torch.Tensor:  # GPT-2's tanh approximation
    # = 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))), as one kernel instead of seven
    return F.gelu(x, approximate="tanh")


ACTIVATIONS = {"quick_gelu": quick_gelu, "gelu_new": gelu_new}


def bmm_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """x (G, N, in); w (out, in) shared or (G, out, in) per group; b (out,) or (G, out).

    A per-group weight may instead be an object with `segment_linear(x, b)` (the adapter
    pool's runs of rows that share one adapter slice), which then computes the product."""
    if w.dim() == 2:
        return torch.nn.functional.linear(x, w, b)
    segmented = getattr(w, "segment_linear", None)  # per-row weights as runs of one pool slice
    if segmented is not None:
        return segmented(x, b)
    y = torch.matmul(x, w.transpose(1, 2))
    return y if b is None else y + b[:, None, :]


def weights_key(params: list[tuple[dict, str]]) -> list[tuple]:
    """What tells that weights are still the ones an inference form was built from: each
    (module's parameter dict, name)'s current tensor, its storage and in-place version (an
    optimiser step or a load bumps the version; `.data =` and a dtype cast move the storage;
    a load with assign=True puts another tensor there). Checked on every gradient-free
    forward, so read straight from the dicts: the serving step runs it for a dozen blocks."""
    return [(id(t), t.data_ptr(), t._version) for t in (d[name] for d, name in params)]


def params_of(*modules: nn.Module) -> list[tuple[dict, str]]:
    """(parameter dict, name) of each module's weight and bias, for weights_key."""
    return [(m._parameters, name) for m in modules for name in ("weight", "bias")]


class FrozenLinear:
    """y = x W^T + b for gradient-free forwards, with W kept in the layout fastest for its dtype.

    float32 GEMMs on CPU run faster with W stored transposed, (in, out) contiguous, through
    addmm than through F.linear on the (out, in) weight; bfloat16 (oneDNN) is as fast or
    faster untransposed, so it keeps (out, in)."""

    __slots__ = ("weight", "bias", "transposed")

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, transposed: bool | None = None):
        self.transposed = weight.dtype == torch.float32 if transposed is None else transposed
        self.weight = weight.t().contiguous() if self.transposed else weight.contiguous()
        self.bias = bias

    @classmethod
    def stored(cls, weight: torch.Tensor, bias: torch.Tensor | None, transposed: bool) -> "FrozenLinear":
        """One whose weight is given as stored ((in, out) if transposed), not copied or laid out again."""
        linear = cls.__new__(cls)
        linear.weight, linear.bias, linear.transposed = weight, bias, transposed
        return linear

    @property
    def dense(self) -> torch.Tensor:
        """The weight as (out, in), whatever the stored layout (a view)."""
        return self.weight.t() if self.transposed else self.weight

    def with_weight(self, weight: torch.Tensor) -> "FrozenLinear":
        """Same bias and layout, another (out, in) weight (e.g. with an adapter's delta merged in)."""
        return FrozenLinear(weight, self.bias, self.transposed)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if not self.transposed:
            return F.linear(x, self.weight, self.bias)
        x2 = x.reshape(-1, x.shape[-1])
        y = x2 @ self.weight if self.bias is None else torch.addmm(self.bias, x2, self.weight)
        return y.view(*x.shape[:-1], y.shape[-1])


class Attention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float, site: str):
        super().__init__()
        self.heads, self.site, self.dropout = heads, site, dropout
        self.q_proj = nn.Linear(width, width)
        self.k_proj = nn.Linear(width, width)
        self.v_proj = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, width)
        self._qkv: tuple | None = None  # (fused q/k/v, out projection, params, key) for inference, see fuse_qkv

    # -- inference: one (3C, C) projection instead of three --------------------------------
    @torch.no_grad()
    def fuse_qkv(self) -> None:
        """Keep q/k/v weights concatenated for gradient-free forwards (serving).

        Used only while autograd is off and the projections are unchanged since (see
        weights_key), so training never sees a stale copy."""
        mods = (self.q_proj, self.k_proj, self.v_proj)
        qkv = FrozenLinear(torch.cat([m.weight for m in mods]), torch.cat([m.bias for m in mods]))
        params = params_of(*mods, self.out_proj)
        self._qkv = (qkv, FrozenLinear(self.out_proj.weight, self.out_proj.bias), params, weights_key(params))

    def _fused(self) -> tuple | None:
        fused = self._qkv
        if fused is None or torch.is_grad_enabled() or weights_key(fused[2]) != fused[3]:
            return None
        return fused

    def forward(self, x: torch.Tensor, causal: bool, adapter=None, queries: int | None = None) -> torch.Tensor:
        """x (B, N, C) -> (B, N, C); with `queries` = n, only the first n positions' outputs
        (every position still serves as key and value)."""
        B, N, C = x.shape
        fused = self._fused()
        if fused is not None:
            merged = adapter.merged_qkv(self.site, fused[0]) if adapter is not None else None
            if merged is not None:  # the adapter's parallel deltas (LoRA) already in the weight
                qkv = merged(x)
            else:
                qkv = fused[0](x)  # (B, N, 3C)
                if adapter is not None:
                    qkv = adapter.parallel_qkv(self.site, x, qkv)
            q, k, v = qkv.split(C, dim=-1)
        else:
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
            if adapter is not None:
                dq, dv = adapter.parallel(f"{self.site}.q", x), adapter.parallel(f"{self.site}.v", x)
                q = q if dq is None else q + dq
                v = v if dv is None else v + dv
        mask = None
        if adapter is not None:
            prefix = adapter.prefix(f"{self.site}.attn", B)
            if prefix is not None:
                kv, keep = prefix  # (B, P, 2C), (B, P) or None
                pk, pv = kv.to(x.dtype).split(C, dim=-1)
                k, v = torch.cat([pk, k], dim=1), torch.cat([pv, v], dim=1)
                mask = self._prefix_mask(B, N, kv.shape[1], keep, causal, x.device, queries)
        if queries is not None:
            if causal:
                raise ValueError("queries= is for non-causal attention (a class token)")
            q = q[:, :queries]
        q, k, v = (t.view(B, t.shape[1], self.heads, C // self.heads).transpose(1, 2) for t in (q, k, v))  # (B, nh, N, hs)
        p = self.dropout if self.training else 0.0
        if mask is None:
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=causal)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        y = y.transpose(1, 2).reshape(B, q.shape[2], C)
        return self.out_proj(y) if fused is None else fused[1](y)

    @staticmethod
    def _prefix_mask(B, N, P, keep, causal, device, queries=None) -> torch.Tensor:
        """(B, 1, Q, P + N) bool: prefix columns visible where kept, the rest causal or full."""
        Q = N if queries is None else queries
        own = torch.ones(Q, N, dtype=torch.bool, device=device)
        if causal:
            own = own.tril()
        pre = torch.ones(B, Q, P, dtype=torch.bool, device=device) if keep is None else keep[:, None, :].expand(B, Q, P)
        return torch.cat([pre, own.expand(B, Q, N)], dim=-1)[:, None]


class Block(nn.Module):
    def __init__(self, width: int, heads: int, mlp_width: int, act: str, dropout: float, site: str):
        super().__init__()
        self.site = site
        self.layer_norm1 = nn.LayerNorm(width, eps=1e-5)
        self.self_attn = Attention(width, heads, dropout, site)
        self.layer_norm2 = nn.LayerNorm(width, eps=1e-5)
        self.fc1 = nn.Linear(width, mlp_width)
        self.fc2 = nn.Linear(mlp_width, width)
        self.act = ACTIVATIONS[act]
        self.act_name = act
        self.drop = nn.Dropout(dropout)
        self._mlp: tuple | None = None  # inference form of the feed-forward, see prepare_inference

    # -- inference (serving): fused q/k/v, one-kernel activation, no module dispatch ---------
    @torch.no_grad()
    def prepare_inference(self) -> None:
        """Keep gradient-free forwards' weights in a faster form (what tail-serve calls on its
        frozen base): q/k/v concatenated, and for quick_gelu the 1.702 folded into fc1 and
        fc2, so x * sigmoid(1.702 x) becomes silu(1.702 x) / 1.702, one kernel instead of
        three. Used only while autograd is off, in eval mode, and while the weights are the
        ones prepared (weights_key); otherwise the plain path."""
        self.self_attn.fuse_qkv()
        w1, b1, w2 = self.fc1.weight, self.fc1.bias, self.fc2.weight
        if self.act_name == "quick_gelu":
            k = 1.702
            w1, b1, w2 = ((w1.float() * k).to(w1.dtype), (b1.float() * k).to(b1.dtype), (w2.float() / k).to(w2.dtype))
            act = F.silu
        else:
            act = self.act
        params = params_of(self.fc1, self.fc2)
        self._mlp = (FrozenLinear(w1, b1), FrozenLinear(w2, self.fc2.bias), act, params, weights_key(params))

    def _fast(self) -> tuple | None:
        fast = self._mlp
        if fast is None or self.training or torch.is_grad_enabled() or weights_key(fast[3]) != fast[4]:
            return None
        return fast

    def forward(self, x: torch.Tensor, causal: bool, adapter=None, queries: int | None = None) -> torch.Tensor:
        """queries = n: only the first n positions' outputs (B, n, C), e.g. a last block whose
        class token alone is read; the same numbers for those positions."""
        fast = self._fast()
        if fast is not None:
            return self._forward_inference(x, causal, adapter, queries, fast)
        y = self.self_attn(self.layer_norm1(x), causal, adapter, queries)
        if queries is not None:
            x = x[:, :queries]
        if adapter is not None:
            y = adapter.sequential(f"{self.site}.attn_out", y)
        x = x + self.drop(y)
        y = self.fc2(self.act(self.fc1(self.layer_norm2(x))))
        if adapter is not None:
            y = adapter.sequential(f"{self.site}.ffn_out", y)
        return x + self.drop(y)

    def _forward_inference(self, x, causal, adapter, queries, fast) -> torch.Tensor:
        ln1, ln2 = self.layer_norm1, self.layer_norm2
        y = self.self_attn(F.layer_norm(x, ln1.normalized_shape, ln1.weight, ln1.bias, ln1.eps), causal, adapter, queries)
        if queries is not None:
            x = x[:, :queries]
        if adapter is not None:
            y = adapter.sequential(f"{self.site}.attn_out", y)
        x = x + y
        fc1, fc2, act = fast[:3]
        y = fc2(act(fc1(F.layer_norm(x, ln2.normalized_shape, ln2.weight, ln2.bias, ln2.eps))))
        if adapter is not None:
            y = adapter.sequential(f"{self.site}.ffn_out", y)
        return x + y
