"""Tests for u2rle.model: every backbone x compression x stage, sizes, wrap-around, weights."""

from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
import torch.nn.functional as F

from u2rle.model import (
    CPHC,
    HCM,
    CPHCAttn,
    ModelConfig,
    ResNet,
    U2RLENet,
    build_model,
    count_parameters,
    load_backbone_weights,
)
from u2rle.model.compression import resize_height, resize_width_circular

BACKBONES = ("resnet18", "resnet34", "resnet50")
COMPRESSIONS = ("hcm", "cphc", "cphc-attn")
STAGES = ("initial", "refine")
KEYS = {
    "initial": {"floor", "ceil", "depth", "corner", "sigma"},
    "refine": {"floor", "ceil", "depth", "corner"},
}


@functools.cache
def _model(backbone: str, compression: str, stage: str, rnn: str = "lstm") -> U2RLENet:
    torch.manual_seed(0)
    return build_model(stage=stage, backbone=backbone, compression=compression, rnn=rnn)


def _images(b: int, h: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, h, 2 * h, generator=torch.Generator().manual_seed(seed))


def _check_outputs(out: dict[str, torch.Tensor], stage: str, b: int, w: int, sigma_min: float = 1e-3) -> None:
    assert set(out) == KEYS[stage]
    for k, v in out.items():
        assert v.shape == (b, w), k
        assert v.dtype == torch.float32, k
        assert torch.isfinite(v).all(), k
    assert (out["floor"] < 0).all()
    assert (out["ceil"] > 0).all()
    assert (out["depth"] > 0).all()
    assert ((out["corner"] >= 0) & (out["corner"] <= 1)).all()
    if stage == "initial":
        assert (out["sigma"] >= sigma_min * (1 - 1e-6)).all()


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("backbone", BACKBONES)
def test_forward_and_backward(backbone: str, compression: str, stage: str) -> None:
    model = _model(backbone, compression, stage)
    model.eval()
    with torch.no_grad():
        for b, h in ((2, 128), (1, 256)):
            _check_outputs(model(_images(b, h)), stage, b, 2 * h)

    model.train()
    model.zero_grad(set_to_none=True)
    out = model(_images(2, 128))
    sum(v.mean() for v in out.values()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"no gradient reaches {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient in {name}"
    model.zero_grad(set_to_none=True)


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("h", [160, 1024])
def test_any_height_multiple_of_32(compression: str, h: int) -> None:
    model = _model("resnet18", compression, "initial").eval()
    with torch.inference_mode():
        _check_outputs(model(_images(1, h)), "initial", 1, 2 * h)


def _block_features(channels: tuple[int, ...], h: int, w: int, seed: int = 0) -> list[torch.Tensor]:
    """Random encoder-like features of an ``h x w`` image: ``[(1, C_k, h / s_k, w / s_k)]``."""
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(1, c, h // s, w // s, generator=g) for c, s in zip(channels, (4, 8, 16, 32), strict=True)]


RESNET50_CHANNELS = (256, 512, 1024, 2048)


@functools.cache
def _compression(name: str) -> torch.nn.Module:
    torch.manual_seed(7)
    module = {"hcm": HCM(RESNET50_CHANNELS), "cphc": CPHC(RESNET50_CHANNELS), "cphc-attn": CPHCAttn(RESNET50_CHANNELS)}
    m = module[name].eval()
    for b in m.modules():  # non-trivial BN statistics, so eval-mode BN is not near the identity
        if isinstance(b, torch.nn.BatchNorm2d):
            b.running_mean.uniform_(-0.5, 0.5)
            b.running_var.uniform_(0.5, 2.0)
    if name == "cphc-attn":
        for branch in m.branches:
            torch.nn.init.normal_(branch.attn.weight)
    return m


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize(("h", "w"), [(32, 64), (96, 64), (160, 320), (224, 128), (512, 1024)])
def test_compression_any_height_and_width(compression: str, h: int, w: int) -> None:
    # One vector of 4 x 256 = 1024 features per step of 4 columns, for any multiple of 32.
    m = _compression(compression)
    with torch.no_grad():
        out = m(_block_features(RESNET50_CHANNELS, h, w), w // 4)
    assert out.shape == (1, 1024, w // 4)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_each_block_fills_its_own_256_channels(compression: str) -> None:
    # A change confined to block k's feature map changes only output channels
    # [256 k, 256 (k + 1)) (one branch per block, concatenated along channels).
    m = _compression(compression)
    feats = _block_features(RESNET50_CHANNELS, 128, 256, seed=1)
    with torch.no_grad():
        ref = m(feats, 64)
        for k in range(4):
            changed = [f.clone() for f in feats]
            changed[k][:, :, 1, 2:4] += 3.0
            diff = (m(changed, 64) - ref).abs().amax(dim=(0, 2))  # (1024,)
            inside = torch.zeros(1024, dtype=torch.bool)
            inside[256 * k : 256 * (k + 1)] = True
            assert diff[~inside].max() == 0, k
            assert diff[inside].max() > 1e-3, k


def _permute_rows(feats: list[torch.Tensor], seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [f[:, :, torch.randperm(f.shape[2], generator=g)] for f in feats]


def test_paper_cphc_never_folds_height_into_channels() -> None:
    # Paper CPHC pools height channel by channel, so the order of the rows in a column
    # cannot matter: shuffling the rows of every block gives the same output. HCM's
    # reshape makes channel c * h_k + r of block k "row band r", so the same shuffle
    # moves values between channels (and its 3x3 convs see the new neighbours).
    feats = _block_features(RESNET50_CHANNELS, 128, 256, seed=2)
    shuffled = _permute_rows(feats, seed=3)
    with torch.no_grad():
        cphc = _compression("cphc")
        torch.testing.assert_close(cphc(shuffled, 64), cphc(feats, 64), atol=1e-5, rtol=1e-5)
        hcm = _compression("hcm")
        assert (hcm(shuffled, 64) - hcm(feats, 64)).abs().max() > 1e-2
    # Also height-agnostic in content: every row repeated twice (the same scene at twice
    # the vertical resolution) gives the same features.
    doubled = [f.repeat_interleave(2, dim=2) for f in feats]
    with torch.no_grad():
        torch.testing.assert_close(cphc(doubled, 64), cphc(feats, 64), atol=1e-5, rtol=1e-5)


def test_paper_cphc_keeps_each_channel_apart() -> None:
    # Within a branch, channel j of the 2-D map before the height pooling feeds output
    # channel j of that block only: perturb one channel of block 2's map (a forward hook
    # on its 1x1 reduction) at one pixel and exactly one output channel changes, at the
    # steps next to that column.
    m = _compression("cphc")
    feats = _block_features(RESNET50_CHANNELS, 128, 256, seed=4)
    j, row, col = 37, 5, 9  # block 2's map is (1, 256, 16, 32); step s covers its column s // 2
    hook = m.branches[1].reduce.register_forward_hook(
        lambda _mod, _inp, y: y.index_put((torch.tensor([0]), torch.tensor([j]), torch.tensor([row]),
                                           torch.tensor([col])), torch.tensor(5.0), accumulate=True))
    with torch.no_grad():
        try:
            changed = m(feats, 64)
        finally:
            hook.remove()
        ref = m(feats, 64)
    diff = (changed - ref).abs()[0]  # (1024, 64)
    nz_channels = torch.nonzero(diff.amax(dim=1)).flatten().tolist()
    assert nz_channels == [256 + j]
    steps = torch.nonzero(diff[256 + j]).flatten().tolist()
    # linear up-sampling x2: column 9 -> steps 18, 19 and their neighbours 17, 20
    assert steps == [17, 18, 19, 20]
    torch.testing.assert_close(diff[256 + j, 18], torch.tensor(5.0 / 16 * 0.75))  # mean over 16 rows, weight 3/4


def test_rnn_none_ablation() -> None:
    model = _model("resnet18", "cphc", "refine", rnn="none").train()
    out = model(_images(2, 128))
    _check_outputs(out, "refine", 2, 256)
    sum(v.mean() for v in out.values()).backward()
    assert all(p.grad is not None for p in model.parameters())
    model.zero_grad(set_to_none=True)


def test_bad_input_shapes() -> None:
    model = _model("resnet18", "cphc", "initial").eval()
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 100, 200))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.rand(1, 1, 128, 256))


def test_resnet50_hcm_matches_horizonnet_size() -> None:
    # HorizonNet, ResNet-50: 81.6 M = 23.5 M encoder + 45.5 M HCM + 12.6 M LSTM.
    model = _model("resnet50", "hcm", "initial")
    assert count_parameters(model) == pytest.approx(81.6e6, rel=0.01)
    assert count_parameters(model, "encoder") == pytest.approx(23.5e6, rel=0.01)
    assert count_parameters(model, "compression") == pytest.approx(45.5e6, rel=0.01)
    assert count_parameters(model, "rnn") == pytest.approx(12.6e6, rel=0.01)
    assert count_parameters(model, "heads") < 0.1e6
    assert sum(
        count_parameters(model, p) for p in ("encoder", "compression", "rnn", "heads")
    ) == count_parameters(model)
    assert model.compression.out_channels == 1024
    with pytest.raises(ValueError, match="part"):
        count_parameters(model, "decoder")


@pytest.mark.parametrize("compression", ["cphc", "cphc-attn"])
@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_cphc_far_leaner_than_hcm(backbone: str, compression: str) -> None:
    hcm = count_parameters(_model(backbone, "hcm", "initial"), "compression")
    cphc = count_parameters(_model(backbone, compression, "initial"), "compression")
    assert cphc < 0.2 * hcm
    if backbone == "resnet50":
        assert cphc < 1.5e6 and hcm > 40e6


def test_paper_cphc_parameter_count() -> None:
    # Per block: 1x1 conv C_k -> 256 (no bias) + BN (weight, bias): 256 (C_k + 2).
    for backbone, channels in (("resnet18", (64, 128, 256, 512)), ("resnet50", (256, 512, 1024, 2048))):
        expected = sum(256 * (c + 2) for c in channels)
        assert count_parameters(_model(backbone, "cphc", "initial"), "compression") == expected


def _roll_check(model: torch.nn.Module, shift: int) -> None:
    x = _images(1, 128, seed=3)
    with torch.no_grad():
        out = model(x)
        out_rolled = model(torch.roll(x, shifts=shift, dims=3))
    for k in out:
        torch.testing.assert_close(
            out_rolled[k], torch.roll(out[k], shifts=shift, dims=1), atol=1e-5, rtol=1e-5
        )


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_rolling_the_image_rolls_the_outputs(backbone: str, compression: str) -> None:
    # Holds exactly only because every conv / pool / resize wraps in width. The LSTM has
    # a start and an end, so the full check uses the per-step MLP; with the LSTM, the
    # features that enter it must still roll.
    torch.manual_seed(2)
    mlp_model = build_model(backbone=backbone, compression=compression, rnn="none").eval()
    if compression == "cphc-attn":  # the attention convs start at zero: make them matter
        for branch in mlp_model.compression.branches:
            torch.nn.init.normal_(branch.attn.weight)
    _roll_check(mlp_model, 32)
    _roll_check(mlp_model, -96)

    model = _model(backbone, compression, "initial").eval()
    x = _images(1, 128, seed=4)

    def features(img: torch.Tensor) -> torch.Tensor:
        img = (img - model.pixel_mean) / model.pixel_std
        return model.compression(model.encoder(img), img.shape[3] // model.config.step_cols)  # (B, C, S)

    with torch.no_grad():
        f, f_rolled = features(x), features(torch.roll(x, 64, dims=3))
    torch.testing.assert_close(f_rolled, torch.roll(f, 64 // 4, dims=2), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("k", [1, 2, 4, 8])
def test_resize_width_circular_is_wrap_padded_bilinear(k: int) -> None:
    x = torch.randn(2, 5, 3, 8)
    padded = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)  # (2, 5, 3, 10)
    ref = F.interpolate(padded, size=(3, 10 * k), mode="bilinear", align_corners=False)[..., k : 10 * k - k]
    torch.testing.assert_close(resize_width_circular(x, 8 * k), ref)
    torch.testing.assert_close(resize_width_circular(x[:, :, 0], 8 * k), ref[:, :, 0])  # (B, C, w) input
    torch.testing.assert_close(resize_width_circular(x, 2), F.avg_pool2d(x, (1, 4)))
    with pytest.raises(ValueError, match="integer factors"):
        resize_width_circular(x, 12)


@pytest.mark.parametrize(("h", "out_h"), [(3, 8), (2, 8), (16, 8), (5, 3), (8, 8)])
def test_resize_height_is_adaptive_average(h: int, out_h: int) -> None:
    x = torch.randn(2, 4, h, 6)
    torch.testing.assert_close(resize_height(x, out_h), F.adaptive_avg_pool2d(x, (out_h, 6)))


# torchvision's resnet state_dict sizes without fc.weight / fc.bias.
TORCHVISION_KEY_COUNTS = {"resnet18": 120, "resnet34": 216, "resnet50": 318}
TORCHVISION_KEYS = {
    "resnet18": {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.running_var": (64,),
        "layer1.1.conv2.weight": (64, 64, 3, 3),
        "layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "layer2.0.downsample.1.running_mean": (128,),
        "layer4.1.bn2.bias": (512,),
    },
    "resnet34": {
        "layer3.5.conv2.weight": (256, 256, 3, 3),
        "layer4.2.bn2.weight": (512,),
    },
    "resnet50": {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.num_batches_tracked": (),
        "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer1.0.downsample.1.weight": (256,),
        "layer2.0.conv2.weight": (128, 128, 3, 3),
        "layer3.5.conv3.weight": (1024, 256, 1, 1),
        "layer4.2.conv3.weight": (2048, 512, 1, 1),
        "layer4.2.bn3.running_var": (2048,),
    },
}


@pytest.mark.parametrize("backbone", BACKBONES)
def test_state_dict_uses_torchvision_names(backbone: str) -> None:
    encoder = _model(backbone, "cphc", "refine").encoder
    state = encoder.state_dict()
    assert len(state) == TORCHVISION_KEY_COUNTS[backbone]
    for key, shape in TORCHVISION_KEYS[backbone].items():
        assert tuple(state[key].shape) == shape, key
    assert not any(k.startswith(("fc.", "avgpool")) for k in state)
    # layer 1 changes the channels (64 -> 256) only in the bottleneck ResNet
    assert ("layer1.0.downsample.0.weight" in state) == (backbone == "resnet50")
    if backbone == "resnet50":  # torchvision's v1.5 bottleneck: the stride is on the 3x3
        assert encoder.layer2[0].conv1.stride == (1, 1) and encoder.layer2[0].conv2.stride == (2, 2)
    model_keys = _model(backbone, "cphc", "refine").state_dict()
    assert "encoder.layer1.0.conv1.weight" in model_keys
    assert "pixel_mean" not in model_keys  # normalisation is a non-persistent buffer


def _saved_backbone(tmp_path, name: str = "resnet18") -> tuple[ResNet, dict[str, torch.Tensor], str]:
    torch.manual_seed(1)
    src = ResNet(name)
    with torch.no_grad():
        for m in src.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
    state = dict(src.state_dict())
    state["fc.weight"] = torch.zeros(1000, src.channels[-1])  # as torchvision's file has
    state["fc.bias"] = torch.zeros(1000)
    path = tmp_path / f"{name}-imagenet.pth"
    torch.save(state, path)
    return src, state, str(path)


def test_load_backbone_weights_round_trip(tmp_path) -> None:
    src, _, path = _saved_backbone(tmp_path)
    dst = ResNet("resnet18")
    load_backbone_weights(dst, path)
    for k, v in src.state_dict().items():
        torch.testing.assert_close(dst.state_dict()[k], v, msg=k)
    model = build_model(backbone="resnet18", compression="cphc", stage="refine")
    assert load_backbone_weights(model, path) is model.encoder
    torch.testing.assert_close(model.encoder.layer3[1].conv2.weight, src.layer3[1].conv2.weight)


def test_load_backbone_weights_clear_errors(tmp_path) -> None:
    _, state, path = _saved_backbone(tmp_path)
    del state["layer1.0.conv1.weight"]
    state["layer9.0.weight"] = torch.zeros(3)
    state["bn1.weight"] = torch.zeros(32)
    bad = tmp_path / "corrupted.pth"
    torch.save(state, bad)
    with pytest.raises(ValueError) as err:
        load_backbone_weights(ResNet("resnet18"), bad)
    msg = str(err.value)
    for part in (
        "corrupted.pth",
        "missing",
        "layer1.0.conv1.weight",
        "unexpected",
        "layer9.0.weight",
        "bn1.weight",
    ):
        assert part in msg
    # A resnet18 file does not load into a resnet50.
    with pytest.raises(ValueError, match="resnet18-imagenet.pth"):
        load_backbone_weights(ResNet("resnet50"), path)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth"):
        load_backbone_weights(ResNet("resnet18"), garbage)
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        load_backbone_weights(ResNet("resnet18"), tmp_path / "nowhere.pth")


# cphc (the default design) in the default suite; the other two designs in the long suite
@pytest.mark.parametrize("compression", [c if c == "cphc" else pytest.param(c, marks=pytest.mark.long)
                                         for c in COMPRESSIONS])
def test_bf16_autocast_and_channels_last(compression: str) -> None:
    model = _model("resnet18", compression, "initial").eval()
    x = _images(2, 128, seed=5)
    x_cl = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = model(x)
        out_cl = model(x_cl)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out16 = model(x_cl)
    for k in ref:
        torch.testing.assert_close(out_cl[k], ref[k], atol=1e-4, rtol=1e-4)
    _check_outputs(out16, "initial", 2, 256)
    for k in ref:
        assert (out16[k] - ref[k]).abs().max() < 0.1, k

    model.train()  # a bf16 training step reaches every parameter with finite gradients
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x_cl)
    sum(v.mean() for v in out.values()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.zero_grad(set_to_none=True)


def test_config_round_trip_and_validation() -> None:
    model = build_model(stage="refine", backbone="resnet18", compression="hcm", dropout=0.1)
    cfg = model.config
    assert isinstance(cfg, ModelConfig) and cfg.rnn_hidden == 512 and cfg.step_cols == 4
    rebuilt = build_model(ModelConfig(**dataclasses.asdict(cfg)))
    assert rebuilt.config == cfg
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {
        k: v.shape for k, v in model.state_dict().items()
    }
    rebuilt.load_state_dict(model.state_dict())
    assert build_model(cfg, stage="initial").config.stage == "initial"
    assert isinstance(build_model(ModelConfig(backbone="resnet18")).compression, CPHC)
    assert isinstance(build_model(backbone="resnet18", compression="cphc-attn").compression, CPHCAttn)
    assert isinstance(model.compression, HCM)

    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.stage = "initial"  # type: ignore[misc]
    with pytest.raises(TypeError, match="unknown model option"):
        build_model(backbone="resnet18", hidden=3)
    with pytest.raises(TypeError):
        ModelConfig(**{"bogus": 1})
    with pytest.raises(TypeError):
        build_model({"stage": "initial"})  # type: ignore[arg-type]
    for bad in (
        {"backbone": "resnet101"},
        {"stage": "final"},
        {"compression": "ehc"},
        {"rnn": "gru"},
        {"rnn_hidden": 0},
        {"step_cols": 3},
        {"dropout": 1.5},
        {"sigma_min": 0.0},
        {"compression": "cphc-attn", "cphc_mid_channels": 130},
        {"compression": "CPHC"},
        {"hcm_ref_height": 500},
    ):
        with pytest.raises(ValueError):
            build_model(**bad)


def test_checkpoint_of_the_former_cphc_name_loads_as_cphc_attn(tmp_path) -> None:
    # Checkpoints saved when the attention design was called "cphc" carry attn weights,
    # which the paper CPHC never has: they load as cphc-attn, with the same outputs.
    from u2rle.train import model_from_checkpoint

    old = _model("resnet18", "cphc-attn", "refine").eval()
    cfg = {**dataclasses.asdict(old.config), "compression": "cphc"}
    torch.save({"state_dict": old.state_dict(), "model_config": cfg}, tmp_path / "old.pt")
    loaded, _ = model_from_checkpoint(tmp_path / "old.pt")
    assert loaded.config.compression == "cphc-attn" and isinstance(loaded.compression, CPHCAttn)
    x = _images(1, 64, seed=9)
    with torch.no_grad():
        for k, v in old(x).items():
            torch.testing.assert_close(loaded(x)[k], v)
    # a paper-CPHC checkpoint keeps its name
    new = _model("resnet18", "cphc", "refine")
    torch.save({"state_dict": new.state_dict(), "model_config": dataclasses.asdict(new.config)}, tmp_path / "new.pt")
    assert isinstance(model_from_checkpoint(tmp_path / "new.pt")[0].compression, CPHC)


@pytest.mark.parametrize("backbone", ["resnet18", "efficientnet-lite0"])
def test_fold_batchnorm_keeps_the_function_and_removes_every_bn(backbone):
    import copy

    from u2rle.model.fuse import fold_batchnorm

    torch.manual_seed(0)
    m = build_model(ModelConfig(stage="initial", backbone=backbone, compression="cphc", rnn_hidden=16)).eval()
    for mod in m.modules():  # non-trivial statistics, so a wrong fold shows
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.normal_(0, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.normal_(0, 0.2)
    n_bn = sum(isinstance(x, torch.nn.BatchNorm2d) for x in m.modules())
    folded = copy.deepcopy(m)
    assert fold_batchnorm(folded) == n_bn  # ResNet-18: 20, Lite0: 1 + 47, CPHC: 4
    assert not any(isinstance(x, torch.nn.BatchNorm2d) for x in folded.modules())
    x = torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        ref, got = m(x), folded(x)
    for k in ref:
        assert torch.allclose(ref[k], got[k], atol=1e-5, rtol=1e-5), k
    m.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        fold_batchnorm(m)


@pytest.mark.parametrize("compression", ["cphc", "hcm"])
def test_fuse_pointwise_is_the_folded_model(compression):
    import copy

    from u2rle.model.fuse import FusedConv2d, fold_batchnorm, fuse_pointwise, pointwise_fusion_available

    if not pointwise_fusion_available():
        pytest.skip("torch without oneDNN")
    torch.manual_seed(0)
    m = build_model(ModelConfig(stage="initial", backbone="resnet18", compression=compression, rnn_hidden=16)).eval()
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.normal_(0, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.bias.data.normal_(0, 0.2)
    n_folded = fold_batchnorm(m)
    x = torch.rand(2, 3, 64, 128)
    # fp32 post-ops: the same function as the folded layers (padding, wrap, stride, residual)
    f32 = copy.deepcopy(m)
    assert fuse_pointwise(f32, torch.float32) == n_folded  # every folded conv is followed by a ReLU or the add
    assert not any(type(x) is torch.nn.ReLU for x in f32.encoder.modules())
    assert sum(isinstance(x, FusedConv2d) for x in f32.modules()) == n_folded
    with torch.no_grad():
        ref, got = m(x), f32(x)
        feats = f32.encoder(x)
        rolled = f32.encoder(torch.roll(x, 32, dims=-1))  # the wrap-around padding survives fusion
    for k in ref:
        assert torch.allclose(ref[k], got[k], atol=1e-4, rtol=1e-4), k
    for f, r in zip(feats, rolled, strict=True):
        shift = 32 * f.shape[-1] // x.shape[-1]
        assert torch.allclose(torch.roll(f, shift, dims=-1), r, atol=1e-4)
    with torch.no_grad():  # a used model (its weights reordered for oneDNN) still copies, and a batch of 1 runs
        assert torch.allclose(copy.deepcopy(f32)(x[:1])["floor"], ref["floor"][:1], atol=1e-4)
    # bf16: within bf16 rounding of the autocast forward, channels-last or not; refused with a
    # clear error on a CPU without oneDNN's bf16 instructions
    b16 = copy.deepcopy(m)
    if not pointwise_fusion_available(dtype=torch.bfloat16):
        with pytest.raises(RuntimeError, match="bf16 instructions"):
            fuse_pointwise(b16, torch.bfloat16)
    else:
        fuse_pointwise(b16, torch.bfloat16)
        for cl in (False, True):
            xi = x.contiguous(memory_format=torch.channels_last) if cl else x
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                want, have = m(xi), b16(xi)
            for k in want:
                err = (want[k].float() - have[k].float()).abs().max().item()
                assert err < 0.05 * (1 + want[k].float().abs().max().item()), (k, cl, err)
    m.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        fuse_pointwise(m)


def test_mean_height_is_mean_to_the_bit():
    from u2rle.model.compression import mean_height

    torch.manual_seed(1)
    x = torch.randn(2, 16, 32, 48)
    assert torch.equal(mean_height(x), x.mean(dim=2))  # fp32: the reference reduction itself
    for dt in (torch.bfloat16, torch.float16):
        y = x.to(dt).contiguous(memory_format=torch.channels_last)
        assert mean_height(y).dtype == dt
        assert torch.equal(mean_height(y), y.mean(dim=2)), dt


@pytest.mark.parametrize("compression,rnn", [("cphc", "lstm"), ("hcm", "none")])
def test_checkpoint_loads_with_its_own_tensors_and_the_same_outputs(tmp_path, compression, rnn) -> None:
    # model_from_checkpoint must give back the saved network exactly (BatchNorm statistics,
    # LSTM weights), with the constant buffers in place, and refuse a checkpoint lacking a weight.
    from u2rle.train import model_from_checkpoint

    torch.manual_seed(3)
    saved = build_model(backbone="resnet18", compression=compression, rnn=rnn, rnn_hidden=32).eval()
    with torch.no_grad():  # BatchNorm statistics that differ from a fresh model's
        for m in saved.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    torch.save({"state_dict": saved.state_dict(), "model_config": dataclasses.asdict(saved.config)},
               tmp_path / "m.pt")
    loaded, _ = model_from_checkpoint(tmp_path / "m.pt")
    tensors = [*loaded.parameters(), *loaded.buffers()]
    assert tensors and all(t.device.type == "cpu" and not t.is_meta for t in tensors)
    torch.testing.assert_close(loaded.pixel_mean, saved.pixel_mean, rtol=0, atol=0)
    x = _images(2, 64, seed=4)
    with torch.no_grad():
        want, got = saved(x), loaded(x)
    for k, v in want.items():
        assert torch.equal(got[k], v), k
    sd = saved.state_dict()
    sd.pop(next(k for k in sd if k.startswith("heads")))
    torch.save({"state_dict": sd, "model_config": dataclasses.asdict(saved.config)}, tmp_path / "short.pt")
    with pytest.raises(ValueError, match=r"short\.pt: weights do not match"):
        model_from_checkpoint(tmp_path / "short.pt")
