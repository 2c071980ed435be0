"""Tiny models and batches for unit tests of the policy and adapters."""
import torch

from policy.config import PolicyConfig
from policy.model import TAILPolicy

TINY = dict(image_size=32, patch_size=8, vision_width=32, vision_layers=2, vision_heads=4,
            vocab_size=514, text_context=16, text_width=32, text_layers=2, text_heads=4, embed_dim=16,
            n_embd=32, n_layer=2, n_head=4, context=8, state_width=8, film_hidden=8, head_hidden=16)


def tiny_model(seed: int = 0, **overrides) -> TAILPolicy:
    torch.manual_seed(seed)
    return TAILPolicy(PolicyConfig(**{**TINY, **overrides})).eval()


def tiny_batch(model: TAILPolicy, B: int = 3, T: int = 4, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    instructions = ["put the black bowl on the plate", "open the top drawer of the cabinet", "turn on the stove"]
    return {"images": torch.rand(B, T, 2, 3, cfg.image_size, cfg.image_size, generator=g),
            "state": torch.randn(B, T, cfg.state_dim, generator=g),
            "token_ids": model.tokenize([instructions[i % 3] for i in range(B)]),
            "actions": torch.rand(B, T, cfg.action_dim, generator=g) * 2 - 1}
