"""The monocular branch reproduces upstream MoGe v1 and v2: forward, intermediates, infer."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import assert_close_rel, parity_file
from safetensors.torch import load_file

from mono3r.checkpoints import CheckpointError, load_monocular, save_monocular
from mono3r.checkpoints.moge import build_monocular, moge_version, translate_config
from mono3r.geometry import recover_focal_shift
from mono3r.models.monocular import feature_to_image

NUM_TOKENS = {"A": 50, "L": 40, "P": 40}
VERSIONS = {1: "tiny_v1", 2: "tiny_v2"}


def _images():
    raw = load_file(str(parity_file("moge", "inputs", "inputs.safetensors")))
    out = {}
    for k, v in raw.items():
        name = k.split("/")[1][0]
        v = v if v.dim() == 4 else v[None]
        out[name] = v.permute(0, 3, 1, 2).float() / 255.0
    return out


def _model(version):
    return load_monocular(parity_file("moge", VERSIONS[version], "model.pt"))


def _vectors(version):
    return load_file(str(parity_file("moge", VERSIONS[version], "vectors.safetensors")))


def assert_close_moge(actual, ref, name):
    """Parity README: ``rtol=1e-4, atol=1e-4 * max(1, max|ref|)``."""
    atol = 1e-4 * max(1.0, ref.abs().max().item())
    assert actual.shape == ref.shape, f"{name}: {tuple(actual.shape)} vs {tuple(ref.shape)}"
    torch.testing.assert_close(actual.float(), ref, rtol=1e-4, atol=atol, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("image", ["A", "L", "P"])
def test_forward_outputs(version, image):
    model, V, x = _model(version), _vectors(version), _images()[image]
    with torch.no_grad():
        out = model(x, NUM_TOKENS[image])
    pre = f"v{version}/fwd/{image}/"
    assert_close_moge(out.points, V[pre + "points"], pre + "points")
    assert_close_moge(out.mask, V[pre + "mask"], pre + "mask")
    if version == 2:
        assert_close_moge(out.metric_scale, V[pre + "metric_scale"], pre + "metric_scale")
        if pre + "normal" in V:
            assert_close_moge(out.normal, V[pre + "normal"], pre + "normal")


def _hook_outputs(model, names, pre_names=()):
    got, handles = {}, []
    modules = dict(model.named_modules())
    for n in names:
        handles.append(modules[n].register_forward_hook(lambda m, i, o, n=n: got.__setitem__(n, o)))
    for n in pre_names:
        handles.append(modules[n].register_forward_pre_hook(lambda m, i, n=n: got.__setitem__(n + ".input", i[0])))
    return got, handles


def _assert_stored_intermediates(got: dict, V, prefix: str, at_least: int) -> None:
    """Every stored vector under ``prefix`` (at least ``at_least``) matches the hooked tensor of
    its name. Which images keep which intermediates: tests/parity_data.py TRIM."""
    stored = [k for k in V if k.startswith(prefix)]
    assert len(stored) >= at_least, f"{prefix}: {len(stored)} intermediates stored"
    for key in stored:
        name = key[len(prefix) :]
        assert_close_moge(got[name][: V[key].shape[0]], V[key], key)


@pytest.mark.parametrize("image, at_least", [("A", 4), ("L", 20)])
def test_v1_intermediates(image, at_least):
    model, V, x = _model(1), _vectors(1), _images()[image]
    depth = len(model.backbone.blocks)
    names = [f"head.projects.{j}" for j in range(4)] + [f"head.upsample_blocks.{i}" for i in range(3)]
    names += ["head.upsample_blocks.0.0", "head.upsample_blocks.0.1", "head.upsample_blocks.1.0"]
    names += ["head.output_block.0", "head.output_block.1"] + [f"backbone.blocks.{i}" for i in range(depth)]
    got, handles = _hook_outputs(model, names, ["backbone.patch_embed", "head.upsample_blocks.0.0", "head"])
    with torch.no_grad():
        model(x, NUM_TOKENS[image])
    for h in handles:
        h.remove()
    for j, (tokens, cls) in enumerate(got.pop("head.input")):
        got[f"head.input.hidden_states.{j}.patch_tokens"] = tokens
        got[f"head.input.hidden_states.{j}.class_token"] = cls
    _assert_stored_intermediates(got, V, f"v1/inter/{image}/", at_least)


@pytest.mark.parametrize("image", ["L"])
def test_v2_intermediates(image):
    model, V, x = _model(2), _vectors(2), _images()[image]
    depth = len(model.encoder.backbone.blocks)
    names = [f"encoder.output_projections.{j}" for j in range(4)] + ["encoder", "neck", "scale_head"]
    names += ["points_head", "mask_head", "normal_head"] + [f"encoder.backbone.blocks.{i}" for i in range(depth)]
    pre_names = ["encoder.backbone.patch_embed", "neck"] + [f"encoder.output_projections.{j}" for j in range(4)]
    got, handles = _hook_outputs(model, names, pre_names)
    with torch.no_grad():
        model(x, NUM_TOKENS[image])
    for h in handles:
        h.remove()
    got["encoder.output.features"], got["encoder.output.class_token"] = got.pop("encoder")
    got["neck.input.0"] = got.pop("neck.input")[0]
    for lvl, t in enumerate(got.pop("neck")):
        got[f"neck.output.{lvl}"] = t
    for head in ("points_head", "mask_head", "normal_head"):
        got[f"{head}.output.4"] = got.pop(head)[4]
    _assert_stored_intermediates(got, V, f"v2/inter/{image}/", 20)


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("image", ["A", "L", "P"])
def test_recover_focal_shift(version, image):
    V = _vectors(version)
    points, mask = V[f"v{version}/fwd/{image}/points"], V[f"v{version}/fwd/{image}/mask"] > 0.5
    focal, shift = recover_focal_shift(points, mask)
    pre = f"v{version}/post/{image}/"
    # Our solver reaches the exact optimum; upstream's stops within ~2e-5 of it (README: rtol 5e-4).
    torch.testing.assert_close(focal, V[pre + "focal"], rtol=5e-4, atol=1e-5)
    torch.testing.assert_close(shift, V[pre + "shift"], rtol=5e-4, atol=5e-5)
    if pre + "shift_given_fov_x60" in V:
        h, w = points.shape[1:3]
        a = w / h
        f60 = torch.full(
            (points.shape[0],), a / (1 + a * a) ** 0.5 / torch.tan(torch.deg2rad(torch.tensor(30.0))).item()
        )
        _, s60 = recover_focal_shift(points, mask, focal=f60)
        torch.testing.assert_close(s60, V[pre + "shift_given_fov_x60"], rtol=5e-4, atol=5e-5)


INFER_VARIANTS = {
    "default_fp32": {},
    "fov_x60_fp32": {"fov_x": 60.0},
    "no_force_projection_fp32": {"force_projection": False},
    "resolution_level0_fp32": {"resolution_level": 0},
}


def _compare_infer(res, V, pre, rtol, max_flips):
    ref_mask = V[pre + "mask"]
    flips = (res.mask != ref_mask).sum().item()
    assert flips <= max_flips, f"{pre}: {flips} mask pixels differ"
    both = res.mask & ref_mask
    torch.testing.assert_close(res.intrinsics, V[pre + "intrinsics"], rtol=rtol, atol=1e-5)
    torch.testing.assert_close(res.depth[both], V[pre + "depth"][both], rtol=rtol, atol=1e-5)
    assert torch.isinf(res.depth[~res.mask]).all()
    if pre + "points" in V:
        torch.testing.assert_close(res.points[both], V[pre + "points"][both], rtol=rtol, atol=1e-5)


@pytest.mark.parametrize("version", [1, 2])
def test_infer_variants(version):
    model, V, imgs = _model(version), _vectors(version), _images()
    runs = [("A", "default_fp32")] + [("L", k) for k in INFER_VARIANTS]
    for image, variant in runs:
        res = model.infer(imgs[image], **INFER_VARIANTS[variant])
        _compare_infer(res, V, f"v{version}/infer/{image}/{variant}/", rtol=5e-4, max_flips=3)


@pytest.mark.parametrize("version", [1, 2])
def test_infer_fp16_autocast_matches_upstream_default(version):
    """Upstream's default ``use_fp16=True`` really runs fp16 autocast on CPU; same conditions here."""
    model, V = _model(version), _vectors(version)
    res = model.infer(_images()["L"], autocast_dtype=torch.float16)
    pre = f"v{version}/infer/L/default/"
    ref_mask = V[pre + "mask"]
    flips = (res.mask != ref_mask).sum().item()
    assert flips <= 0.002 * ref_mask.numel()
    both = res.mask & ref_mask
    torch.testing.assert_close(res.depth[both], V[pre + "depth"][both], rtol=1e-2, atol=1e-4)


def test_infer_unbatched_input():
    model = _model(1)
    x = _images()["L"][0]
    res = model.infer(x, resolution_level=0)
    assert res.depth.shape == (168, 280) and res.intrinsics.shape == (3, 3)


def test_preprocessing_vectors():
    pre = load_file(str(parity_file("moge", "preprocess", "preprocess.safetensors")))
    x = _images()["P"]
    v1, v2 = _model(1), _model(2)
    x14, head_img = v1.preprocess(x, 100)
    assert torch.equal(x14, pre["pre/v1/nt100/image_14"])
    assert torch.equal(head_img, pre["pre/v1/nt100/head_image"])
    rows, cols = v2.token_grid(*x.shape[-2:], 100)
    assert torch.equal(v2.encoder.preprocess(x, rows, cols), pre["pre/v2/nt100/image_14"])


def test_v1_feature_tap_and_image_resolution_feature():
    model, V, x = _model(1), _vectors(1), _images()["L"]
    with torch.no_grad():
        out = model(x, NUM_TOKENS["L"])
    assert out.feature.shape == (1, 64, 32, 64)
    full = feature_to_image(out.feature, (168, 280), out.valid)
    ref = V["v1/derived/L/feat64_image_res_masked_stride8"]
    assert_close_rel(full[..., ::8, ::8], ref, name="feat64")


@pytest.mark.parametrize(
    "name", ["moge-vitl", "moge-2-vitl", "moge-2-vitl-normal", "moge-2-vitb-normal", "moge-2-vits-normal"]
)
def test_released_configurations_match_manifests(name):
    m = json.loads(parity_file("moge", "released_manifests", f"{name}.json").read_text())
    ref = {k: v["shape"] for k, v in m["state_dict"].items()}
    version = moge_version(name, m["model_config"], ref)
    config = translate_config(name, version, m["model_config"])
    from mono3r.models.monocular import MoGeV1, MoGeV2

    with torch.device("meta"):
        model = (MoGeV1 if version == 1 else MoGeV2)(**config)
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert ours == ref
    assert list(ours) == list(ref)
    assert sum(p.numel() for p in model.parameters()) == m["num_parameters"]
    if version == 1:
        assert list(model.num_tokens_range) == m["effective_num_tokens_range"]


def test_strict_loading_names_keys(tmp_path):
    ckpt = torch.load(parity_file("moge", "tiny_v2", "model.pt"), weights_only=True)
    state = dict(ckpt["model"])
    state.pop("scale_head.4.bias")
    state["extra.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"missing keys: scale_head.4.bias.*unexpected keys: extra.weight"):
        build_monocular("x.pt", 2, translate_config("x.pt", 2, ckpt["model_config"]), state)
    bad = tmp_path / "bad.pt"
    torch.save({"model_config": ckpt["model_config"], "model": state, "junk": 1}, bad)
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_monocular(bad)


@pytest.mark.parametrize("version", [1, 2])
def test_our_format_round_trip(tmp_path, version):
    model = _model(version)
    path = save_monocular(model, tmp_path / "m.safetensors")
    again = load_monocular(path)
    x = _images()["L"]
    with torch.no_grad():
        assert torch.equal(model(x, 40).points, again(x, 40).points)


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("heads", [False, True])
def test_half_precision_outputs_float32_and_close(version, heads):
    """bf16 backbone (and with ``heads``, bf16 conv heads): every output stays float32 and near
    the fp32 forward; the heads' weights change dtype only when asked."""
    model, x = _model(version), _images()["A"]
    with torch.no_grad():
        ref = model(x, NUM_TOKENS["A"])
        model.half_precision_(torch.bfloat16, heads=heads)
        out = model(x, NUM_TOKENS["A"])
    backbone = model.backbone_module()
    assert backbone.blocks[0].mlp.fc1.weight.dtype == torch.bfloat16
    assert backbone.blocks[0].norm1.weight.dtype == torch.float32
    head_convs = [m for h in model.head_modules() for m in h.modules() if isinstance(m, torch.nn.Conv2d)]
    assert head_convs and {m.weight.dtype for m in head_convs} == {torch.bfloat16 if heads else torch.float32}
    for name in ("points", "mask", "feature", "normal", "metric_scale"):
        a, b = getattr(out, name), getattr(ref, name)
        if b is None:
            continue
        assert a.dtype == torch.float32, name
        # measured on these tiny models: <= 4.4e-3 with fp32 heads, <= 2.6e-2 (v2 normal) with bf16 heads
        assert (a - b).abs().max() / b.abs().max() < (4e-2 if heads else 1.5e-2), name
