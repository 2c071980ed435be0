"""EWC's penalty and Fisher on a hand-computed case; PackNet holds an earlier stage's weights
bit-identical through a later stage's training, and shows each suite only its own."""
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
