"""EWC's penalty and Fisher on a hand-computed case; PackNet holds an earlier stage's weights
bit-identical through a later stage's training, and shows each suite only its own; the method
registry says what each method does, and a stage's saved method state reads back as it was."""
from __future__ import annotations

import torch
import torch.nn as nn

from trainer.baselines.ewc import OnlineEWC
from trainer.baselines.packnet import FREE, PackNet


def test_ewc_penalty_and_online_fisher_by_hand():
    model = nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[1.0, 2.0]]))
    ewc = OnlineEWC(lam=4.0, gamma=0.5)
    assert ewc.penalty(model).item() == 0.0 and not ewc.active
    # loss = (w . x) with x = (1, 3) and (2, 0): gradients (1, 3) and (2, 0), so F = mean of squares = (2.5, 4.5)
    xs = [torch.tensor([1.0, 3.0]), torch.tensor([2.0, 0.0])]
    assert ewc.consolidate(model, xs, lambda x: model(x).sum()) == 2
    assert torch.allclose(ewc.fisher["weight"], torch.tensor([[2.5, 4.5]]))
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[2.0, 0.0]]))  # moved by (1, -2) from the anchor (1, 2)
    # lam / 2 * sum F (w - w*)^2 = 2 * (2.5 * 1 + 4.5 * 4) = 41
    assert abs(ewc.penalty(model).item() - 41.0) < 1e-5
    # a second stage folds in online: F = 0.5 * (2.5, 4.5) + 0.5 * new, anchor at the new weights
    ewc.consolidate(model, [torch.tensor([2.0, 2.0])], lambda x: model(x).sum())  # gradient (2, 2): F_new (4, 4)
    assert torch.allclose(ewc.fisher["weight"], torch.tensor([[3.25, 4.25]]))
    assert torch.equal(ewc.anchor["weight"], torch.tensor([[2.0, 0.0]]))


def _train(model, packnet, stage, phase, steps=5, seed=0):
    params = packnet.begin(model, stage, phase)
    opt = torch.optim.AdamW(params, lr=1e-2, weight_decay=0.1)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(16, 4, generator=g)
        loss = ((model(x) - x.sum(1, keepdim=True)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        packnet.after_backward(model)
        opt.step()
        packnet.after_step(model)


def test_packnet_keeps_an_earlier_stage_bit_identical():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1))
    packnet = PackNet(model, prune_fraction=0.5)
    _train(model, packnet, 0, "train")
    packnet.prune(model)
    _train(model, packnet, 0, "finetune")
    stage0 = {n: p.detach().clone() for n, p in model.named_parameters()}
    owned0 = {n: packnet.owner[n] == 0 for n in packnet.names}
    assert all(o.any() for o in owned0.values())

    _train(model, packnet, 1, "train", seed=1)
    packnet.prune(model)
    _train(model, packnet, 1, "finetune", seed=2)
    params = dict(model.named_parameters())
    for n in packnet.names:
        assert torch.equal(params[n][owned0[n]], stage0[n][owned0[n]]), n  # bit-identical
        assert not torch.equal(params[n][packnet.owner[n] == 1], stage0[n][packnet.owner[n] == 1]), n  # stage 1 trained
    for n, p in params.items():  # biases train in stage 0 only
        if n not in packnet.names:
            assert torch.equal(p, stage0[n]), n
    # suite 0 sees its own elements alone; later stages' and free ones are zero
    seen = packnet.weights_for(model.state_dict(), 0)
    for n in packnet.names:
        assert torch.equal(seen[n][owned0[n]], stage0[n][owned0[n]])
        assert (seen[n][~owned0[n]] == 0).all()
        assert ((packnet.owner[n] == FREE) | (packnet.owner[n] <= 1)).all()


def test_each_method_is_one_registered_object_that_says_what_it_does():
    from trainer.methods import BASELINES, REGISTRY, parse_method

    assert BASELINES == ("fft", "fpf", "er", "ewc", "packnet")
    assert all(parse_method(n) is REGISTRY[n] for n in BASELINES)
    assert parse_method("LoRA+prefix") == parse_method("lora+prefix") and parse_method("lora").uses_adapter
    model = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1))
    states = {n: type(parse_method(n).new_state(model)) for n in BASELINES + ("lora",)}
    assert states == {"fft": type(None), "fpf": type(None), "er": type(None), "ewc": OnlineEWC,
                      "packnet": PackNet, "lora": type(None)}
    # PackNet's prune + fine-tune phase: a fifth of the stage's epochs, at least one; no other method has one
    assert [parse_method("packnet").finetune_epochs(e) for e in (1, 4, 5, 12, 50)] == [1, 1, 1, 2, 10]
    assert all(parse_method(n).finetune_epochs(50) == 0 for n in ("fft", "fpf", "er", "ewc", "lora"))
    assert [n for n in BASELINES if parse_method(n).replays] == ["er"]
    assert [n for n in BASELINES if parse_method(n).keeps_last] == ["packnet"]
    assert parse_method("er").first_stage_of == "fft"


def test_a_saved_method_state_reads_back_as_the_stage_left_it(tmp_path):
    from trainer.methods import parse_method
    from trainer.stage import Stage, method_state

    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1))
    method = parse_method("packnet")
    state, done = method_state(method, model)
    assert isinstance(state, PackNet) and done is None
    _train(model, state, 0, "train")
    state.prune(model)
    Stage(method, 0, model, None, None, [], state).save_state(tmp_path / "s.method-state")
    again, done = method_state(method, model, tmp_path / "s.method-state")
    assert done == 0 and again is not state
    assert all(torch.equal(again.owner[n], state.owner[n]) for n in state.names)
    # a method without state saves nothing and reads back nothing
    Stage(parse_method("fft"), 0, model, None, None, []).save_state(tmp_path / "none.method-state")
    assert not (tmp_path / "none.method-state").exists()
    assert method_state(parse_method("fft"), model, tmp_path / "none.method-state") == (None, None)
