"""DUSt3R checkpoint reading: formats, model strings, released layouts and hostile files."""

from __future__ import annotations

import argparse
import json
import math
import pickle

import pytest
import torch
from conftest import parity_file, tiny_checkpoints

from mono3r.checkpoints import CheckpointError, ModelStringError, load_pairwise, parse_model_string, save_pairwise
from mono3r.checkpoints.dust3r import config_from_kwargs
from mono3r.checkpoints.model_string import upstream_rewrite
from mono3r.models import PairwiseNet

RELEASED = [
    "DUSt3R_ViTLarge_BaseDecoder_224_linear",
    "DUSt3R_ViTLarge_BaseDecoder_512_linear",
    "DUSt3R_ViTLarge_BaseDecoder_512_dpt",
]


def _manifests():
    return json.loads(parity_file("dust3r", "manifests", "state_dict_manifests.json").read_text())["models"]


def _json_value(v):
    if v == "inf":
        return math.inf
    if v == "-inf":
        return -math.inf
    if isinstance(v, list):
        return tuple(_json_value(x) for x in v)
    return v


@pytest.mark.parametrize("name", RELEASED)
def test_released_configurations_match_state_dict_manifests(name):
    m = _manifests()[name]
    _, kwargs = parse_model_string(m["released_pth_model_string"])
    cfg = config_from_kwargs(name, kwargs)
    with torch.device("meta"):
        net = PairwiseNet(cfg)
    ours = {k: list(v.shape) for k, v in net.state_dict().items()}
    ref = {k: v["shape"] for k, v in m["pth_state_dict"].items()}
    assert list(ours) == list(ref)
    assert ours == ref
    assert net.num_parameters() == m["num_params_unique"]


def test_model_strings_cases():
    cases = json.loads(parity_file("dust3r", "model_strings.json").read_text())["cases"]
    assert len(cases) == 12
    for case in cases:
        if case["error"]:
            # Upstream's rewrite breaks on a trailing space; our parser reads the original fine
            # and refuses the broken rewritten text with a clear error.
            assert upstream_rewrite(case["input"]) == case["rewritten"]
            with pytest.raises(ModelStringError):
                parse_model_string(case["rewritten"])
            parse_model_string(case["input"])
            continue
        assert upstream_rewrite(case["input"]) == case["rewritten"], case["label"]
        _, kwargs = parse_model_string(case["rewritten"])
        expected = {k: _json_value(v) for k, v in case["kwargs"].items()}
        assert kwargs == expected, case["label"]
        assert repr(kwargs) == case["kwargs_python_repr"], case["label"]


@pytest.mark.parametrize(
    "text",
    [
        "AsymmetricCroCo3DStereo(enc_depth=__import__('os').system('echo hi'))",
        "AsymmetricCroCo3DStereo(enc_depth=open('x'))",
        "AsymmetricCroCo3DStereo(24)",
        "os.system('ls')",
        "AsymmetricCroCo3DStereo(**{'a': 1})",
        "AsymmetricCroCo3DStereo(x=nan)",
        "AsymmetricCroCo3DStereo(x=1+1)",
        "Other(enc_depth=1)",
    ],
)
def test_model_string_with_code_is_refused(text):
    with pytest.raises(ModelStringError):
        parse_model_string(text)


class _Boom:
    def __reduce__(self):
        return (print, ("code ran",))


def _official(tmp_path, name, state, model_string, extra=None):
    path = tmp_path / name
    payload = {"model": state, "args": argparse.Namespace(model=model_string)}
    if extra:
        payload.update(extra)
    torch.save(payload, path)
    return path


def _tiny_linear():
    path = parity_file("dust3r", "models", "tiny_linear.pth")
    ckpt = torch.load(path, weights_only=False)
    return ckpt["model"], ckpt["args"].model


def test_pickle_that_runs_code_is_refused(tmp_path, capsys):
    state, s = _tiny_linear()
    path = _official(tmp_path, "evil.pth", state, s, extra={"payload": _Boom()})
    with pytest.raises(CheckpointError, match="evil.pth.*refused"):
        load_pairwise(path)
    assert "code ran" not in capsys.readouterr().out
    raw = tmp_path / "raw.pth"
    raw.write_bytes(pickle.dumps(_Boom()))
    with pytest.raises(CheckpointError, match="raw.pth"):
        load_pairwise(raw)


def test_model_string_with_call_in_checkpoint_is_refused(tmp_path):
    state, _ = _tiny_linear()
    path = _official(tmp_path, "call.pth", state, "AsymmetricCroCo3DStereo(enc_depth=int('2'))")
    with pytest.raises(CheckpointError, match="call.pth.*literal"):
        load_pairwise(path)


def test_truncated_file_is_refused(tmp_path):
    data = parity_file("dust3r", "models", "tiny_linear.pth").read_bytes()
    path = tmp_path / "trunc.pth"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc.pth"):
        load_pairwise(path)
    st = tmp_path / "trunc.safetensors"
    st.write_bytes(parity_file("dust3r", "models", "tiny_linear_hf", "model.safetensors").read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="trunc.safetensors"):
        load_pairwise(st)


def test_renamed_and_missing_keys_are_named(tmp_path):
    state, s = _tiny_linear()
    state = dict(state)
    state["enc_blocks.0.attn.qkv.weightX"] = state.pop("enc_blocks.0.attn.qkv.weight")
    path = _official(tmp_path, "renamed.pth", state, s)
    with pytest.raises(CheckpointError) as e:
        load_pairwise(path)
    msg = str(e.value)
    assert "renamed.pth" in msg and "missing keys: enc_blocks.0.attn.qkv.weight" in msg
    assert "unexpected keys: enc_blocks.0.attn.qkv.weightX" in msg


def test_wrong_architecture_is_refused(tmp_path):
    state, s = _tiny_linear()
    path = _official(tmp_path, "arch.pth", state, s.replace("enc_embed_dim=48", "enc_embed_dim=64"))
    with pytest.raises(CheckpointError, match="arch.pth.*shape mismatch"):
        load_pairwise(path)


def test_croco_checkpoint_without_dec_blocks2_gets_a_copy(tmp_path):
    state, s = _tiny_linear()
    state = {k: v for k, v in state.items() if not k.startswith("dec_blocks2.")}
    net = load_pairwise(_official(tmp_path, "croco.pth", state, s))
    assert torch.equal(net.dec_blocks2[1].mlp.fc1.weight, net.dec_blocks[1].mlp.fc1.weight)


def test_alias_disagreement_is_refused(tmp_path):
    path = parity_file("dust3r", "models", "tiny_dpt.pth")
    ckpt = torch.load(path, weights_only=False)
    state = dict(ckpt["model"])
    k = "downstream_head1.dpt.scratch.layer_rn.0.weight"
    state[k] = state[k].clone() + 1
    with pytest.raises(CheckpointError, match="name one tensor"):
        load_pairwise(_official(tmp_path, "alias.pth", state, ckpt["args"].model))


@pytest.mark.parametrize("model", ["tiny_linear", "tiny_dpt"])
def test_our_format_round_trip(tmp_path, model):
    net = load_pairwise(parity_file("dust3r", "models", f"{model}.pth"))
    out = save_pairwise(net, tmp_path / "ours.safetensors")
    again = load_pairwise(out)
    assert again.cfg == net.cfg
    for (k, a), (k2, b) in zip(net.state_dict().items(), again.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    assert not list(tmp_path.glob(".*tmp"))


def test_safetensors_whose_header_length_starts_like_a_pickle_is_ours(tmp_path):
    # The first byte of a safetensors file is its header length's low byte; 0x80 is also the
    # pickle opcode that starts a bare .pth. A file with that length must still read as ours.
    from mono3r.checkpoints.dust3r import detect_format
    from mono3r.checkpoints.state_dict import save_ours

    net = load_pairwise(parity_file("dust3r", "models", "tiny_linear.pth"))
    path = tmp_path / "ours.safetensors"
    for k in range(0, 256):
        save_ours(path, net, "pairwise", net.cfg.to_dict(), recipe={"note": "x" * k})
        if path.read_bytes()[:1] == b"\x80":
            break
    else:
        pytest.fail("no header length ending in 0x80 among 256 recipe sizes")
    assert detect_format(path) == "ours"
    again = load_pairwise(path)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), again.state_dict().values()))
    bare = tmp_path / "bare.pth"  # a bare pickle (protocol 2) still reads as a .pth
    bare.write_bytes(pickle.dumps({"model": {}}, protocol=2))
    assert detect_format(bare) == "pth"


def test_hf_config_with_infinity_tokens_and_missing_croco_defaults():
    net = load_pairwise(parity_file("dust3r", "models", "tiny_dpt_hf"))
    assert net.cfg.depth_mode == ("exp", -math.inf, math.inf)
    assert net.cfg.patch_size == 16 and net.cfg.dpt_last_dim == 16


def test_info_describes_every_format(tmp_path, capsys):
    from mono3r.cli import main
    from mono3r.models import Mono3R

    m = Mono3R.from_checkpoints(**tiny_checkpoints())
    ours = m.save(tmp_path / "m.safetensors")
    for path, expect in [
        (parity_file("dust3r", "models", "tiny_linear.pth"), "765,040"),
        (parity_file("dust3r", "models", "tiny_dpt_hf"), "1,575,480"),
        (parity_file("moge", "tiny_v1", "model.pt"), "1,799,652"),
        (ours, "refiner"),
    ]:
        assert main(["info", str(path)]) == 0
        assert expect in capsys.readouterr().out
