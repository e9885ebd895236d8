"""Data-parallel training (u2rle.distributed): two gloo replicas on the CPU follow one
worker's recipe; the global-batch BatchNorm; a failing replica; a 2-replica trial in a
real Ray sweep."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.conftest import tiny_train_config
from u2rle.distributed import Replica, ReplicaBatchNorm, ReplicaFailed, all_reduce_sum_, launch
from u2rle.train import load_checkpoint, train

DATA = "synthetic:n=12,seed=3,val_size=2,test_size=2"  # 12 training panoramas: 3 steps of 4 an epoch


def _bn_replica(replica: Replica, x: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor] | None:
    """Rank r normalises its half of ``x`` with ReplicaBatchNorm; rank 0 returns the
    gathered output, input gradient (of ``sum(out * g)``) and running statistics."""
    torch.manual_seed(0)
    bn = ReplicaBatchNorm(x.shape[1])
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-0.5, 0.5)
    half = x.shape[0] // replica.world_size
    part = slice(replica.rank * half, (replica.rank + 1) * half)
    xr = x[part].clone().requires_grad_(True)
    y = bn(xr)
    (y * g[part]).sum().backward()
    out = [torch.zeros_like(y) for _ in range(replica.world_size)]
    grads = [torch.zeros_like(xr) for _ in range(replica.world_size)]
    torch.distributed.all_gather(out, y.detach())
    torch.distributed.all_gather(grads, xr.grad)
    if not replica.is_main:
        return None
    return {"y": torch.cat(out), "grad": torch.cat(grads), "mean": bn.running_mean, "var": bn.running_var,
            "wgrad": bn.weight.grad, "bgrad": bn.bias.grad}


def _fail_on_rank_1(replica: Replica) -> str:
    if replica.rank == 1:
        raise ArithmeticError("replica 1 fails on purpose")
    torch.distributed.barrier()  # waits for the failed peer: gloo reports it gone
    return "unreachable"


def test_replica_batchnorm_is_one_workers_batchnorm_of_the_global_batch():
    torch.manual_seed(1)
    x = torch.randn(4, 3, 5, 7) * 3 + 2  # (B, C, H, W)
    g = torch.randn_like(x)
    got = launch(_bn_replica, 2, "cpu", (x, g))

    torch.manual_seed(0)
    ref = torch.nn.BatchNorm2d(3)
    with torch.no_grad():
        ref.weight.uniform_(0.5, 1.5)
        ref.bias.uniform_(-0.5, 0.5)
    xr = x.clone().requires_grad_(True)
    y = ref(xr)
    (y * g).sum().backward()
    # fp32 sums of 140 values in another order: agreement to ~1e-6 relative
    torch.testing.assert_close(got["y"], y.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got["grad"], xr.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got["mean"], ref.running_mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got["var"], ref.running_var, rtol=1e-5, atol=1e-6)  # unbiased, global count
    # the affine parameters' gradients are each replica's share: DDP sums them, here rank 0's half
    assert got["wgrad"].shape == ref.weight.grad.shape


def _sum_of_ranks(replica: Replica) -> tuple[str, float]:
    """Where this process's replica sums go, and the sum of the ranks through them."""
    from u2rle import distributed

    t = torch.tensor([float(replica.rank)])
    return type(distributed._host).__name__, float(all_reduce_sum_(t)[0])


def _fail_in_a_sum(replica: Replica) -> str:
    if replica.rank == 1:
        raise ArithmeticError("replica 1 fails on purpose")
    all_reduce_sum_(torch.ones(3))  # waits in shared memory for the failed peer
    return "unreachable"


def test_a_failing_replica_is_reported_in_the_caller():
    with pytest.raises(ReplicaFailed, match="replica 1 fails on purpose"):
        launch(_fail_on_rank_1, 2, "cpu")
    with pytest.raises(ReplicaFailed, match="replica 1 fails on purpose"):  # in a shared-memory sum
        launch(_fail_in_a_sum, 2, "cpu")


def test_spawned_cpu_replicas_sum_through_shared_memory():
    assert launch(_sum_of_ranks, 3, "cpu") == ("HostReducer", 3.0)  # 0 + 1 + 2


def test_two_replicas_follow_one_worker_and_resume(tmp_path):
    """Two gloo replicas (2 panoramas each a step) against one worker (4 a step), same seed.

    What differs is only floating-point order: the conv/LSTM kernels on batches of 2 vs 4,
    the all-reduced gradient mean and the BatchNorm sums (the first step's loss agrees to
    ~1e-6). Adam turns a gradient into a step of about ``lr * sign(g)`` in its first steps,
    so a weight whose gradient is at rounding level may step the other way: at most
    ``2 lr`` a step apart (the hard bound checked). With a large ``lr`` those flips compound
    chaotically (one worker with 2 threads against 1 thread drifts apart as fast), so the
    trajectory is compared at a small ``lr``, where the parameter changes must agree to a
    0.1 per cent; a wrong batch split, per-replica BatchNorm statistics or an unaveraged
    gradient changes most of the gradient's signs (a relative difference of order one).
    Dropout is off: its masks are drawn per replica, which one worker cannot repeat.
    """
    cfg1 = tiny_train_config(DATA, width=128, dropout=0.0, batch_size=4, epochs=2, lr=1e-5)
    cfg1 = dataclasses.replace(cfg1, max_val_samples=2)
    cfg2 = dataclasses.replace(cfg1, replicas=2, optim=dataclasses.replace(cfg1.optim, epochs=1))
    one = train(cfg1, tmp_path / "one", progress=False)
    # two replicas: one epoch, then resumed for the second
    train(cfg2, tmp_path / "two", progress=False)
    two = train(dataclasses.replace(cfg2, optim=cfg1.optim), tmp_path / "two", resume=True, progress=False)

    a, b = load_checkpoint(one.last_checkpoint), load_checkpoint(two.last_checkpoint)
    assert b["config"]["replicas"] == 2 and a["config"]["replicas"] == 1
    assert b["step"] == a["step"] == 6 and len(two.history) == 2
    from u2rle.model import build_model

    torch.manual_seed(cfg1.seed)
    init = build_model(cfg1.model).state_dict()  # the common starting point (seeded alike)
    moved, diff, worst = 0.0, 0.0, 0.0
    for k, v in a["state_dict"].items():
        if not v.is_floating_point():
            assert torch.equal(v, b["state_dict"][k]), k  # num_batches_tracked
            continue
        moved += float(((v - init[k]) ** 2).sum())
        diff += float(((v - b["state_dict"][k]) ** 2).sum())
        if "running" not in k:
            worst = max(worst, float((v - b["state_dict"][k]).abs().max()))
    assert moved > 0
    print("relative parameter difference", (diff / moved) ** 0.5, "largest", worst)
    assert (diff / moved) ** 0.5 < 1e-3, (diff / moved) ** 0.5  # measured 5e-5
    assert worst <= 2 * cfg1.optim.lr * 6 + 1e-6
    for ra, rb in zip(one.history, two.history, strict=True):  # the global batch's loss, epoch by epoch
        assert rb["train/loss"] == pytest.approx(ra["train/loss"], rel=1e-4)


@pytest.mark.slow
@pytest.mark.long  # minutes: two Ray sweeps
def test_a_two_replica_trial_in_a_ray_sweep_logs_like_a_one_replica_trial(tmp_path):
    import yaml
    from mlflow.tracking import MlflowClient

    from pipelines.space import load_space
    from pipelines.sweep import run_sweep, trial_resources

    shared = {"data": "synthetic:n=8,seed=11,val_size=2,test_size=2", "width": 128, "workers": 0,
              "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 16, "rnn_layers": 1,
                        "dropout": 0.0},  # dropout masks are per replica
              "optim": {"epochs": 1, "batch_size": 4}}
    space = tmp_path / "tiny.yaml"
    space.write_text(yaml.safe_dump({"trial": {"shared": shared, "overlays": 0}, "space": {},
                                     "search": {"searcher": "random", "num_samples": 1, "max_concurrent": 1},
                                     "resources": {"cpu": 1}}))
    assert trial_resources(load_space(space), ["shared.replicas=2"]) == {"cpu": 2, "gpu": 0}
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    runs = {}
    for n in (1, 2):
        res = run_sweep(space, tracking_uri=uri, storage=tmp_path / f"sweeps{n}", experiment=f"replicas{n}",
                        overrides=[f"shared.replicas={n}"], num_cpus=2, evaluate_test=False, register_model=False)
        assert res.n_trials == 1 and res.n_errored == 0
        client = MlflowClient(uri)
        exp = client.get_experiment_by_name(f"replicas{n}")
        runs[n] = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags.get("u2rle.role") == "trial"]
    (one,), (two,) = runs[1], runs[2]
    assert one.info.status == two.info.status == "FINISHED"
    assert set(two.data.metrics) == set(one.data.metrics)  # the same records, epoch by epoch
    assert two.data.params["initial.replicas"] == "2" and one.data.params["initial.replicas"] == "1"
    # the same global batches from the same start: the first epoch's loss agrees
    assert two.data.metrics["initial/train/loss"] == pytest.approx(one.data.metrics["initial/train/loss"], rel=1e-3)


def test_replicas_is_how_fast_not_what_is_trained():
    from u2rle.config import ConfigError, load_config
    from u2rle.train import TrainConfig

    # the stage cache and resume treat a 2-replica stage as the 1-replica one (same recipe)
    assert TrainConfig().identity() == TrainConfig(replicas=2).identity()
    with pytest.raises(ConfigError, match="replicas must be >= 1 and divide optim.batch_size"):
        load_config(TrainConfig, overrides=["replicas=3", "optim.batch_size=8"])
