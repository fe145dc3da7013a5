"""Issue 19: lit.sparsity owns the schedule — a budget and the step count, nothing to tune."""
import pytest
import torch
import torch.nn.functional as F
from test_sparsity import ResNetLike
from torch import nn

import lit
from lit.errors import LitError
from lit.sparsity.schedule import Schedule
from lit.sparsity.training import ChannelSparsity

OPTIMIZERS = {
    "adam": lambda params: torch.optim.Adam(params, lr=1e-2),
    "adamw": lambda params: torch.optim.AdamW(params, lr=1e-2, weight_decay=0.05),
    "sgd-cosine": lambda params: torch.optim.SGD(params, lr=0.05, momentum=0.9, weight_decay=5e-4),
}


def fit(model, sparsity, optimizer, steps, accumulate=1, seed=0, anneal=True, after_step=None):
    """A plain loop; with ``accumulate`` > 1, ``sparsity.step()`` is called after every micro-batch (only
    every ``accumulate``-th follows an optimizer step). ``after_step(model)`` after each ``sparsity.step()``
    may hand back the model to train from there on."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(32, 3, 8, 8, generator=generator)
    target = torch.tanh(x[:, :2] * 2.0)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps) if anneal else None
    model.train()
    for _ in range(steps):
        for micro in range(accumulate):
            F.mse_loss(model(x[micro::accumulate]), target[micro::accumulate]).backward()
            if micro == accumulate - 1:
                optimizer.step()
                optimizer.zero_grad()
            sparsity.step()
            if after_step:
                model = after_step(model) or model
        if schedule:
            schedule.step()
    return model.eval()


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_the_schedule_reaches_the_target_and_the_prune_is_exact(name):
    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelSparsity(model, example, target_macs=0.3, total_steps=60)
    fit(model, sparsity, OPTIMIZERS[name](model.parameters()), 60)
    summary = sparsity.summary()
    assert summary.steps == 60 and summary.macs_if_pruned <= (0.3 + 0.02) * summary.macs_before, summary
    assert summary.macs_if_pruned > 0.1 * summary.macs_before  # the budget, not a collapse
    result = lit.prune(model, example, threshold=1e-9, round_to=1)
    assert result.macs_after == summary.macs_if_pruned
    x = torch.randn(8, 3, 8, 8)
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5
    assert lit.prune(model, example).max_output_change < 1e-5  # the settle: the default threshold too


def test_the_budget_given_to_training_is_what_the_readme_prune_writes():
    """Issue 40: planned at the rounding the prune uses (round_to=8), a 50% training pruned by README's command
    (threshold 1e-9, round-to 8) leaves at most 50% (+ the 2% the issue allows), exactly, and the classes the
    rounding gives back are trained, not zeroed."""
    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelSparsity(model, example, target_macs=0.5, total_steps=40, round_to=8)
    fit(model, sparsity, OPTIMIZERS["adam"](model.parameters()), 40)
    result = lit.prune(model, example, threshold=1e-9, round_to=8)
    assert result.macs_after <= 0.52 * result.macs_before and result.max_output_change < 1e-5
    zero_only = lit.prune(model, example, threshold=1e-9, round_to=1)
    assert zero_only.macs_after == result.macs_after  # every width the rounding keeps is a trained one


def test_lit_prune_uses_the_rounding_the_training_recorded(tmp_path):
    """Issue 40, one budget from training to file: the training records its rounding on the model (and on a copy
    given to zero_copy, as an EMA), and `lit prune` without --round-to uses it (not its own default 8) and says so,
    so a 50% training writes at most 50% of the MACs; an --round-to that gives channels back is named."""
    import copy
    import json

    from lit.sparsity.record import recorded

    from helpers import run_lit

    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelSparsity(model, example, target_macs=0.5, total_steps=40)
    fit(model, sparsity, OPTIMIZERS["adam"](model.parameters()), 40)
    ema = copy.deepcopy(ResNetLike())
    sparsity.zero_copy(ema)
    assert recorded(model)["round_to"] == recorded(ema)["round_to"] == 1
    assert recorded(ResNetLike()) is None and recorded(ResNetLike(), {"lit_sparsity": {"round_to": 0}}) is None
    torch.save(model, tmp_path / "trained.pt")
    shape = ["--trust-pickle", "--input-shape", "1,3,8,8", "--thresh", "1e-9", "--dry-run"]
    done = run_lit("prune", tmp_path / "trained.pt", *shape, "--json", tmp_path / "a.json")
    assert done.returncode == 0, done.stderr
    assert "round-to 1: what the sparsity training toward 50% of the MACs planned with" in done.stdout
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["round_to"] == 1 and doc["macs_after"] <= 0.5 * doc["macs_before"]
    done = run_lit("prune", tmp_path / "trained.pt", *shape, "--round-to", "8", "--json", tmp_path / "b.json")
    assert "planned at round-to 1; round-to 8 gives channels back" in done.stdout
    assert json.loads((tmp_path / "b.json").read_text())["round_to"] == 8  # the user's word wins, with the note


def test_a_parameter_budget_is_met_the_same_way():
    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelSparsity(model, example, target_params=0.4, total_steps=40)
    fit(model, sparsity, OPTIMIZERS["adam"](model.parameters()), 40)
    result = lit.prune(model, example, threshold=1e-9, round_to=1)
    assert result.params_after <= 0.42 * result.params_before and result.max_output_change < 1e-5


def test_gradient_accumulation_micro_steps_are_not_steps():
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=30)
    fit(model, sparsity, OPTIMIZERS["adam"](model.parameters()), 30, accumulate=4)
    summary = sparsity.summary()
    assert summary.steps == 30 and summary.macs_if_pruned <= 0.52 * summary.macs_before, summary


def test_removal_follows_the_schedule_and_stops_for_the_recovery():
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.3, total_steps=100)
    optimizer = OPTIMIZERS["adam"](model.parameters())
    fit(model, sparsity, optimizer, 9, anneal=False)  # before START: only learning
    assert sparsity.summary().zero_classes == 0
    fit(model.train(), sparsity, optimizer, 51, seed=1, anneal=False)  # to STOP: at the target
    at_stop = sparsity.summary()
    assert at_stop.macs_if_pruned <= 0.32 * at_stop.macs_before
    fit(model.train(), sparsity, optimizer, 40, seed=2, anneal=False)  # the recovery keeps every zero and adds none
    assert sparsity.summary().zero_classes == at_stop.zero_classes


def test_the_schedule_is_shares_of_the_training():
    schedule = Schedule(1000)
    shares = [schedule.share_at(step, 0.3) for step in range(1, 1001)]
    assert shares[: schedule.first - 1] == [1.0] * (schedule.first - 1)
    assert all(a >= b for a, b in zip(shares, shares[1:]))
    assert shares[schedule.last - 1] == pytest.approx(0.3) and shares[-1] == pytest.approx(0.3)
    assert Schedule(3).first < Schedule(3).last <= 3  # short runs still remove


def test_an_unreachable_target_is_reported_not_looped_on():
    """Every class of this net is frozen (its only conv reads the input and writes the output)."""
    with pytest.raises(LitError, match="cannot be reached"):
        ChannelSparsity(nn.Conv2d(3, 4, 3), torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=10)
    model = ResNetLike()
    for p in model.parameters():
        p.requires_grad_(False)
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=10)
    sparsity.step()  # nothing trains: no step is counted, nothing is removed
    assert sparsity.summary().steps == 0 and sparsity.summary().zero_classes == 0


@pytest.mark.parametrize("kwargs, message", [
    (dict(target_macs=0.0, total_steps=10), r"target_macs must be a share of the original in \(0, 1\]"),
    (dict(target_macs=1.5, total_steps=10), r"in \(0, 1\]"),
    (dict(target_params=-1, total_steps=10), "target_params"),
    (dict(target_macs=0.3, total_steps=0), "total_steps must be"),
    (dict(target_macs=0.3), "total_steps must be"),
    (dict(target_macs=0.3, total_steps=2.5), "total_steps must be"),
    (dict(), "give one budget"),
    (dict(target_macs=0.3, target_params=0.3, total_steps=5), "give one budget"),
    (dict(target_macs=0.3, total_steps=5, strength=2), "ChannelPenalty"),
])
def test_bad_arguments_are_clear_errors(kwargs, message):
    with pytest.raises(LitError, match=message):
        ChannelSparsity(ResNetLike(), torch.randn(1, 3, 8, 8), **kwargs)


def test_an_ema_copy_gets_the_same_zeros_and_prunes_as_exactly():
    """Trainers save an EMA of the weights (Ultralytics does): zero_copy keeps its classes at zero too."""
    import copy

    torch.manual_seed(0)
    model = ResNetLike()
    ema = copy.deepcopy(model).eval()
    x = torch.randn(1, 3, 8, 8)
    sparsity = ChannelSparsity(model, x, target_macs=0.5, total_steps=40)

    def update_ema(live):
        with torch.no_grad():
            for kept, value in zip(ema.state_dict().values(), live.state_dict().values()):
                if kept.is_floating_point():
                    kept.mul_(0.9).add_(value, alpha=0.1)
        sparsity.zero_copy(ema)

    fit(model, sparsity, torch.optim.Adam(model.parameters(), lr=1e-2), 40, anneal=False, after_step=update_ema)
    pruned = [lit.prune(m.eval(), x[:1], threshold=1e-9, round_to=1) for m in (model, ema)]
    assert pruned[1].macs_after == pruned[0].macs_after <= 0.5 * pruned[0].macs_before * 1.01
    assert pruned[1].max_output_change < 1e-5


def _train_to_the_end(name: str, shrink: bool):
    torch.manual_seed(0)
    model = ResNetLike()
    # no settle: the masked run's at the last step would zero a few more classes, which the slim run has no use
    # for (it is pruned already); everything else must be the same
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=40,
                                   settle_threshold=None)
    optimizer = OPTIMIZERS[name](model.parameters())

    def shrunk(model):
        if shrink and sparsity.removals_done and not sparsity.finished:
            slim = sparsity.shrink(optimizer)
            assert slim.training and all(a is b for a, b in zip(optimizer.param_groups[0]["params"], slim.parameters()))
            return slim
        return None

    return fit(model, sparsity, optimizer, 40, seed=1, after_step=shrunk), sparsity


@pytest.mark.parametrize("name", ["adam", "sgd-cosine"])
def test_shrinking_once_the_removals_end_trains_the_slim_network_as_the_masked_one(name):
    """The slim network with the optimizer's state sliced alike computes, step after step, what the
    masked network computes: the recovery trains fewer weights, not other ones."""
    masked, _ = _train_to_the_end(name, shrink=False)
    slim, sparsity = _train_to_the_end(name, shrink=True)
    assert sparsity.finished and sparsity.steps == sparsity.schedule.last  # its step() did nothing after
    example = torch.randn(1, 3, 8, 8)
    before, after = (lit.prune(m, example, threshold=1e-12, round_to=1) for m in (masked, slim))
    assert after.macs_before == before.macs_after <= 0.5 * before.macs_before * 1.02
    assert after.macs_after == after.macs_before  # nothing left to remove
    # compared as trained, in train mode: a conv bias before a BatchNorm has a gradient of float noise only,
    # which Adam scales up to steps of the learning rate's size, differently in the two runs; batch
    # statistics cancel it, running statistics (eval mode) carry it
    x = torch.randn(16, 3, 8, 8)
    with torch.no_grad():
        outputs = [m.train()(x) for m in (masked, slim)]
    assert float((outputs[1] - outputs[0]).abs().max() / outputs[0].abs().max()) < 1e-5


def test_shrink_is_refused_before_the_removals_end():
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=40)
    with pytest.raises(LitError, match="once the removals end: after step 24 of 40, this is step 0"):
        sparsity.shrink()


def test_kept_indices_follow_every_kind_of_slicing():
    """Where each pruned tensor's entries came from, read off the prune itself: grouped and depthwise convs,
    splits and chunks, transposed convs and linears of random networks."""
    import random

    from lit.sparsity.shrink import kept_indices

    import random_nets

    checked = 0
    for seed in range(4):
        model = random_nets.build(seed, 10)
        random_nets.plant_dead_columns(model, random.Random(seed))
        result = lit.prune(model, random_nets.example(seed)[:1], threshold=1e-12, round_to=1)
        original = dict(model.named_parameters())
        for name, where in kept_indices(model, result.plan).items():
            sliced = dict(result.model.named_parameters())[name]
            assert where is not None and torch.equal(original[name].detach().reshape(-1)[where.reshape(-1)],
                                                     sliced.detach().reshape(-1))
            checked += sliced.numel() < original[name].numel()
    assert checked >= 8


@pytest.mark.parametrize("name", ["adam", "sgd-cosine"])
def test_the_optimizer_state_starts_afresh_when_the_removals_end(name):
    """Given the optimizer, the recovery's statistics are of the network it trains: the state is cleared once,
    at the last removal, and rebuilt by the optimizer's next step; without it the state runs on."""
    def step_counts(given: bool) -> list[int]:
        torch.manual_seed(0)
        model = ResNetLike()
        optimizer = OPTIMIZERS[name](model.parameters())
        sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=40,
                                       optimizer=optimizer if given else None)
        counts, key = [], "step" if name == "adam" else "momentum_buffer"

        def count(model):
            state = optimizer.state.get(model.head.weight, {})
            counts.append(int(state["step"]) if key == "step" and state else int(key in state))

        model = fit(model, sparsity, optimizer, 40, after_step=count)
        assert lit.prune(model, torch.randn(1, 3, 8, 8), threshold=1e-9, round_to=1).max_output_change < 1e-5
        return counts, sparsity.schedule.last

    counts, last = step_counts(True)
    if name == "adam":
        assert counts[:last - 1] == list(range(1, last)) and counts[last - 1] == 0  # cleared after step `last`
        assert counts[last:] == list(range(1, 40 - last + 1))
        assert step_counts(False)[0] == list(range(1, 41))
    else:
        assert counts[last - 1] == 0 and all(counts[last:]) and all(counts[:last - 1])
