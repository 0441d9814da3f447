"""MSECNet model: parameter counts, layer algebra, every ablation's shapes, loss, determinism, and
the native ops backend against the pure-PyTorch references on the same weights."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from msecnet import ops
from msecnet.model import MSECNet, MSECNetConfig, normal_loss
from msecnet.model.msecnet import D_OUT, _Hierarchy
from msecnet.model.layers import (EdgeConv, MultiScaleFusion, Neighbourhood, PNConv, Upsample, interpolation,
                                  kept_eval_weights, knn_rows, neighbourhood)
from msecnet.ops import _lib

_NATIVE_OPS = ("fps", "knn", "interpolate", "interpolate_backward", "edge_relu_mean", "edge_relu_mean_backward",
               "gather_max", "gather_max_backward", "gather_offset_linear", "gather_offset_linear_backward")
PARTS = ("encoder", "decoder", "fusion", "laplacian", "conditioning", "head")
ABLATIONS = [
    {}, {"num_scales": 1}, {"num_scales": 2}, {"num_scales": 3}, {"interpolation": "gradual"},
    {"transform": "space"}, {"transform": "channel"}, {"laplacian": "raw"}, {"conditioning": "edge_only"},
    {"conditioning": "no_condition"}, {"msec_stream": False}, {"fusion_residual": "fused"},
    {"backbone": "dgcnn"}, {"backbone": "dgcnn", "num_scales": 2},
]


def _native_missing(device_type="cpu"):
    """Why the compiled kernels cannot run on this device type, or None when they can."""
    if _lib._LOAD_ERROR is not None:
        return f"msecnet's compiled kernels are not built ({_lib._LOAD_ERROR})"
    for op in _NATIVE_OPS:
        if not torch._C._dispatch_has_kernel_for_dispatch_key(f"msecnet::{op}", device_type.upper()):
            return f"msecnet::{op} has no {device_type} kernel in this build"
    return None


@pytest.fixture(autouse=True)
def fastest_backend():
    """The model tests run on the kernels where they are built, else on the references."""
    with ops.use_backend("reference" if _native_missing() else "native"):
        yield


def _count(module):
    return 0 if module is None else sum(p.numel() for p in module.parameters() if p.requires_grad)


def _patches(batch, n, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(batch, n, 3, generator=g, dtype=dtype)
    xyz = xyz - xyz[:, :1]
    return xyz / torch.linalg.vector_norm(xyz, dim=-1).amax(1).view(batch, 1, 1)


@pytest.mark.parametrize("d_fused,total", [(256, 1_921_859), (512, 3_829_571), (1024, 10_397_507)])
def test_parameter_count_matches_the_paper(d_fused, total):
    assert _count(MSECNet(d_fused)) == total


def test_parameter_breakdown_at_1024():
    model = MSECNet(1024)
    assert {p: _count(getattr(model, p)) for p in PARTS} == {
        "encoder": 625_856, "decoder": 271_872, "fusion": 7_233_536, "laplacian": 2_101_248,
        "conditioning": 147_840, "head": 17_155}


def test_ablation_parameter_counts():
    backbone_and_head = 625_856 + 271_872 + 17_155
    assert _count(MSECNet(1024, msec_stream=False)) == backbone_and_head
    assert _count(MSECNet(1024, laplacian="raw").laplacian) == 0
    edge_only = MSECNet(1024, conditioning="edge_only")
    assert edge_only.decoder is None and _count(edge_only.conditioning) == 1024 * 128 + 3 * 128
    assert _count(MSECNet(1024, interpolation="gradual")) == 10_397_507  # same widths, other features
    fused = MSECNet(1024, fusion_residual="fused").fusion
    assert _count(fused) == 7_233_536 - (960 * 1024 + 3 * 1024)


def test_config_round_trip_and_errors():
    cfg = MSECNetConfig(d_fused=512, num_scales=2, transform="space")
    assert MSECNetConfig.from_dict(cfg.to_dict()) == cfg
    model = MSECNet.from_config(cfg.to_dict())
    assert model.config == cfg and _count(model) == _count(MSECNet(512, num_scales=2, transform="space"))
    with pytest.raises(ValueError, match="unknown MSECNet config keys"):
        MSECNetConfig.from_dict({**cfg.to_dict(), "width": 3})
    with pytest.raises(ValueError, match="transform"):
        MSECNet(256, transform="both")
    with pytest.raises(ValueError, match="num_scales"):
        MSECNet(256, num_scales=5)
    with pytest.raises(ValueError, match="gradual"):
        MSECNet(256, backbone="dgcnn", interpolation="gradual")
    with pytest.raises(ValueError, match="edge_only"):
        MSECNet(256, conditioning="edge_only", interpolation="gradual")
    # numpy integers were refused for d_fused but kept as numpy scalars elsewhere, which made weights
    # files that the weights-only loader could not read; bools, floats and text failed inside torch
    cfg = MSECNetConfig(d_fused=np.int64(256), num_scales=np.int32(2), msec_stream=np.bool_(True), dropout=np.float32(0.25))
    assert cfg == MSECNetConfig(d_fused=256, num_scales=2, dropout=0.25)
    assert all(type(v) in (int, float, bool, str) for v in cfg.to_dict().values())
    for bad in (dict(d_fused=True), dict(num_scales=2.0), dict(dropout="0.1"), dict(msec_stream="no")):
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be"):
            MSECNetConfig(**bad)


def test_bad_input_is_rejected_clearly():
    model = MSECNet(256).eval()
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        model(torch.zeros(16, 3))
    with pytest.raises(ValueError, match="at least 8 points"):
        model(torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="NaN"):
        model(torch.full((1, 16, 3), float("nan")))
    # training: the coarsest level's BatchNorm needs 2 rows (torch said "Expected more than 1 value per channel")
    with pytest.raises(ValueError, match=r"in training .* at least 2 points at the coarsest level .*got \(1, 12, 3\)"):
        model.train()(_patches(1, 12))


def test_normalised_offsets_and_duplicate_guard():
    xyz = _patches(2, 40, seed=1)
    xyz[1] = 0.25  # one patch whose points all coincide
    nb = neighbourhood(xyz, xyz, knn_rows(xyz, xyz, 9)[0])
    radius = torch.linalg.vector_norm(nb.offset, dim=-1)
    assert torch.allclose(radius[:40].amax(1), torch.ones(40))
    assert torch.equal(nb.idx[:40, 0], torch.arange(40))  # the query itself is neighbour 0
    assert torch.equal(nb.offset[40:], torch.zeros_like(nb.offset[40:]))


@pytest.mark.parametrize("n", [700, 37])
def test_pooling_neighbourhoods_equal_a_search_among_the_dense_points(device, seed, n):
    """The hierarchy gathers each sampled point's pooling neighbours from its dense level's
    neighbourhood: the same rows as a search of the coarse points among the dense ones, also with
    duplicate points (exact distance ties) and coarse levels smaller than k."""
    xyz = _patches(3, n, seed=seed)
    xyz[:, 1::5] = xyz[:, 0::5][:, :xyz[:, 1::5].shape[1]].clone()  # duplicates
    xyz = xyz.to(device)
    geo = _Hierarchy(xyz, backbone_k=16, msec_k=9)
    for level, (dense, coarse) in enumerate(zip(geo.xyz, geo.xyz[1:])):
        searched = neighbourhood(coarse, dense, knn_rows(coarse, dense, 16)[0])
        assert torch.equal(geo.pooling[level].idx, searched.idx), level
        assert torch.equal(geo.pooling[level].offset, searched.offset), level


def _plain_pnconv(conv, x, nb):
    """PN-conv as written in the paper: per-neighbour concatenation, no hoisting."""
    parts = [nb.offset] if x is None else [nb.offset, x[nb.idx]]
    h = conv.first(torch.cat(parts, dim=-1))
    m, k, c = h.shape
    h = F.relu(conv.bn1(h.reshape(m * k, c)))
    return F.relu(conv.bn2(conv.second(h))).view(m, k, c).amax(1)


@pytest.mark.parametrize("c_in", [0, 5])
@pytest.mark.parametrize("mode,chunk_values", [("train", None), ("eval", 1 << 20), ("eval", 7 * 6 * 11)])
def test_hoisted_pnconv_equals_the_plain_layer(c_in, mode, chunk_values, monkeypatch):
    """Training mode, and eval mode with folded BatchNorms, in one CPU chunk or in chunks of 11
    centres (60 = 5 x 11 + 5: a ragged last chunk)."""
    from msecnet.model import layers
    if chunk_values:
        monkeypatch.setattr(layers, "_CPU_CHUNK_VALUES", chunk_values)
    torch.manual_seed(2)
    xyz = _patches(2, 30, seed=2, dtype=torch.float64)
    nb = neighbourhood(xyz, xyz, knn_rows(xyz, xyz, 7)[0])
    conv = PNConv(c_in, 6).double()
    x = torch.randn(60, c_in, dtype=torch.float64) if c_in else None
    if mode == "eval":
        conv(x, nb)  # one training pass moves the BatchNorms' running statistics off their init
        conv.eval()
    expected = _plain_pnconv(conv, x, nb)
    torch.testing.assert_close(conv(x, nb), expected)
    if mode == "eval":  # without autograd: kept folded weights, ReLUs fused into the products
        with torch.no_grad():
            torch.testing.assert_close(conv(x, nb), expected)


def _eval_dtype_and_tolerance(device):
    """float64 on the CPU; the CUDA kNN takes float32 coordinates, and folding a BatchNorm into its
    Linear rounds differently from applying it after (~1e-6 relative in float32)."""
    if device.type == "cuda":
        return torch.float32, {"rtol": 1e-4, "atol": 1e-5}
    return torch.float64, {}


@pytest.mark.parametrize("grad", [True, False], ids=["autograd", "no_grad"])
def test_hoisted_upsample_equals_the_plain_layer(device, grad):
    """Eval mode multiplies the coarse features before interpolating them (the 3-NN weights sum to
    1): the same as LBR on [skip, interpolated coarse], with autograd on (weights folded every time)
    and off (kept weights)."""
    dtype, tolerance = _eval_dtype_and_tolerance(device)
    torch.manual_seed(4)
    fine = _patches(2, 41, seed=4, dtype=dtype).to(device)
    coarse_xyz = fine[:, ::3]  # 14 points of each patch
    interp = interpolation(fine, coarse_xyz)
    up = Upsample(6, 5, 4).to(device, dtype)
    coarse, skip = torch.randn(28, 6, dtype=dtype, device=device), torch.randn(82, 5, dtype=dtype, device=device)
    up(coarse, skip, interp)  # one training pass moves the BatchNorm's running statistics off their init
    up.eval()
    lbr = up.lbr
    expected = F.relu(lbr.bn(lbr.linear(torch.cat([skip, interp(coarse)], dim=1))))
    with torch.set_grad_enabled(grad):
        for _ in range(2):  # the second call without autograd reads the kept weights
            torch.testing.assert_close(up(coarse, skip, interp), expected, **tolerance)


@pytest.mark.parametrize("grad", [True, False], ids=["autograd", "no_grad"])
@pytest.mark.parametrize("residual", ["separate", "fused"])
@pytest.mark.parametrize("levels", [(None, 2, 4, 8), (None, None), (2, None, 5)], ids=["pointnet2", "dense", "mixed"])
def test_eval_fusion_equals_the_plain_layer(device, levels, residual, grad):
    """Eval mode on the CPU never concatenates the scales: each coarse scale's share of the entry
    product runs on its own rows, one interpolation carries them all, the dense scales add theirs (on
    CUDA: folded LBRs over the concatenation). The same as the plain φ / residual LBRs on the
    concatenation of the interpolated scales; the first scale may be coarse (the bias then rides with
    it) and dense scales may follow coarse ones."""
    dtype, tolerance = _eval_dtype_and_tolerance(device)
    torch.manual_seed(6)
    fine = _patches(2, 40, seed=6, dtype=dtype).to(device)
    nb = neighbourhood(fine, fine, knn_rows(fine, fine, 5)[0])
    channels = (4, 3, 6, 5)[:len(levels)]
    scales = []
    for c, step in zip(channels, levels):
        if step is None:
            scales.append((torch.randn(80, c, dtype=dtype, device=device), None))
        else:  # a coarse level of every step-th point of each patch (odd sizes: 20, 10, 8 rows a patch)
            coarse_xyz = fine[:, ::step]
            scales.append((torch.randn(2 * coarse_xyz.shape[1], c, dtype=dtype, device=device),
                           interpolation(fine, coarse_xyz)))
    fusion = MultiScaleFusion(channels, 7, residual=residual).to(device, dtype)
    fusion(scales, nb)  # one training pass moves the BatchNorms' running statistics off their init
    fusion.eval()
    f = torch.cat([s if interp is None else interp(s) for s, interp in scales], dim=1)
    def plain(lbr, x):  # not the layer's own eval path, which CUDA's fusion takes
        return F.relu(lbr.bn(lbr.linear(x)))

    phi = plain(fusion.phi, f)
    expected = (plain(fusion.align, f) if residual == "separate" else phi) + fusion.beta(fusion.alpha(phi, nb))
    with torch.set_grad_enabled(grad):
        for _ in range(2):  # the second call without autograd reads the kept weights
            torch.testing.assert_close(fusion(scales, nb), expected, **tolerance)


def test_pnconv_gradients_equal_the_plain_layer_with_duplicate_points():
    """The max over neighbours takes torch.max's backward (one maximum gets the gradient) where the
    plain layer's amax splits it among ties: with duplicate points, whose rows tie exactly, the
    parameters' gradients still agree."""
    torch.manual_seed(5)
    xyz = _patches(2, 30, seed=5, dtype=torch.float64)
    xyz[:, 10:14] = xyz[:, 3:4]  # four copies of one point in each patch
    nb = neighbourhood(xyz, xyz, knn_rows(xyz, xyz, 7)[0])
    conv = PNConv(5, 6).double()
    x = torch.randn(60, 5, dtype=torch.float64)
    x[10:14], x[40:44] = x[3], x[33]  # the duplicates' features are identical too
    grad_out = torch.randn(60, 6, dtype=torch.float64)
    grads = []
    for layer in (conv, lambda x, nb: _plain_pnconv(conv, x, nb)):
        conv.zero_grad()
        (layer(x, nb) * grad_out).sum().backward()
        grads.append([p.grad.clone() for p in conv.parameters()])
    for ours, plain in zip(*grads):
        torch.testing.assert_close(ours, plain)


@pytest.mark.parametrize("c_in", [0, 5])
def test_pnconv_without_centres(c_in):
    conv = PNConv(c_in, 6).eval()
    nb = Neighbourhood(torch.zeros(0, 7, dtype=torch.int64), torch.zeros(0, 7, 3))
    x = torch.randn(4, c_in) if c_in else None
    assert conv(x, nb).shape == (0, 6)


def test_hoisted_edgeconv_equals_the_plain_layer():
    torch.manual_seed(3)
    conv = EdgeConv(4, 5).double()
    x = torch.randn(50, 4, dtype=torch.float64)
    rows = torch.randint(0, 50, (50, 6))
    edge = torch.cat([x.unsqueeze(1).expand(-1, 6, -1), x[rows] - x.unsqueeze(1)], dim=-1)
    h = F.leaky_relu(conv.bn(conv.linear(edge).reshape(300, 5)), 0.2).view(50, 6, 5).amax(1)
    torch.testing.assert_close(conv(x, rows), h)


@pytest.mark.parametrize("options", ABLATIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default")
def test_every_configuration_runs_forward_and_backward(options):
    torch.manual_seed(4)
    model = MSECNet(256, **options)
    pred = model(_patches(2, 24, seed=4))  # 24 -> 12 -> 6 -> 3 points: k is clamped below level 0
    assert pred.shape == (2, 24, 3) and bool(torch.isfinite(pred).all())
    normal_loss(pred, F.normalize(torch.randn(2, 24, 3), dim=-1)).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name


def test_duplicate_points_give_finite_normals():
    xyz = _patches(2, 32, seed=5)
    xyz[0, 10:] = xyz[0, 3]
    xyz[1] = 0.0
    pred = MSECNet(256).eval()(xyz)
    assert bool(torch.isfinite(pred).all())


def test_eval_mode_is_deterministic():
    torch.manual_seed(6)
    model = MSECNet(256).eval()
    xyz = _patches(3, 36, seed=6)
    with torch.no_grad():
        assert torch.equal(model(xyz), model(xyz))


def test_kept_eval_weights_follow_changes_of_the_parameters():
    """Eval mode without autograd keeps each layer's folded weights; changing a parameter or a
    running statistic in place, or loading a state dict, must be seen by the next forward."""
    from msecnet.model import layers
    torch.manual_seed(7)
    model = MSECNet(256)
    xyz = _patches(2, 36, seed=7)
    model(xyz)  # a training pass: running statistics off their init
    model.eval()
    with torch.no_grad():
        first = model(xyz)
        kept = kept_eval_weights(model)
        assert any(t.shape == model.fusion.beta[0].linear.weight.shape for t in kept)
        assert not any(vars(m).get("_eval_weights") for m in model.modules())  # kept outside: copies stay clean
        model.double()  # moving or casting the model drops what it kept
        assert kept_eval_weights(model) == [] and model(xyz.double()).dtype == torch.float64
        model.float()
        lbr = model.fusion.phi  # one set per dtype: an fp32 and an fp64 run both stay
        make = lambda: layers.fold_batchnorm(lbr.linear.weight, lbr.linear.bias, lbr.bn)
        fp32, fp64 = layers.eval_weights(lbr, torch.float32, make), layers.eval_weights(lbr, torch.float64, make)
        assert [t.dtype for t in kept_eval_weights(lbr)] == [torch.float32] * 2 + [torch.float64] * 2
        assert layers.eval_weights(lbr, torch.float32, make)[0] is fp32[0] and fp64[0].dtype == torch.float64
        with torch.enable_grad():  # the uncached path (autograd on): the same function
            torch.testing.assert_close(model(xyz), first)
        model.fusion.phi.linear.weight.mul_(0.5)
        model.encoder.first.conv.bn2.running_var.add_(1.0)
        changed = model(xyz)
        assert not torch.allclose(changed, first)
        fresh = MSECNet(256).eval()
        fresh.load_state_dict(model.state_dict())
        torch.testing.assert_close(changed, fresh(xyz))
        other = MSECNet(256).eval()
        model.load_state_dict(other.state_dict())  # copied in place: same storage, new versions
        torch.testing.assert_close(model(xyz), other(xyz))
        model.fusion.phi.linear.weight.data.mul_(3.0)  # .data bypasses the version counter ...
        layers.drop_eval_weights(model)  # ... so the caller drops the kept weights
        other.load_state_dict(model.state_dict())
        torch.testing.assert_close(model(xyz), other(xyz))


# --------------------------------------------------------------------------------- weights files
@pytest.fixture(scope="module")
def weights_file(tmp_path_factory):
    from msecnet.pretrained import save_weights
    path = str(tmp_path_factory.mktemp("weights") / "mine.pt")
    save_weights(MSECNet(256), path, card={"note": "a user's own weights"})
    return path


def test_weights_on_a_missing_gpu_are_refused_clearly(weights_file, monkeypatch):
    from msecnet.pretrained import load_pretrained, load_weights
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU-only torch
    for load in (lambda: load_weights(weights_file, device="cuda"), lambda: load_pretrained(device="cuda")):
        with pytest.raises(RuntimeError, match="no usable CUDA device; use the CPU \\(--device cpu"):
            load()


def test_a_users_weights_with_a_stale_card_name_the_fix(weights_file, tmp_path, monkeypatch):
    import json
    import shutil
    from msecnet import pretrained
    from msecnet.pretrained import load_weights
    path = str(tmp_path / "mine.pt")
    shutil.copy(weights_file, path)
    with open(tmp_path / "mine.json", "w") as f:
        json.dump({"sha256": "0" * 64}, f)  # the card of another export
    with pytest.raises(RuntimeError, match=r"does not match the sha256 in .*mine.json.*export the weights again, "
                                           r"or remove .*mine.json to load them unchecked"):
        load_weights(path)
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", str(tmp_path))  # as if shipped: the installation is broken
    with pytest.raises(RuntimeError, match="the file is corrupt; reinstall msecnet"):
        load_weights(path)


def test_weights_save_from_a_path_and_any_dtype(tmp_path):
    from msecnet.pretrained import load_weights, save_weights
    model = MSECNet(256)
    expected = {k: v.clone() for k, v in model.state_dict().items()}
    for dtype in (torch.float64, torch.bfloat16):  # stored as float32, as the card says
        path = tmp_path / f"{dtype}.pt"  # a pathlib.Path
        assert save_weights(model.to(dtype), path, card={})["dtype"] == "float32"
        stored = torch.load(path, weights_only=True)["state_dict"]
        assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.float32}
        if dtype == torch.float64:
            torch.testing.assert_close(load_weights(path).state_dict(), expected, rtol=0, atol=0)
    # a card that is no dict used to fail after the .pt was written, leaving it without its card
    with pytest.raises(TypeError, match="card must be a dict of model-card entries"):
        save_weights(model, tmp_path / "listed.pt", card=["note"])
    assert not (tmp_path / "listed.pt").exists()
    assert save_weights(model.float(), tmp_path / "plain.pt")["file"] == "plain.pt"  # no card of your own


def test_broken_weights_files_name_the_problem(weights_file, tmp_path):
    import shutil
    from msecnet.pretrained import load_weights
    path = str(tmp_path / "w.pt")
    shutil.copy(weights_file, path)
    for text in ("{not json", "[1, 2]"):  # a notes file beside the weights, a card cut short
        (tmp_path / "w.json").write_text(text)
        with pytest.raises(ValueError, match=r"w.json .*is not the model card of .*w.pt \(a JSON object\)"):
            load_weights(path)
    (tmp_path / "w.json").unlink()
    blob = torch.load(path, weights_only=True)
    torch.save(dict(blob, config=dict(blob["config"], d_fused=512)), path)
    with pytest.raises(ValueError, match=r"(?s)w.pt: its weights do not fit the model of its config.*size mismatch"):
        load_weights(path)
    torch.save({"format": blob["format"], "config": blob["config"]}, path)
    with pytest.raises(ValueError, match=r"w.pt is not an msecnet weights file"):
        load_weights(path)


def test_loss_equals_a_direct_numpy_computation():
    g = torch.Generator().manual_seed(7)
    pred = torch.randn(3, 11, 3, generator=g, dtype=torch.float64)
    target = F.normalize(torch.randn(3, 11, 3, generator=g, dtype=torch.float64), dim=-1)
    p, t = pred.numpy().reshape(-1, 3), target.numpy().reshape(-1, 3)
    reg = np.minimum(((p - t) ** 2).sum(1), ((p + t) ** 2).sum(1)).mean()
    sin = np.linalg.norm(np.cross(p, t), axis=1).mean()
    total, reg_t, sin_t = normal_loss(pred, target, return_terms=True)
    np.testing.assert_allclose([total.item(), reg_t.item(), sin_t.item()], [reg + sin, reg, sin], rtol=1e-12)
    # sign-invariant, and its gradient stays finite at an exact prediction (zero cross product)
    exact = target.clone().requires_grad_()
    loss = normal_loss(-exact, target)
    loss.backward()
    assert loss.item() == pytest.approx(0.0, abs=1e-12) and bool(torch.isfinite(exact.grad).all())
    with pytest.raises(ValueError, match="same shape|one shape"):
        normal_loss(pred, target[:, :5])


def _run(model, xyz, target):
    model.zero_grad(set_to_none=True)
    pred = model(xyz)
    normal_loss(pred, target).backward()
    return pred.detach(), {n: p.grad.detach().clone() for n, p in model.named_parameters()}


def _assert_rel_close(a, b, name, rtol):
    """Norm-wise relative error ||a - b|| / ||b|| (METHOD.md's measure)."""
    err = float(torch.linalg.vector_norm((a - b).double()))
    ref = float(torch.linalg.vector_norm(b.double()))
    assert err <= rtol * ref, f"{name}: relative error {err / max(ref, 1e-30):.3g} > {rtol}"


def _flat(grads):
    # All parameters' gradients as one vector: gradients that are zero in exact arithmetic (biases
    # feeding a BatchNorm, θ's bias that cancels in u_j - u_i) hold rounding noise only and would make
    # per-tensor relative errors meaningless.
    return torch.cat([g.reshape(-1) for g in grads.values()])


# In training mode, BatchNorm over a freshly initialised model amplifies 1-ulp differences (the
# kernels sum the 3 offset terms in another order than the BLAS product) by ~1e4, so the float32
# comparison runs with BatchNorm on its running statistics, where the model is a smooth function of
# the op outputs; float64 compares the training-mode forward and backward as well.
@pytest.mark.parametrize("backbone", ["pointnet2", "dgcnn"])
@pytest.mark.parametrize("dtype,train_mode,rtol", [(torch.float32, False, 1e-4), (torch.float64, True, 1e-8)])
def test_native_backend_equals_reference(device, backbone, dtype, train_mode, rtol):
    why = _native_missing(device.type)
    if why:
        pytest.skip(why)
    if dtype == torch.float64 and device.type == "cuda":
        pytest.skip("the CUDA kNN takes float32/16 coordinates only")
    torch.manual_seed(8)
    model = MSECNet(256, backbone=backbone, dropout=0.0).to(device, dtype).train(train_mode)
    xyz = _patches(2, 96, seed=8).to(device, dtype)
    target = F.normalize(torch.randn(2, 96, 3), dim=-1).to(device, dtype)
    with ops.use_backend("native"):
        pred_n, grads_n = _run(model, xyz, target)
    with ops.use_backend("reference"):
        pred_r, grads_r = _run(model, xyz, target)
    _assert_rel_close(pred_n, pred_r, "output", rtol)
    _assert_rel_close(_flat(grads_n), _flat(grads_r), "gradients", rtol)


def test_compiled_model_equals_the_eager_model(device):
    # `msecnet train --compile`: our ops' fake kernels and autograd formulas under inductor; a wrong
    # formula would be off by O(1). float64 training mode on the CPU (see above for why not float32):
    # the 3-NN weights are float32 in every dtype and inductor rounds them differently (~1e-7
    # relative), which training-mode BatchNorm carries to ~1e-7 of the output. float32 eval mode on
    # CUDA: another summation order, and near-ties of the maxima over neighbours that may flip and send
    # a gradient to another neighbour, left the gradients 1.1e-4 apart on an H100 (53566a6; outputs
    # within 1e-4). Patches of 320 points: with 96, a near-tie flips even in float64.
    why = _native_missing(device.type)
    if why:
        pytest.skip(why)
    cpu = device.type == "cpu"
    dtype, train_mode = (torch.float64, True) if cpu else (torch.float32, False)
    rtol_output, rtol_grad = (1e-6, 1e-6) if cpu else (1e-4, 1e-3)
    torch.manual_seed(10)
    model = MSECNet(256, dropout=0.0).to(device, dtype).train(train_mode)
    xyz = _patches(4, 320, seed=10).to(device, dtype)
    target = F.normalize(torch.randn(4, 320, 3), dim=-1).to(device, dtype)
    pred_e, grads_e = _run(model, xyz, target)
    pred_c, grads_c = _run(torch.compile(model, fullgraph=True), xyz, target)
    _assert_rel_close(pred_c, pred_e, "output", rtol_output)
    _assert_rel_close(_flat(grads_c), _flat(grads_e), "gradients", rtol_grad)


def test_the_eval_head_gives_normals_in_float32_under_autocast():
    """The network's last product ran in the autocast dtype, so bf16 rounded every component of the
    predicted normals to 8 bits: 0.03 degrees RMSE after the merge, most of bf16's accuracy cost."""
    torch.manual_seed(3)
    model = MSECNet(256).eval()
    fb = torch.randn(200, D_OUT)
    with torch.no_grad():
        full = model._head(fb)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = model._head(fb)
    assert half.dtype == torch.float32
    assert (half != half.bfloat16().float()).float().mean() > 0.9  # not bf16 values
    assert float((half - full).norm() / full.norm()) < 0.02  # only the hidden layer ran in bf16


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_on_cuda(dtype):
    if not torch.cuda.is_available() or _native_missing("cuda"):
        pytest.skip("needs a GPU and msecnet's CUDA kernels")
    torch.manual_seed(9)
    model = MSECNet(256).cuda().eval()
    xyz = _patches(4, 700, seed=9).cuda()
    with torch.no_grad():
        full = model(xyz)
        with torch.autocast("cuda", dtype=dtype):
            half = model(xyz)
    assert half.dtype == torch.float32  # the last product runs in float32 (see the CPU test below)
    assert float((half.float() - full).norm() / full.norm()) < 0.1
    model.train()
    with torch.autocast("cuda", dtype=dtype):
        loss = normal_loss(model(xyz), F.normalize(torch.randn_like(xyz), dim=-1))
    loss.backward()
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())
