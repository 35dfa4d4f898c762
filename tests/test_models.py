"""Every registered model builds, runs forward + backward, and matches its published size."""
import numpy as np
import pytest
import torch

from minkunext import embed_clouds
from minkunext.data.toy import street_batch
from minkunext.models import (CheckpointError, MinkNeXtBlock, create_model, list_models,
                              load_pretrained, model_config, model_entry, save_checkpoint)
from minkunext.sparse import LayerNorm, collate

from conftest import random_cells

SMALL = dict(planes=(8, 8, 16, 16, 12, 12, 8, 8), init_dim=8, descriptor_dim=16)


def small_overrides(name):
    if name.startswith("minkunext"):
        return dict(SMALL)
    if name == "minkloc3dv2":
        return dict(planes=(8, 16, 8, 8), descriptor_dim=16)
    return dict(planes=(8, 8, 8), descriptor_dim=16)


def numel(model):
    return sum(p.numel() for p in model.parameters())


def test_minkunext_parameter_count():
    assert numel(create_model("minkunext")) == 39_764_449


@pytest.mark.parametrize("name,low,high", [("minkloc3dv2", 2.6e6, 2.7e6), ("minkloc3d", 1.0e6, 1.1e6)])
def test_peer_parameter_counts(name, low, high):
    assert low <= numel(create_model(name)) <= high


@pytest.mark.parametrize("name", [n for n in list_models() if "baseline" not in model_entry(n).tags])
def test_every_model_forward_backward(name):
    torch.manual_seed(0)
    model = create_model(name, **small_overrides(name))
    x = collate(street_batch(3, 512, seed=1), 0.01)
    out = model(x)
    assert out.shape == (3, model.descriptor_dim)
    assert torch.isfinite(out).all()
    out.sum().backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("name", [n for n in list_models() if "baseline" not in model_entry(n).tags])
def test_inference_in_place_equals_the_graph_path(name):
    """Inference (no gradient) overwrites norm outputs in place (activations, residual sums):
    descriptors equal those of the same eval-mode forward with autograd recording (no in-place),
    for every model and every block kind."""
    torch.manual_seed(0)
    model = create_model(name, **small_overrides(name)).eval()
    x = collate(street_batch(3, 512, seed=1), 0.01)
    graph = model(x)
    assert graph.requires_grad
    with torch.no_grad():
        fast = model(collate(street_batch(3, 512, seed=1), 0.01))
    assert torch.allclose(fast, graph.detach(), rtol=1e-5, atol=1e-6)


# The paper's Oxford AR@1 along its ablation path, and sizes (REFERENCE.md), as literals.
PAPER_OXFORD_AR1 = {"minkunext": 97.5, "minkunext-ablation-g1.1": 92.2,
                    "minkunext-ablation-g1.3": 92.8, "minkunext-ablation-g2.2": 93.3,
                    "minkunext-ablation-g3.2": 96.3, "minkunext-ablation-g4": 92.8,
                    "minkunext-ablation-r3.2": 97.0, "minkunext-ablation-r4": 97.4,
                    "minkunext-ablation-r5.3": 97.5, "minkloc3dv2": 96.3}
ABLATION_STEPS = ["g1.1", "g1.2", "g1.3", "g2.1", "g2.2", "g3.1", "g3.2", "g4", "r1", "r2", "r3.1",
                  "r3.2", "r4", "r5.1", "r5.2", "r5.3"]


def test_registry_paper_numbers_match_the_reference():
    assert list_models("ablation") == sorted(f"minkunext-ablation-{s}" for s in ABLATION_STEPS)
    for name in list_models():
        assert model_entry(name).oxford_ar1 == PAPER_OXFORD_AR1.get(name), name
    assert model_entry("minkunext").published_params == 39_764_449
    assert model_entry("minkloc3dv2").published_params == 2_660_000


def test_ablation_configs_follow_the_paper():
    """The knobs each step of the path turns (REFERENCE.md, "Ablation variants")."""
    cfg = {s: model_config(f"minkunext-ablation-{s}") for s in ABLATION_STEPS}
    assert cfg["g1.1"]["layers"] == (2, 3, 4, 6, 2, 2, 2, 2) and cfg["g1.2"]["layers"] == (2,) * 8
    assert [cfg[s]["planes"][4:] for s in ("g1.3", "g2.1", "g2.2")] == [
        (128, 128, 96, 96), (128, 128, 128, 128), (192, 192, 128, 128)]
    assert [cfg[s]["num_skips"] for s in ("g2.2", "g3.1", "g3.2")] == [4, 2, 3]
    assert (cfg["g4"]["stem_kernel"], cfg["g4"]["stem_stride"]) == (4, 4)
    assert [cfg[s]["block"] for s in ("g3.2", "r1", "r2")] == ["basic", "bottleneck", "minknext"]
    assert cfg["r3.2"]["block_options"]["activation"] == "gelu"
    assert cfg["r4"]["block_options"]["norm"] == "layer"
    assert [cfg[s]["block_options"]["first_kernel"] for s in ("r5.1", "r5.2", "r5.3")] == [5, 7, 1]
    assert cfg["r5.3"] == model_config("minkunext")


def test_unknown_name_and_bad_override():
    with pytest.raises(ValueError, match="known models: .*minkunext"):
        create_model("nope")
    with pytest.raises(ValueError, match="'num_top_down'.*do not apply"):
        create_model("minkunext", num_top_down=3)


def test_empty_cloud_is_an_error():
    model = create_model("minkunext", **SMALL)
    clouds = street_batch(2, 256)
    x = collate([clouds[0], np.zeros((0, 3)), clouds[1]], 0.01)
    with pytest.raises(ValueError, match=r"batch items \[1\] have no cells"):
        model(x)
    with pytest.raises(ValueError, match=r"clouds\[1\]: has no points"):
        embed_clouds(model, [clouds[0], np.zeros((0, 3))])


def _dense_conv(coords, feats, weight, k):
    """Reference submanifold conv: out[o] = sum_i in[o + offset_i] @ W[i], offsets x fastest."""
    r = (k - 1) // 2
    rows = {tuple(c): n for n, c in enumerate(coords.tolist())}
    out = torch.zeros(len(coords), weight.shape[2], dtype=feats.dtype)
    for i in range(k ** 3):
        off = (i % k - r, (i // k) % k - r, i // (k * k) - r)
        for o, c in enumerate(coords.tolist()):
            src = rows.get((c[0], c[1] + off[0], c[2] + off[1], c[3] + off[2]))
            if src is not None:
                out[o] += feats[src] @ weight[i]
    return out


def _minknext_reference(blk, x):
    """The MinkNeXt block of REFERENCE.md written out with dense ops from the block's weights."""
    from torch.nn import functional as F
    c = x.coords

    def ln(m, f):
        return F.layer_norm(f, (f.shape[1],), m.weight, m.bias, m.eps)

    y = F.gelu(ln(blk.norm, x.feats @ blk.conv.weight[0]))
    y = F.gelu(ln(blk.norm1, _dense_conv(c, y, blk.pwconv1.weight, 3)))
    y = ln(blk.norm2, _dense_conv(c, y, blk.pwconv2.weight, 3))
    if blk.downsample is None:
        res = x.feats
    else:
        res = blk.downsample[1].bn(x.feats @ blk.downsample[0].weight[0])
    return F.gelu(y + res)


@pytest.mark.parametrize("cin", [8, 16])
def test_minknext_block_equals_a_dense_reference(cin):
    torch.manual_seed(0)
    blk = MinkNeXtBlock(cin, 16).double().eval()
    assert tuple(blk.conv.weight.shape) == (1, cin, 16)
    assert tuple(blk.pwconv1.weight.shape) == (27, 16, 64)
    assert tuple(blk.pwconv2.weight.shape) == (27, 64, 16)
    assert (blk.downsample is None) == (cin == 16)
    with torch.no_grad():
        for m in blk.modules():  # non-trivial norm parameters and running statistics
            if isinstance(m, (torch.nn.BatchNorm1d, LayerNorm)):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
    x = random_cells(np.random.default_rng(0), (30, 25), extent=3, channels=cin)
    with torch.no_grad():
        out = blk(x)
        ref = _minknext_reference(blk, x)
    assert out.cset is x.cset
    assert torch.allclose(out.feats, ref, rtol=1e-10, atol=1e-12)


def test_pooling_is_in_batch_order():
    model = create_model("minkunext", **SMALL).eval()
    clouds = street_batch(3, 400, seed=2)
    with torch.no_grad():
        together = model(collate(clouds, 0.01))
        alone = torch.cat([model(collate([c], 0.01)) for c in clouds])
    assert torch.allclose(together, alone, atol=1e-5)


def test_embed_clouds_shape_and_determinism():
    model = create_model("minkunext", **SMALL)
    clouds = street_batch(5, 300, seed=3)
    a = embed_clouds(model, clouds, batch_size=2)
    b = embed_clouds(model, clouds, batch_size=5)
    assert a.shape == (5, 16) and np.allclose(a, b, atol=1e-5)
    assert model.training  # mode restored


def _authors_layout(model):
    """Our state_dict written in the authors' MinkowskiEngine key layout, plus the unused modules."""
    sd = {}
    for k, v in model.state_dict().items():
        if k.endswith(".weight") and v.dim() == 3:
            k = k[: -len(".weight")] + ".kernel"
            if v.shape[0] == 1:
                v = v[0]  # k=1 kernels are 2-D in MinkowskiEngine
        sd[k] = v.clone()
    p6 = sd["block7.0.conv.kernel"].shape[-1]
    init = sd["conv0p1s1.kernel"].shape[-1]
    sd["convtr7p2s2.kernel"] = torch.randn(8, p6, p6)
    for s in ("weight", "bias", "running_mean", "running_var"):
        sd[f"bntr7.bn.{s}"] = torch.rand(p6)
    sd["bntr7.bn.num_batches_tracked"] = torch.tensor(0)
    sd["block8.0.conv.kernel"] = torch.randn(p6 + init, p6)
    return sd


def test_authors_key_count_full_size():
    sd = _authors_layout(create_model("minkunext"))
    assert len(sd) >= 150
    assert tuple(sd["conv0p1s1.kernel"].shape) == (125, 1, 32)
    assert tuple(sd["block1.0.conv.kernel"].shape) == (32, 32)
    assert tuple(sd["block1.0.pwconv1.kernel"].shape) == (27, 32, 128)
    assert "block1.0.downsample.0.kernel" not in sd and "block2.0.downsample.0.kernel" in sd
    assert tuple(sd["final.kernel"].shape) == (128, 512) and tuple(sd["final.bias"].shape) == (1, 512)


def test_load_authors_state_dict_width_reduced():
    torch.manual_seed(0)
    src = create_model("minkunext", planes=(8, 12, 16, 24, 20, 20, 12, 12), init_dim=8,
                       descriptor_dim=24)
    with torch.no_grad():
        for m in src.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
        src.GeM_pool.p.fill_(2.5)
    sd = _authors_layout(src)
    model = load_pretrained(sd)
    assert model.descriptor_dim == 24
    clouds = street_batch(2, 300, seed=4)
    assert np.allclose(embed_clouds(model, clouds), embed_clouds(src, clouds), atol=1e-6)


def test_load_authors_errors():
    sd = _authors_layout(create_model("minkunext", **SMALL))
    bad = dict(sd)
    del bad["block3.0.norm.weight"]
    bad["extra.kernel"] = torch.zeros(1)
    bad["block2.0.pwconv1.kernel"] = torch.zeros(27, 3, 3)
    with pytest.raises(CheckpointError) as e:
        load_pretrained(bad)
    msg = str(e.value)
    assert "missing (1): block3.0.norm.weight" in msg and "extra.weight" in msg
    assert "wrongly shaped" in msg and "block2.0.pwconv1.weight" in msg
    with pytest.raises(CheckpointError, match="not a MinkUNeXt"):
        load_pretrained({"foo": torch.zeros(1)})


def test_own_checkpoint_roundtrip(tmp_path):
    model = create_model("minkloc3d", **small_overrides("minkloc3d"))
    path = tmp_path / "m.pt"
    save_checkpoint(model, path)
    again = load_pretrained(path)
    assert again.model_name == "minkloc3d"
    clouds = street_batch(2, 200, seed=5)
    assert np.allclose(embed_clouds(model, clouds), embed_clouds(again, clouds), atol=1e-6)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_pretrained(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_pretrained(tmp_path / "missing.pt")


@pytest.mark.parametrize("block", [None, 3 * 5])
def test_gem_gradients_equal_autograd_pow(monkeypatch, block):
    """GeM's fused clamp-pow-mean (per segment, in blocks of rows: whole, or 3 rows) and its
    backward equal autograd through ``clamp(x, eps).pow(p).mean(0)`` per segment."""
    import torch
    from minkunext.models import gem
    if block:
        monkeypatch.setattr(gem, "_BLOCK_ELEMENTS", block)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, 5, dtype=torch.float64, generator=gen)
    x[0, 0] = 1e-9  # below eps: clamped, no gradient
    p = torch.tensor([2.7], dtype=torch.float64, requires_grad=True)
    x.requires_grad_(True)

    def fused(a, b):
        return gem._ClampPowMean.apply(b, 1e-6, torch.float64, a[:40], a[40:])

    def plain(a, b):
        return torch.stack([s.clamp(min=1e-6).pow(b).mean(0) for s in (a[:40], a[40:])])
    assert torch.autograd.gradcheck(fused, (x, p))
    g = torch.randn(2, 5, dtype=torch.float64, generator=gen)
    out = fused(x, p)
    (out * g).sum().backward()
    got = (out.detach(), x.grad.clone(), p.grad.clone())
    x.grad = p.grad = None
    ref = plain(x, p)
    (ref * g).sum().backward()
    assert torch.allclose(got[0], ref, rtol=1e-12, atol=0)
    assert torch.allclose(got[1], x.grad, atol=1e-12) and torch.allclose(got[2], p.grad, atol=1e-12)
    assert got[1][0, 0] == 0 and float(got[1].abs().max()) > 0 and float(got[2].abs()) > 0


def test_initialisation_as_released():
    """Kaiming (fan_out as MinkowskiEngine computes it) only on conv kernels; transposed kernels
    and biases keep ME's uniform default; BatchNorm 1 / 0."""
    import math

    import torch
    from minkunext.models import create_model
    from minkunext.sparse import Conv3d, ConvTranspose3d
    torch.manual_seed(0)
    model = create_model("minkunext")
    checked = set()
    for name, m in model.named_modules():
        if isinstance(m, ConvTranspose3d):
            bound = 1 / math.sqrt(m.out_channels * m.kernel_volume)
            w = m.weight.detach()
            assert float(w.abs().max()) <= bound and abs(float(w.std()) - bound / math.sqrt(3)) < 0.05 * bound
            checked.add("transposed")
        elif isinstance(m, Conv3d):
            fan_out = m.in_channels if m.kernel_volume == 1 else m.kernel_volume * m.out_channels
            if m.weight.numel() >= 4000:
                assert abs(float(m.weight.std()) / math.sqrt(2 / fan_out) - 1) < 0.05, name
                checked.add(f"k{m.kernel_size}")
            if m.bias is not None:
                bound = 1 / math.sqrt(m.in_channels * m.kernel_volume)
                b = m.bias.detach()
                assert float(b.abs().max()) <= bound and float(b.abs().max()) > 0.5 * bound
                checked.add("bias")
        elif isinstance(m, torch.nn.BatchNorm1d):
            assert torch.all(m.weight == 1) and torch.all(m.bias == 0)
    assert checked >= {"transposed", "k1", "k2", "k3", "k5", "bias"}, checked
