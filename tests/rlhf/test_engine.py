"""rlhf.engine on a toy regression: accumulation scaling, checkpoints, resume, the non-finite guard."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest
import torch

from rl_core.infra.config import ConfigError
from rl_core.infra.runs import read_metrics
from rlhf.engine import EpochSampler, NonFiniteError, TiedAliasNotice, TrainConfig, latest_checkpoint, start_run


def _data(n=40):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 4, generator=g)
    y = x @ torch.tensor([1.0, -2.0, 0.5, 3.0]) + 0.1 * torch.randn(n, generator=g)
    return [(x[i], y[i]) for i in range(n)]


def _collate(items):
    return torch.stack([a for a, _ in items]), torch.stack([b for _, b in items])


def _train(cfg, resume=False, nan_at=None, stop_after=None, make_model=lambda: torch.nn.Linear(4, 1)):
    """A linear regression through the engine, exactly as a stage writes its loop. Returns (model, run)."""
    run = start_run(cfg, stage="toy", resume=resume)
    torch.manual_seed(cfg.seed)
    model = make_model()
    train_dl = run.dataloader(_data(), _collate, shuffle=True)
    eval_dl = run.dataloader(_data(12), _collate, batch_size=5)
    optimizer = run.optimizer(model)
    model, optimizer, train_dl, eval_dl = run.prepare(model, optimizer, train_dl, eval_dl)
    scheduler = run.scheduler(optimizer, run.plan_steps(train_dl))
    run.restore()

    def loss_fn(batch):
        x, y = batch
        loss = torch.nn.functional.mse_loss(model(x).squeeze(-1), y)
        if nan_at is not None and run.step + 1 == nan_at:
            loss = loss * float("nan")
        return loss, {"train/num_tokens": float(len(y))}

    def eval_fn(m, batch):
        x, y = batch
        return {"se": (m(x).squeeze(-1) - y) ** 2, "n": torch.ones_like(y)}

    for micro_batches in run.train_steps(train_dl):
        stats = run.accumulate(model, micro_batches, loss_fn)
        stats |= run.optimizer_step(model, optimizer, scheduler)
        run.track(stats)
        if run.due(cfg.eval_every):
            totals = run.evaluate(model, eval_dl, eval_fn)
            run.log({"eval/mse": totals["se"] / totals["n"]})
        if run.due(cfg.save_every):
            run.save_checkpoint()
        if stop_after is not None and run.step == stop_after:
            return model, run  # a killed run: no final save
    run.save_checkpoint()
    totals = run.evaluate(model, eval_dl, eval_fn)
    run.finish(None, None, {"eval_mse": totals["se"] / totals["n"], "eval_n": totals["n"]})
    return model, run


def _cfg(tmp_path, **kw):
    base = dict(output_dir=str(tmp_path / "run"), lr=0.05, batch_size=8, max_steps=12, log_every=2, save_every=4,
                eval_every=4, lr_scheduler="linear", warmup_ratio=0.1, tensorboard=False, keep_checkpoints=2)
    return TrainConfig(**{**base, **kw})


def test_config_validation_names_the_closest_scheduler():
    with pytest.raises(ConfigError, match="did you mean 'cosine'"):
        TrainConfig(lr_scheduler="cosin")
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ConfigError, match="warmup_ratio"):
        TrainConfig(warmup_ratio=1.5)


def test_epoch_sampler_depends_only_on_seed_and_epoch():
    a, b = EpochSampler(10, seed=1), EpochSampler(10, seed=1)
    torch.manual_seed(123)  # global RNG use must not matter
    first = list(a)
    torch.rand(5)
    assert list(b) == first and sorted(first) == list(range(10))
    a.set_epoch(1)
    assert list(a) != first
    assert list(EpochSampler(5, seed=0, shuffle=False)) == [0, 1, 2, 3, 4]


def test_length_grouped_order_is_seeded_and_cuts_padding():
    g = torch.Generator().manual_seed(0)
    lengths = torch.randint(1, 40, (800,), generator=g).tolist()
    a = list(EpochSampler(800, seed=2, lengths=lengths, batch_size=8))
    assert a == list(EpochSampler(800, seed=2, lengths=lengths, batch_size=8)) and sorted(a) == list(range(800))

    def padded(order):
        return sum(max(lengths[j] for j in order[i:i + 8]) * 8 for i in range(0, 800, 8))

    assert padded(a) < 0.75 * padded(list(EpochSampler(800, seed=2)))


def test_training_runs_logs_checkpoints_and_summarises(tmp_path):
    cfg = _cfg(tmp_path)
    _, run = _train(cfg)
    out = tmp_path / "run"
    rows = read_metrics(out)
    train_rows = [r for r in rows if "train/loss" in r]
    assert [r["step"] for r in train_rows] == [2, 4, 6, 8, 10, 12]
    assert train_rows[-1]["train/loss"] < train_rows[0]["train/loss"]
    assert {"train/grad_norm", "train/learning_rate", "train/epoch", "train/tokens_per_second"} <= set(train_rows[0])
    assert [r["step"] for r in rows if "eval/mse" in r] == [4, 8]
    # keep_checkpoints=2: steps 8 and 12 remain; nothing half-written is left behind
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["step-0000008", "step-0000012"]
    state = json.loads((out / "checkpoints" / "step-0000012" / "trainer_state.json").read_text())
    assert state["step"] == 12 and state["epoch"] == 2 and state["batch_in_epoch"] == 2  # 5 batches/epoch
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 12 and summary["eval_n"] == 12 and summary["skipped_steps"] == 0


def test_grad_accumulation_matches_one_big_batch(tmp_path):
    # Two micro-batches of 4 averaged == one batch of 8 (equal sizes, mean losses), same data order.
    big, _ = _train(_cfg(tmp_path / "a", batch_size=8, max_steps=5, save_every=0, eval_every=0))
    small, _ = _train(_cfg(tmp_path / "b", batch_size=4, grad_accum_steps=2, max_steps=5, save_every=0,
                           eval_every=0))
    for p, q in zip(big.parameters(), small.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_resume_equals_uninterrupted(tmp_path):
    full, _ = _train(_cfg(tmp_path / "full"))
    cfg = _cfg(tmp_path / "cut")
    _train(cfg, stop_after=6)  # killed at step 6: the last checkpoint is step 4
    assert latest_checkpoint(cfg.output_dir).name == "step-0000004"
    resumed, run = _train(cfg, resume=True)
    assert run.resumed_from is not None and run.resumed_from.name == "step-0000004"
    for p, q in zip(full.parameters(), resumed.parameters()):
        assert torch.equal(p, q)

    def losses(d):
        return [(r["step"], r.get("train/loss"), r.get("eval/mse")) for r in read_metrics(d)]

    assert losses(tmp_path / "full" / "run") == losses(tmp_path / "cut" / "run")


def test_resume_without_checkpoint_starts_fresh_and_fresh_run_drops_old_checkpoints(tmp_path):
    cfg = _cfg(tmp_path, max_steps=4, save_every=0, eval_every=0)
    _, run = _train(cfg, resume=True)
    assert run.resumed_from is None and latest_checkpoint(cfg.output_dir).name == "step-0000004"
    stale = tmp_path / "run" / "checkpoints" / ".tmp-step-0000009"
    stale.mkdir()
    _train(replace(cfg, max_steps=2))
    assert [p.name for p in (tmp_path / "run" / "checkpoints").iterdir()] == ["step-0000002"]


def test_nonfinite_loss_is_skipped(tmp_path):
    model, run = _train(_cfg(tmp_path, max_steps=6, save_every=0, eval_every=0), nan_at=3)
    assert run.skipped_steps == 1
    assert all(torch.isfinite(p).all() for p in model.parameters())
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["skipped_steps"] == 1 and summary["steps"] == 6


def test_nonfinite_loss_stops_with_where(tmp_path):
    cfg = _cfg(tmp_path, max_steps=6, save_every=2, eval_every=0, on_nonfinite="stop")
    with pytest.raises(NonFiniteError, match=r"non-finite loss at step 3 \(epoch 0.*last good checkpoint .*step-0000002"):
        _train(cfg, nan_at=3)
    assert latest_checkpoint(cfg.output_dir).name == "step-0000002"


def test_bf16_precision_runs(tmp_path):
    _, run = _train(_cfg(tmp_path, precision="bf16", max_steps=2, save_every=0, eval_every=0))
    assert run.step == 2


def test_checkpoint_directory_is_complete_when_present(tmp_path):
    _train(_cfg(tmp_path, max_steps=4, save_every=2, eval_every=0))
    for ckpt in (tmp_path / "run" / "checkpoints").iterdir():
        names = {p.name for p in ckpt.iterdir()}
        assert {"trainer_state.json", "optimizer.bin", "random_states_0.pkl"} <= names
        assert any(n.startswith("model") for n in names)
    shutil.rmtree(tmp_path / "run")


class _TiedRegression(torch.nn.Module):
    """A regression whose second layer shares the first one's weight (as an LM head tied to its embeddings)."""

    def __init__(self):
        super().__init__()
        self.a, self.b = torch.nn.Linear(4, 4, bias=False), torch.nn.Linear(4, 4, bias=False)
        self.b.weight = self.a.weight
        self.out = torch.nn.Linear(4, 1)

    def forward(self, x):
        return self.out(self.b(self.a(x)))


def test_checkpoints_of_tied_weights_print_no_shared_tensor_warning(tmp_path, caplog):
    """accelerate warns "Removed shared tensor {...} while saving" at every checkpoint of a model with tied
    weights (the demo's LM head: a dozen lines in make demo's log); the tied alias is restored on --resume, so
    the engine drops that warning, and keeps it for a shared tensor that is not a tie of the saved models."""
    import logging

    caplog.set_level(logging.WARNING)
    cfg = _cfg(tmp_path, max_steps=4, save_every=2, eval_every=0)
    model, _ = _train(cfg, make_model=_TiedRegression)
    assert latest_checkpoint(tmp_path / "run") is not None
    assert not [r for r in caplog.records if "Removed shared tensor" in r.getMessage()]
    resumed, _ = _train(replace(cfg, max_steps=6), resume=True, make_model=_TiedRegression)
    assert resumed.b.weight is resumed.a.weight  # the tie holds after a resume

    notice = TiedAliasNotice([_TiedRegression()])
    assert notice.aliases == {"b.weight", "module.b.weight"}

    def record(names):
        msg = f"[RANK 0] Removed shared tensor {names} while saving. This should be OK, but check ..."
        return logging.LogRecord("accelerate.utils.other", logging.WARNING, __file__, 1, msg, None, None)

    assert not notice.filter(record({"b.weight"}))
    assert notice.filter(record({"out.weight"}))  # not a tie of these models: kept
    assert notice.filter(record({"b.weight", "out.weight"}))
    assert notice.filter(logging.LogRecord("x", logging.WARNING, __file__, 1, "something else", None, None))
