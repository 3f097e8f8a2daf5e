"""The training scripts' shared pieces: schedule, clipped step, stop flag, saved files."""

import math
import os
import signal
from dataclasses import dataclass, field

import pytest
import torch

from models.checkpoint_io import dataclass_from_dict, load_weights, save_state_atomic, save_weights
from models.train_loop import (
    BatchPrefetcher,
    StopFlag,
    TimeBudget,
    TrainLog,
    clipped_step,
    override_field,
    warmup_cosine,
)


def test_warmup_cosine_closed_form():
    assert warmup_cosine(0, 10, 110, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 110, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 110, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(60, 10, 110, 0.1) == pytest.approx(0.1 + 0.9 * 0.5)
    assert warmup_cosine(110, 10, 110, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(500, 10, 110, 0.1) == pytest.approx(0.1)  # held past the end


def test_clipped_step_clips_and_skips_non_finite():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    before = [p.detach().clone() for p in model.parameters()]
    loss = 100.0 * model(torch.ones(1, 3)).sum()
    norm = clipped_step(model, opt, loss, grad_clip=0.5)
    assert norm == pytest.approx(100.0 * math.sqrt(4.0))  # d/dw = 100 * 1 (x3), d/db = 100
    after = list(model.parameters())
    step = torch.cat([(b - p.detach()).ravel() for b, p in zip(before, after, strict=True)])
    assert float(step.norm()) == pytest.approx(0.5, rel=1e-5)  # lr 1 x the clipped gradient

    before = [p.detach().clone() for p in model.parameters()]
    bad = model(torch.full((1, 3), float("nan"))).sum()
    assert not math.isfinite(clipped_step(model, opt, bad, grad_clip=0.5))
    for b, p in zip(before, model.parameters(), strict=True):
        assert torch.equal(b, p.detach())


def test_stop_flag_set_by_signal():
    old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        stop = StopFlag()
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


@dataclass
class _Inner:
    sizes: tuple[int, int] = (1, 2)


@dataclass
class _Outer:
    name: str = "a"
    widths: tuple[int, ...] = (3,)
    inner: _Inner = field(default_factory=_Inner)


def test_dataclass_from_dict_ignores_unknown_and_makes_tuples():
    got = dataclass_from_dict(_Outer, {"name": "b", "widths": [4, 5], "dropped": 1,
                                       "inner": {"sizes": [6, 7]}},
                              nested={"inner": lambda d: dataclass_from_dict(_Inner, d)})
    assert got == _Outer(name="b", widths=(4, 5), inner=_Inner(sizes=(6, 7)))


class _Net(torch.nn.Module):
    def __init__(self, config: _Inner) -> None:
        super().__init__()
        self.config = config
        self.lin = torch.nn.Linear(*config.sizes)


def test_weights_round_trip_and_atomic_state(tmp_path):
    torch.manual_seed(0)
    net = _Net(_Inner(sizes=(3, 2)))
    save_weights(net, tmp_path / "sub" / "w.pt", step=7)
    back = load_weights(tmp_path / "sub" / "w.pt", _Net, _Inner)
    assert back.config == net.config and not back.training
    assert torch.equal(back.lin.weight, net.lin.weight)
    assert torch.load(tmp_path / "sub" / "w.pt", weights_only=False)["step"] == 7

    save_state_atomic(tmp_path / "ck" / "last.pt", {"step": 3})
    save_state_atomic(tmp_path / "ck" / "last.pt", {"step": 4})
    assert [p.name for p in (tmp_path / "ck").iterdir()] == ["last.pt"]
    assert torch.load(tmp_path / "ck" / "last.pt")["step"] == 4


def test_override_field_nested_json_and_unknown_keys():
    cfg = _Outer()
    assert override_field(cfg, "name=zed").name == "zed"
    assert override_field(cfg, "widths=[1, 2]").widths == [1, 2]  # JSON, as given
    assert override_field(cfg, "inner.sizes=[8, 9]").inner.sizes == [8, 9]
    with pytest.raises(ValueError, match="unknown option 'nope'"):
        override_field(cfg, "nope=1")
    with pytest.raises(ValueError, match="unknown option 'inner.nope'"):
        override_field(cfg, "inner.nope=1")


def test_time_budget_drives_the_schedule(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr("models.train_loop.time.time", lambda: now[0])
    budget = TimeBudget(minutes=2.0, schedule_by_time=True)
    assert budget.left() and budget.progress() == 0.0
    now[0] += 60.0
    assert budget.progress() == pytest.approx(0.5)
    assert warmup_cosine(50, 10, 10**6, 0.0, budget.progress()) == pytest.approx(0.5)
    now[0] += 61.0
    assert not budget.left()
    assert warmup_cosine(50, 10, 10**6, 0.0, budget.progress()) == pytest.approx(0.0)
    unlimited = TimeBudget(minutes=0.0, schedule_by_time=True)
    assert unlimited.left() and unlimited.progress() is None  # no budget: by steps


def test_train_log_rows_are_means_since_the_last_row():
    import io
    import json

    buf = io.StringIO()
    tl = TrainLog(buf)
    tl.add({"total": torch.tensor(1.0)}, 0.5)
    tl.add({"total": torch.tensor(3.0)}, 1.5)
    row = tl.write(step=2)
    assert row == {"kind": "train", "step": 2, "total": 2.0, "step_s": 1.0}
    tl.add({"total": torch.tensor(5.0)}, 2.0)
    tl.write(step=3)
    assert [json.loads(x)["total"] for x in buf.getvalue().splitlines()] == [2.0, 5.0]


class _Counter:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, rng):
        self.calls += 1
        return float(rng.random()), self.calls


class _Broken:
    def __call__(self, rng):
        raise FileNotFoundError("no cached clips in nowhere")


def test_prefetcher_workers_draw_their_own_streams_and_report_errors():
    pre = BatchPrefetcher(_Counter(), workers=2, seed=5)
    try:
        items = [pre.next(timeout_s=30) for _ in range(8)]
    finally:
        pre.close()
    values = [v for v, _ in items]
    assert len(set(values)) == len(values)  # two generators, no repeated stream
    assert max(calls for _, calls in items) >= 4  # each worker keeps its own state

    broken = BatchPrefetcher(_Broken(), workers=1, seed=0)
    try:
        with pytest.raises(RuntimeError, match="FileNotFoundError: no cached clips"):
            broken.next(timeout_s=30)
    finally:
        broken.close()
