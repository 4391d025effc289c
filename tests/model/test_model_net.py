"""NBFNet: shapes, unit features, the head's starting point, the backbone-weights loader."""

import warnings

import pytest
import torch

from nbf.body.rotations import rot6d_to_matrix
from nbf.model import NBFNet, NetConfig, UNet, load_backbone_weights
from nbf.model.head import MEAN_CAM_SCALE
from nbf.model.resnet import ResNet, build_resnet

warnings.filterwarnings("ignore", message="nbf.model: torchvision does not import")


def _torchvision_ok() -> bool:
    try:
        import torchvision.models  # noqa: F401
        return True
    except Exception:
        return False


@pytest.mark.parametrize("stages", [4, 3])
def test_forward_shapes_and_unit_features(stages):
    torch.manual_seed(0)
    net = NBFNet(NetConfig(feature_dim=8, encoder_stages=stages, head_hidden=32)).eval()
    with torch.no_grad():
        out = net(torch.randn(2, 3, 64, 64))
    assert out.features.shape == (2, 8, 16, 16)  # stride 4
    assert out.pose6d.shape == (2, 24, 6) and out.betas.shape == (2, 10) and out.cam.shape == (2, 3)
    # float32 normalisation: norms 1 to rounding
    assert torch.allclose(out.features.norm(dim=1), torch.ones(2, 16, 16), atol=1e-5)
    R = rot6d_to_matrix(out.pose6d)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)
    # the head starts near its mean: small output layers (gain 0.01), three iterations
    assert torch.allclose(out.cam[:, 0], torch.full((2,), MEAN_CAM_SCALE), atol=0.2)


def test_head_grid_pools_cells_in_channel_major_order():
    from nbf.model.head import IterativeRegressor

    torch.manual_seed(3)
    maps = [torch.randn(2, 5, 8, 8), torch.randn(2, 3, 16, 16)]
    one = IterativeRegressor((5, 3), hidden=16, grid=1)
    # grid 1 is the global mean, the input of every network trained before head_grid
    assert torch.allclose(one.pool(maps), torch.cat([m.mean(dim=(2, 3)) for m in maps], 1))
    two = IterativeRegressor((5, 3), hidden=16, grid=2)
    got = two.pool(maps)
    assert got.shape == (2, (5 + 3) * 4)
    # independent reference: quadrant means by slicing, cells row-major within each channel
    want = []
    for m in maps:
        h = m.shape[-1] // 2
        q = [m[..., :h, :h], m[..., :h, h:], m[..., h:, :h], m[..., h:, h:]]
        want.append(torch.stack([c.mean(dim=(2, 3)) for c in q], dim=-1).flatten(1))
    # float32 means of 16–64 values: rounding ~1e-7
    assert torch.allclose(got, torch.cat(want, 1), atol=1e-6)
    assert two.mlp[0].in_features == (5 + 3) * 4 + 24 * 6 + 10 + 3
    with pytest.raises(ValueError, match="grid"):
        IterativeRegressor((5,), grid=0)


def test_head_grid_survives_the_file_config():
    from dataclasses import asdict

    from nbf.model.net import net_config_from_dict

    cfg = NetConfig(feature_dim=8, encoder_stages=3, head_hidden=16, head_grid=2)
    back = net_config_from_dict(asdict(cfg))
    assert back.head_grid == 2 and NBFNet(back).head.grid == 2
    # files written before the field existed read as the global pool
    old = asdict(cfg)
    del old["head_grid"]
    assert net_config_from_dict(old).head_grid == 1


def test_input_size_checked():
    net = NBFNet(NetConfig(feature_dim=4, head_hidden=16))
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.randn(1, 3, 48, 48))


def test_backbone_weights_roundtrip(tmp_path):
    torch.manual_seed(1)
    donor = build_resnet(18)  # a torchvision-format ResNet-18 state dict, classifier included
    path = tmp_path / "resnet18.pth"
    torch.save(donor.state_dict(), path)
    torch.manual_seed(2)
    unet = UNet(18, 8)
    load_backbone_weights(unet, path)
    got = unet.backbone.state_dict()
    for k, v in donor.state_dict().items():
        if not k.startswith("fc."):
            assert torch.equal(got[k], v), k
    # the config route loads the same file
    net = NBFNet(NetConfig(feature_dim=8, head_hidden=16, backbone_weights=str(path)))
    assert torch.equal(net.unet.backbone.conv1.weight, donor.conv1.weight)


def test_backbone_weights_mismatch_is_a_clear_error(tmp_path):
    path = tmp_path / "resnet34.pth"
    torch.save(ResNet(34).state_dict(), path)
    with pytest.raises(ValueError, match="do not match a torchvision ResNet-18.*missing|unexpected"):
        load_backbone_weights(UNet(18, 8), path)
    sd = ResNet(18).state_dict()
    sd["conv1.weight"] = sd["conv1.weight"][:32]
    torch.save(sd, path)
    with pytest.raises(ValueError, match="of another shape.*conv1.weight"):
        load_backbone_weights(UNet(18, 8), path)
    (tmp_path / "junk.pth").write_bytes(b"not a state dict")
    with pytest.raises(ValueError, match="not a readable torch state dict"):
        load_backbone_weights(UNet(18, 8), tmp_path / "junk.pth")


@pytest.mark.skipif(not _torchvision_ok(), reason="torchvision does not import here")
def test_twin_matches_torchvision():
    import torchvision.models as tvm
    torch.manual_seed(3)
    tv = tvm.resnet50(weights=None).state_dict()
    torch.manual_seed(3)
    twin = ResNet(50).state_dict()
    assert list(tv) == list(twin)
    assert all(torch.equal(tv[k], twin[k]) for k in tv)


def test_the_shipped_network_loads_and_says_how_it_was_trained():
    """The file in the package is a complete network: it loads by default, its bank has the
    shape its NBV settings name, it maps a shipped demo crop to unit features on the 80 × 80
    map, and it carries its training configuration."""
    from nbf.data.demo_samples import load_samples
    from nbf.model import load_pretrained
    from nbf.model.net import PRETRAINED_PATH

    if not PRETRAINED_PATH.is_file():
        pytest.skip("this checkout ships no network")
    blob = torch.load(PRETRAINED_PATH, weights_only=True)
    net, bank = load_pretrained()
    nbv = blob["nbv"]
    assert bank.features.shape == (nbv["num_kernels"], nbv["num_orientations"],
                                   blob["net_config"]["feature_dim"])
    # the step it was exported at, within the schedule its record names (a run may ship
    # stopped before its schedule's end; the model card says where)
    assert 0 < blob["step"] <= blob["train_config"]["steps"]
    image = torch.from_numpy(load_samples()[0]["image"]).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out = net.eval()(image)
    assert out.features.shape[-2:] == (80, 80)
    # bf16 weights, float32 normalisation: unit norm to float32 rounding
    assert torch.allclose(out.features.norm(dim=1), torch.ones(1, 80, 80), atol=1e-4)
    assert torch.isfinite(out.pose6d).all() and torch.isfinite(out.betas).all()


def test_context_stage_lets_every_cell_see_every_other():
    """The global-context stage: shapes kept, and a cell's output depends on the farthest
    cell's input (a 1 × 1 or 3 × 3 layer would give exactly zero there)."""
    from nbf.model.context import GlobalContext

    torch.manual_seed(4)
    ctx = GlobalContext(channels=16, dim=8, layers=1, heads=2)
    x = torch.randn(2, 16, 5, 6, requires_grad=True)
    y = ctx(x)
    assert y.shape == x.shape
    y[:, :, 0, 0].sum().backward()
    assert x.grad[:, :, 4, 5].abs().sum() > 0
    # each image's tokens attend only within the image
    x2 = x.detach().clone()
    x2[1] += 1.0
    assert torch.equal(ctx(x2)[0], ctx(x.detach())[0])
    with pytest.raises(ValueError, match="multiple of 4"):
        GlobalContext(16, dim=6, heads=2)
    with pytest.raises(ValueError, match="context heads"):
        GlobalContext(16, dim=8, heads=3)


def test_sinusoidal_position_tells_cells_apart():
    from nbf.model.context import sinusoidal_position

    p = sinusoidal_position(4, 5, 16)
    assert p.shape == (20, 16)
    # row half and column half are (sin, cos) pairs: each pair has norm 1
    pairs = torch.stack([p[:, :4], p[:, 4:8]], -1)
    assert torch.allclose(pairs.norm(dim=-1), torch.ones(20, 4), atol=1e-6)  # float32 sin/cos
    # no two cells share an encoding
    d = torch.cdist(p, p) + torch.eye(20)
    assert d.min() > 0.1
    # row-major: cells of the same row share the row half
    assert torch.equal(p[0, :8], p[4, :8]) and not torch.equal(p[0, :8], p[5, :8])


def test_context_network_shapes_and_old_files_keep_their_keys():
    from dataclasses import asdict

    from nbf.model.net import net_config_from_dict

    torch.manual_seed(5)
    cfg = NetConfig(feature_dim=8, head_hidden=16, context_layers=1, context_dim=16,
                    context_heads=2)
    net = NBFNet(cfg).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, 64, 64))
    assert out.features.shape == (1, 8, 16, 16)
    assert any(k.startswith("unet.context.") for k in net.state_dict())
    # a network without the stage has no context keys, so files written before it load strictly
    plain = NBFNet(NetConfig(feature_dim=8, head_hidden=16))
    assert not any("context" in k for k in plain.state_dict())
    old = asdict(NetConfig(feature_dim=8, head_hidden=16))
    for k in ("context_layers", "context_dim", "context_heads"):
        del old[k]
    assert net_config_from_dict(old).context_layers == 0
    assert net_config_from_dict(asdict(cfg)) == cfg


def test_the_context_network_ships_within_40_mb_and_loads_back(tmp_path):
    """The big run's architecture, written as export_pretrained writes it (bf16), fits the
    package's 40 MB and loads through load_pretrained with its context stage."""
    from dataclasses import asdict
    from pathlib import Path

    from nbf.model import FeatureBank, load_pretrained
    from nbf.model.net import PRETRAINED_FORMAT
    from nbf.train.config import NBVSettings, config_to_dict, load_config

    assets = Path(__file__).resolve().parents[2] / "python/nbf/model/assets"
    cfg = load_config(assets / "nbf_net_context_train.toml")
    assert cfg.model.context_layers > 0 and cfg.model.encoder_stages == 4
    torch.manual_seed(6)
    net = NBFNet(cfg.model).eval()
    n = cfg.nbv
    bank = FeatureBank(n.num_kernels, n.num_orientations, cfg.model.feature_dim)
    cast = lambda sd: {k: v.bfloat16() if v.is_floating_point() else v for k, v in sd.items()}  # noqa
    path = tmp_path / "net.pt"
    torch.save({"format": PRETRAINED_FORMAT, "net_config": config_to_dict(cfg)["model"],
                "net": cast(net.state_dict()), "bank": cast(bank.state_dict()), "step": 1,
                "nbv": asdict(NBVSettings()), "train_config": config_to_dict(cfg)}, path)
    assert path.stat().st_size <= 40e6, path.stat().st_size
    back, _ = load_pretrained(path)
    assert back.config.context_layers == cfg.model.context_layers
    ref = NBFNet(cfg.model).eval()
    ref.load_state_dict({k: v.float() for k, v in cast(net.state_dict()).items()})
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        # the same bf16-rounded weights in float32 both ways: equal
        assert torch.equal(back(x).features, ref(x).features)


def test_decoder_context_off_keeps_the_shipped_keys_and_on_starts_as_off():
    """decoder_context off (the default) builds exactly the state-dict keys and shapes of the
    network without the option (the shipped file's); on, it adds only ``unet.attend.*``, and
    with its zero-initialised output projections the features equal the off network's."""
    from dataclasses import replace

    from nbf.model.net import net_config_from_dict

    cfg = NetConfig(feature_dim=8, head_hidden=16, context_layers=1, context_dim=16,
                    context_heads=2)
    assert cfg.decoder_context is False
    torch.manual_seed(7)
    off = NBFNet(cfg).eval()
    shapes = {k: tuple(v.shape) for k, v in off.state_dict().items()}
    # the names the network had before the option: backbone, context, decoder, head
    assert not any(".attend." in k for k in shapes)
    on = NBFNet(replace(cfg, decoder_context=True)).eval()
    extra = set(on.state_dict()) - set(shapes)
    assert extra and all(k.startswith("unet.attend.") for k in extra)
    assert {k: tuple(v.shape) for k, v in on.state_dict().items() if k in shapes} == shapes
    missing, unexpected = on.load_state_dict(off.state_dict(), strict=False)
    assert set(missing) == extra and not unexpected
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        # zero output projections: the residual adds exactly 0.0, the same float32 ops run
        assert torch.equal(on(x).features, off(x).features)
    # a file of the option's era without the key reads as off; the option round-trips
    d = {k: v for k, v in cfg.__dict__.items() if k != "decoder_context"}
    assert net_config_from_dict(d).decoder_context is False
    with pytest.raises(ValueError, match="decoder_context needs context_layers"):
        NBFNet(NetConfig(feature_dim=8, head_hidden=16, decoder_context=True))


def test_decoder_context_lets_a_stride_4_pixel_see_a_far_corner():
    """The cross-attention reads every token and no other pixel: a pixel's output depends on
    the farthest cell's token and not on its neighbour pixels (1 × 1 projections). In the
    network, with its output projections moved from zero as training does, a stride-4 feature
    pixel's input-gradient energy in the far corner of the crop grows over the same network
    with them at zero (the option wired into the forward, its path reaching the corner)."""
    from nbf.model.context import DecoderContext

    torch.manual_seed(8)
    m = DecoderContext(8, 16, heads=2, zero_init=False)
    x = torch.randn(2, 8, 6, 6, requires_grad=True)
    tokens = torch.randn(2, 9, 16, requires_grad=True)
    y = m(x, tokens, (3, 3))
    assert y.shape == x.shape
    y[:, :, 0, 0].sum().backward()
    assert tokens.grad[:, -1].abs().sum() > 0
    assert x.grad[:, :, 0, 0].abs().sum() > 0 and x.grad[:, :, 1:, :].abs().sum() == 0
    assert x.grad[:, :, 0, 1:].abs().sum() == 0
    with pytest.raises(ValueError, match="multiple of 4"):
        DecoderContext(6, 16, heads=2)

    cfg = NetConfig(feature_dim=8, head_hidden=16, context_layers=1, context_dim=16,
                    context_heads=2, decoder_context=True)
    torch.manual_seed(9)
    net = NBFNet(cfg).eval()
    for m in net.unet.attend:
        m.out.reset_parameters()
    image = torch.randn(1, 3, 128, 128, requires_grad=True)
    out = net(image)
    assert out.features.shape == (1, 8, 32, 32)
    out.features[0, :, 0, 0].sum().backward()
    corner = image.grad[0, :, 96:, 96:].pow(2).sum()
    image.grad = None
    for m in net.unet.attend:
        torch.nn.init.zeros_(m.out.weight)
        torch.nn.init.zeros_(m.out.bias)
    net(image).features[0, :, 0, 0].sum().backward()
    assert image.grad[0, :, 96:, 96:].pow(2).sum() < corner


def test_the_decoder_context_network_traces_as_one_graph():
    """The GPU run compiles the network (``compile = true``): with decoder_context on it must
    trace without a graph break and compute what eager does."""
    torch.manual_seed(10)
    net = NBFNet(NetConfig(feature_dim=8, head_hidden=16, head_grid=2, context_layers=1,
                           context_dim=16, context_heads=2, decoder_context=True))
    for m in net.unet.attend:
        m.out.reset_parameters()  # a live branch, as after training
    x = torch.randn(2, 3, 64, 64)
    ref = net(x)
    out = torch.compile(net, backend="aot_eager", fullgraph=True, dynamic=False)(x)
    # the same float32 operations, traced: equal to rounding (BatchNorm in train mode)
    assert torch.allclose(out.features, ref.features, atol=1e-5)
    out.features.sum().backward()
    assert net.unet.attend[-1].out.weight.grad is not None
