import pytest
import torch

from adapters import AdapterConfig, AdapterSet, AdapterWeights, stack_adapters
from adapters.merge import merge_lora
from trainer.methods import adapter_parameters
from tests.policy_fixtures import tiny_batch, tiny_model

METHODS = ["lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck", "fpf"]


def _perturbed(model, method, seed):
    torch.manual_seed(seed)
    aset = AdapterSet(model, AdapterConfig.from_method(method))
    with torch.no_grad():
        for p in aset.trainable_parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return aset


def test_zero_initialised_lora_is_bit_identical():
    m = tiny_model()
    b = tiny_batch(m)
    aset = AdapterSet(m, AdapterConfig.from_method("lora"))
    with torch.no_grad():
        base, adapted = m(b), m(b, adapter=aset.weights())
    assert torch.equal(base.means, adapted.means)
    assert torch.equal(base.scales, adapted.scales)
    assert torch.equal(base.logits, adapted.logits)


@pytest.mark.parametrize("method", ["bottleneck", "roboadapter"])
def test_fresh_sequential_adapters_start_as_identity(method):
    m = tiny_model()
    b = tiny_batch(m)
    with torch.no_grad():
        assert torch.equal(m(b).means, m(b, adapter=AdapterSet(m, AdapterConfig.from_method(method)).weights()).means)


@pytest.mark.parametrize("method", METHODS)
def test_one_step_changes_only_adapter_fusion_and_head(method):
    m = tiny_model()
    b = tiny_batch(m)
    base_before = {k: v.clone() for k, v in m.state_dict().items()}
    aset = _perturbed(m, method, 0)
    params = adapter_parameters(m, aset)
    before = {k: v.detach().clone() for k, v in aset.named_tensors().items()}
    opt = torch.optim.AdamW(params, lr=1e-2)
    m.train()
    loss = m.loss(m(b, adapter=aset.weights()), b["actions"])
    loss.backward()
    opt.step()
    for k, v in m.state_dict().items():
        assert torch.equal(v, base_before[k]), f"base tensor {k} changed"
    changed = {k for k, v in aset.named_tensors().items() if not torch.equal(v.detach(), before[k])}
    assert any(k.startswith("head.") for k in changed) and any(k.startswith("fusion.") for k in changed)
    if method != "fpf":
        assert any(not k.startswith(("head.", "fusion.")) for k in changed)
    assert all(not k.endswith("lora.scale") for k in changed)


def test_decoder_gets_twice_the_rank_and_roboadapter_layers():
    m = tiny_model(vision_layers=12, text_layers=2, n_layer=6)
    names = AdapterSet(m, AdapterConfig.from_method("lora+roboadapter")).named_tensors()
    assert names["vision.0.q.lora.A"].shape[1] == 8
    assert names["decoder.0.q.lora.A"].shape[1] == 16
    robo_vision = sorted({int(k.split(".")[1]) for k in names if k.startswith("vision.") and ".roboadapter." in k})
    robo_decoder = sorted({int(k.split(".")[1]) for k in names if k.startswith("decoder.") and ".roboadapter." in k})
    assert robo_vision == [0, 1, 5, 6, 10, 11] and robo_decoder == [0, 1, 5]
    assert names["decoder.0.ffn_out.roboadapter.down_w"].shape[0] == 128


def test_mixed_batch_equals_one_by_one():
    """Different adapters (and kinds, and the base) in one forward == each alone, <= 1e-5."""
    m = tiny_model()
    sets = [_perturbed(m, meth, i) for i, meth in enumerate(METHODS)]
    weights = [s.weights() for s in sets] + [None]
    B = len(weights)
    b = tiny_batch(m, B=B, T=3)
    with torch.no_grad():
        mixed = m(b, adapter=stack_adapters(m, weights))
        for i, w in enumerate(weights):
            one = m({k: v[i:i + 1] for k, v in b.items()}, adapter=w)
            for field in ("means", "scales", "logits"):
                assert (getattr(mixed, field)[i:i + 1] - getattr(one, field)).abs().max() <= 1e-5, (METHODS + ["base"])[i]


def test_mixed_ranks_and_prefix_lengths_pad_exactly():
    from adapters.lora import LoRAConfig
    from adapters.prefix import PrefixConfig
    m = tiny_model()
    a = _perturbed(m, "lora+prefix", 0)
    torch.manual_seed(5)
    c = AdapterSet(m, AdapterConfig(kinds=("lora", "prefix"), lora=LoRAConfig(r=2, alpha=4), prefix=PrefixConfig(n_tokens=5, rank=3)))
    with torch.no_grad():
        for p in c.trainable_parameters():
            p.add_(torch.randn_like(p) * 0.05)
    b = tiny_batch(m, B=2, T=2)
    with torch.no_grad():
        mixed = m(b, adapter=stack_adapters(m, [a.weights(), c.weights()]))
        for i, s in enumerate((a, c)):
            one = m({k: v[i:i + 1] for k, v in b.items()}, adapter=s.weights())
            assert (mixed.means[i:i + 1] - one.means).abs().max() <= 1e-5


def test_step_encoding_with_batched_adapters():
    m = tiny_model()
    ws = [_perturbed(m, "lora+bottleneck", 1).weights(), None]
    b = tiny_batch(m, B=2, T=1)
    with torch.no_grad():
        stacked = stack_adapters(m, ws)
        task = m.encode_task(b["token_ids"], stacked)
        tok = m.encode_step(b["images"][:, 0], b["state"][:, 0], task, stacked)
        for i, w in enumerate(ws):
            t1 = m.encode_task(b["token_ids"][i:i + 1], w)
            one = m.encode_step(b["images"][i:i + 1, 0], b["state"][i:i + 1, 0], t1, w)
            assert (tok[i:i + 1] - one).abs().max() <= 1e-5


def test_merged_lora_equals_applied_lora():
    m = tiny_model()
    aset = _perturbed(m, "lora", 3)
    b = tiny_batch(m)
    w = AdapterWeights.from_tensors({k: v for k, v in aset.named_tensors().items() if not k.startswith(("fusion.", "head."))})
    with torch.no_grad():
        applied = m(b, adapter=w).means
        assert merge_lora(m, w) == 2 * (2 + 2 + 2)
        merged = m(b).means
    assert (applied - merged).abs().max() < 1e-5


def test_config_validation():
    with pytest.raises(ValueError, match="unknown adapter kind"):
        AdapterConfig.from_method("lora+dora")
    with pytest.raises(ValueError, match="repeat"):
        AdapterConfig.from_method("lora+lora")
    cfg = AdapterConfig.from_method("prefix+bottleneck")
    assert AdapterConfig.from_dict(cfg.to_dict()) == cfg


def test_pool_slots_assigned_later_equal_a_fresh_stack():
    """Adapters written into free or released slots of a built pool (another kind in the slot
    before, a smaller rank padded, a layout kept from an earlier pool) give each row exactly
    what stacking them afresh gives, on the serving path (inference form, fused q/v LoRA),
    and the slots hold what a fresh stack holds (zeros for the kinds an adapter lacks)."""
    from adapters.lora import LoRAConfig
    from adapters.pool import AdapterPool
    from policy.blocks import Block

    m = tiny_model().eval()
    for mod in m.modules():
        if isinstance(mod, Block):
            mod.prepare_inference()
    w = {meth: _perturbed(m, meth, i).weights() for i, meth in enumerate(METHODS)}
    torch.manual_seed(9)
    small = AdapterSet(m, AdapterConfig(kinds=("lora",), lora=LoRAConfig(r=2, alpha=4)))
    with torch.no_grad():
        for p in small.trainable_parameters():
            p.add_(torch.randn_like(p) * 0.05)
    w["small"] = small.weights()
    first = AdapterPool(m, {"lora+prefix+bottleneck": w["lora+prefix+bottleneck"]})
    pool = AdapterPool(m, {"prefix": w["prefix"], "lora": w["lora"]}, free_slots=2, layout=first.layout_of())
    assert pool.assign("bottleneck", w["bottleneck"]) and pool.assign("small", w["small"])
    assert not pool.has_free_slot() and not pool.assign("roboadapter", w["roboadapter"])
    pool.release("prefix")                       # its slot (prefix tensors in it) goes to another kind
    assert pool.assign("lora+prefix+bottleneck", w["lora+prefix+bottleneck"])
    _same_as_fresh(m, pool, w, ["lora", None, "small", "bottleneck", "lora+prefix+bottleneck", "lora"])
    pool.release("lora+prefix+bottleneck")       # a slot holding all three kinds: LoRA alone goes in
    w["lora again"] = w["lora"]
    assert pool.assign("lora again", w["lora"])
    pool.release("small")                        # a LoRA slot: a bottleneck goes in
    w["bottleneck again"] = w["bottleneck"]
    assert pool.assign("bottleneck again", w["bottleneck"])
    _same_as_fresh(m, pool, w, ["bottleneck again", "lora again", None, "bottleneck", "lora"])


def _same_as_fresh(m, pool, w: dict, keys: list) -> None:
    b = tiny_batch(m, B=len(keys), T=2)
    with torch.inference_mode():
        rows, stacked = pool.rows(keys), stack_adapters(m, [None if k is None else w[k] for k in keys])
        pooled, fresh = m(b, adapter=rows), m(b, adapter=stacked)
    for field in ("means", "scales", "logits"):
        assert (getattr(pooled, field) - getattr(fresh, field)).abs().max() <= 1e-5, field
    # and the slots themselves: what the serving path skips (kinds a row does not use) holds
    # zeros too, so every other reader (autograd's plain path, a later view) sees the same
    with torch.inference_mode():
        for name in pool.stacked.tensors:
            got, want = rows.tensors[name], stacked.tensors.get(name)
            if name.endswith(".prefix.mask") or (want is None and name.startswith(("fusion.", "head."))):
                continue
            expected = torch.zeros_like(got)
            if want is not None:
                expected[tuple(slice(0, n) for n in want.shape)] = want
            assert torch.equal(got, expected), name
        for site in [site for site, fused in pool.stacked._qkv.items() if fused is not None]:
            got, want = rows.qkv_lora(site), stacked.qkv_lora(site)   # per row: the q/v LoRA product
            product = got[0] @ got[1]
            expected = torch.zeros_like(product) if want is None else want[0] @ want[1]
            assert (product - expected).abs().max() <= 1e-6, site


@pytest.mark.parametrize("method", [None, "lora+prefix+bottleneck"])
def test_text_tower_cut_after_the_end_token_equals_the_padded_pass(method):
    """The tower drops the padding after the last end token; causal attention made it dead
    weight, so the embedding equals the pass over all 77 positions (with adapters too)."""
    m = tiny_model()
    adapter = _perturbed(m, method, 3).weights() if method else None
    ids = m.tokenize(["open it", "pick up the bowl"])
    assert ids.shape[1] > int(ids.argmax(-1).max()) + 1     # there is padding to drop
    tower = m.text
    with torch.no_grad():
        x = tower.token_embedding(ids) + tower.position_embedding[: ids.shape[1]]
        for block in tower.layers:
            x = block(x, causal=True, adapter=adapter)
        x = tower.final_layer_norm(x)
        padded = tower.text_projection(x[torch.arange(2), ids.argmax(-1)])
        cut = tower(ids, adapter)
    assert torch.allclose(cut, padded, atol=1e-5), (cut - padded).abs().max()
