"""Stage training: the loss falls, checkpoints resume bit for bit, NaN stops cleanly, CLI contract."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from u2rle.cli import main
from u2rle.train import TrainingDiverged, load_checkpoint, model_from_checkpoint, train

from .conftest import tiny_train_config


def test_overfit_a_handful_of_panoramas(tmp_path):
    cfg = tiny_train_config("synthetic:n=4,seed=3,val_size=4", epochs=25, batch_size=4, lr=1e-3, dropout=0.0,
                            width=128)
    cfg = dataclasses.replace(cfg, augment=dataclasses.replace(cfg.augment, enabled=False), max_val_samples=2)
    res = train(cfg, tmp_path, progress=False)
    losses = [h["train/loss"] for h in res.history]
    floor = [h["train/floor"] for h in res.history]
    assert losses[-1] < losses[0] / 3, losses
    assert floor[-1] < floor[0] - 2.0  # the NLL of the floor boundary drops by a lot (it is a log-likelihood)
    assert all(math.isfinite(v) for v in losses)


def _weights(path):
    return load_checkpoint(path)["state_dict"]


def test_resume_is_bit_for_bit(tmp_path):
    base = tiny_train_config("synthetic:n=6,seed=1,val_size=2", epochs=2, batch_size=3, width=128)
    full = train(base, tmp_path / "full", progress=False)
    one = dataclasses.replace(base, optim=dataclasses.replace(base.optim, epochs=1))
    train(one, tmp_path / "split", progress=False)
    # the run was "killed" after epoch 1; resuming with the full config continues it
    ckpt = load_checkpoint(tmp_path / "split" / "last.pt")
    assert ckpt["epoch"] == 0 and "optimizer" in ckpt and "rng" in ckpt
    cfg_dict = ckpt["config"]
    assert cfg_dict["optim"]["epochs"] == 1
    resumed = train(base, tmp_path / "split", resume=True, progress=False)
    a, b = _weights(full.last_checkpoint), _weights(resumed.last_checkpoint)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["train/loss"] for h in full.history] == [h["train/loss"] for h in resumed.history]
    metrics = json.loads((tmp_path / "split" / "metrics.json").read_text())
    assert [e["epoch"] for e in metrics["epochs"]] == [1, 2]


def test_should_stop_ends_training_at_the_step_it_asks_and_writes_nothing_after(tmp_path):
    """``should_stop`` is read every step (and around validation): asked during epoch 2's
    second step, the run raises there, and epoch 1's files are what is left, untouched."""
    from u2rle.train import TrainingStopped

    cfg = tiny_train_config("synthetic:n=6,seed=1,val_size=2", epochs=2, batch_size=2, width=128)
    calls = []

    def should_stop() -> bool:
        calls.append(1)
        # per epoch: 3 steps, then before and after validation -> 5 calls; stop at epoch 2, step 2
        return len(calls) >= 7

    with pytest.raises(TrainingStopped, match="epoch 2, step 4"):
        train(cfg, tmp_path, progress=False, should_stop=should_stop)
    assert len(calls) == 7
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 0  # epoch 1's, not overwritten
    assert [e["epoch"] for e in json.loads((tmp_path / "metrics.json").read_text())["epochs"]] == [1]
    # asked right after a validation: that epoch's checkpoint is not written either
    calls.clear()
    with pytest.raises(TrainingStopped, match="after validating epoch 1"):
        train(cfg, tmp_path / "b", progress=False, should_stop=lambda: calls.append(1) or len(calls) >= 5)
    assert not (tmp_path / "b" / "last.pt").exists()


def test_resume_refuses_a_different_config(tmp_path):
    cfg = tiny_train_config("synthetic:n=3,seed=1,val_size=2", width=128)
    train(cfg, tmp_path, progress=False)
    other = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lam=3.0))
    with pytest.raises(ValueError, match="loss"):
        train(other, tmp_path, resume=True, progress=False)


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_train_config("synthetic:n=3,seed=1,val_size=2", epochs=2, batch_size=3, width=128)
    train(dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, epochs=1)), tmp_path, progress=False)
    before = _weights(tmp_path / "last.pt")
    import u2rle.train as T

    real = T._loss

    def poisoned(cfg_, pred, batch):
        loss, parts = real(cfg_, pred, batch)
        return loss * float("nan"), parts

    monkeypatch.setattr(T, "_loss", poisoned)
    with pytest.raises(TrainingDiverged, match="non-finite loss.*epoch 2"):
        train(cfg, tmp_path, resume=True, progress=False)
    after = _weights(tmp_path / "last.pt")
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert (tmp_path / "best.pt").is_file()


def test_checkpoint_describes_itself(tmp_path):
    cfg = tiny_train_config("synthetic:n=3,seed=2,val_size=2", width=128, stage="refine")
    res = train(cfg, tmp_path, progress=False)
    ckpt = load_checkpoint(res.best_checkpoint)
    assert ckpt["config"]["stage"] == "refine" and ckpt["model_config"]["backbone"] == "resnet18"
    assert ckpt["code_revision"] and "val/depth_err_mean" in ckpt["metrics"]
    model, _ = model_from_checkpoint(res.best_checkpoint)
    out = model(torch.rand(1, 3, 64, 128))
    assert set(out) == {"floor", "ceil", "depth", "corner"}


def test_bad_checkpoint_is_reported(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"x\.pt: not a loadable"):
        load_checkpoint(bad)
    torch.save({"hello": 1}, bad)
    with pytest.raises(ValueError, match="not a u2rle checkpoint"):
        load_checkpoint(bad)


def test_cli_train_contract(tmp_path, capsys):
    """The exact command line outside tools use, with no config file."""
    out = tmp_path / "run"
    rc = main(["train", "--stage", "initial", "--data", "synthetic:n=4,seed=0,val_size=2", "--width", "128",
               "--backbone", "resnet18", "--compression", "hcm", "--epochs", "1", "--batch-size", "2",
               "--out", str(out), "--no-progress", "--workers", "0"])
    assert rc == 0
    assert (out / "best.pt").is_file() and (out / "metrics.json").is_file() and (out / "config.yaml").is_file()
    m = json.loads((out / "metrics.json").read_text())
    assert m["stage"] == "initial" and len(m["epochs"]) == 1
    assert np.isfinite(m["epochs"][0]["val/depth_err_mean"])
    ckpt = load_checkpoint(out / "best.pt")
    assert ckpt["model_config"]["compression"] == "hcm"
    assert ckpt["config"]["loss"]["lam"] == 10.0  # paper default when not given


def test_cli_reports_config_errors(tmp_path, capsys):
    rc = main(["train", "--data", "synthetic:n=2", "--width", "100", "--out", str(tmp_path)])
    assert rc == 2
    assert "width must be a multiple of 32" in capsys.readouterr().err


def test_fine_tune_starts_from_a_checkpoint(tmp_path):
    base = tiny_train_config("synthetic:n=3,seed=1,val_size=2", width=128)
    first = train(base, tmp_path / "a", progress=False)
    zero_epochs = dataclasses.replace(base, init_checkpoint=str(first.best_checkpoint), data="synthetic:n=3,seed=9",
                                      optim=dataclasses.replace(base.optim, lr=1e-12))
    tuned = train(zero_epochs, tmp_path / "b", progress=False)
    a, b = _weights(first.best_checkpoint), _weights(tuned.best_checkpoint)
    # with a vanishing learning rate the fine-tuned weights stay at the checkpoint's
    moved = [k for k in a
             if a[k].is_floating_point() and "running" not in k and not torch.allclose(a[k], b[k], atol=1e-6)]
    assert not moved, moved[:5]
    other = dataclasses.replace(zero_epochs, model=dataclasses.replace(zero_epochs.model, rnn_hidden=16))
    with pytest.raises(ValueError, match="architecture differs.*rnn_hidden"):
        train(other, tmp_path / "c", progress=False)
