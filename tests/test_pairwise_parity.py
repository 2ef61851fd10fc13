"""The pairwise branch reproduces upstream DUSt3R's outputs and intermediates."""

from __future__ import annotations

import json
from collections import defaultdict

import pytest
import torch
from conftest import assert_close_rel, parity_file
from safetensors.torch import load_file

from mono3r.checkpoints import load_pairwise

MODELS = ["tiny_linear", "tiny_dpt"]
SOURCES = ["pth", "hf"]


def _vectors(model):
    tensors = load_file(str(parity_file("dust3r", "vectors", f"{model}_vectors.safetensors")))
    meta = json.loads(parity_file("dust3r", "vectors", f"{model}_vectors.json").read_text())
    return tensors, meta


def _net(model, source):
    path = parity_file("dust3r", "models", f"{model}.pth" if source == "pth" else f"{model}_hf")
    return load_pairwise(path)


class Capture:
    """Forward hooks that record every call's output per module name."""

    def __init__(self, net, names):
        self.calls = defaultdict(list)
        self.handles = []
        modules = dict(net.named_modules())
        for name in names:
            if name in modules:
                self.handles.append(modules[name].register_forward_hook(self._hook(name)))

    def _hook(self, name):
        def fn(module, inputs, output):
            self.calls[name].append(output)

        return fn

    def remove(self):
        for h in self.handles:
            h.remove()


def _run_case(net, V, case):
    L = net.cfg.dec_depth
    names = ["patch_embed", "enc_norm", "decoder_embed", "enc_blocks.0.attn"]
    names += [f"enc_blocks.{i}" for i in range(net.cfg.enc_depth)]
    for d in ("dec_blocks", "dec_blocks2"):
        names += [f"{d}.0.attn", f"{d}.0.cross_attn", f"{d}.{L - 1}"]
    for h in (1, 2):
        if net.cfg.head_type == "dpt":
            names += [f"downstream_head{h}.dpt"]
            names += [f"downstream_head{h}.dpt.act_postprocess.{k}" for k in range(4)]
            names += [f"downstream_head{h}.dpt.scratch.layer{k}_rn" for k in range(1, 5)]
            names += [f"downstream_head{h}.dpt.scratch.refinenet{k}" for k in range(1, 5)]
        else:
            names += [f"downstream_head{h}.proj"]
    cap = Capture(net, names)
    args = [V[f"{case}/view{v}/{k}"] for k in ("img",) for v in (1, 2)]
    shapes = [V[f"{case}/view{v}/true_shape"] for v in (1, 2)]
    with torch.no_grad():
        enc1, enc2 = net.encode_pair(args[0], args[1], *shapes)
        tok1, tok2 = net.decode_tokens(enc1, enc2)
        out = net.decode(enc1, enc2)
    cap.remove()
    return out, (tok1, tok2), cap.calls


INTERMEDIATES_CASE = "sq"


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("model", MODELS)
def test_outputs_and_intermediates(model, source):
    V, meta = _vectors(model)
    net = _net(model, source)
    L = net.cfg.dec_depth
    checked = 0
    with_intermediates = set()
    for case, info in meta["cases"].items():
        out, toks, calls = _run_case(net, V, case)
        b = V[f"{case}/view1/img"].shape[0]
        ref = {
            "out/res1/pts3d": out.pts1,
            "out/res1/conf": out.conf1,
            "out/res2/pts3d_in_other_view": out.pts2,
            "out/res2/conf": out.conf2,
        }
        for key, ours in ref.items():
            assert_close_rel(ours, V[f"{case}/{key}"], name=f"{model}/{case}/{key}")
            checked += 1

        def split(name, idx=None, calls=calls, b=b):
            seq = [c if idx is None else c[idx] for c in calls[name]]
            full = torch.cat(seq)
            return {1: full[:b], 2: full[b:]}

        enc = {
            "patch_tokens": split("patch_embed", 0),
            "patch_pos": split("patch_embed", 1),
            "enc_out": split("enc_norm"),
            "enc_blocks0_attn": split("enc_blocks.0.attn"),
        }
        for i in range(net.cfg.enc_depth):
            enc[f"enc_blocks/{i}"] = split(f"enc_blocks.{i}")
        dec_embed = calls["decoder_embed"]
        for v in (1, 2):
            pre = f"{case}/inter/view{v}/"
            mine = {k: t[v] for k, t in enc.items()}
            mine["decoder_embed"] = dec_embed[v - 1]
            d = "dec_blocks" if v == 1 else "dec_blocks2"
            mine["dec_blocks0_attn"] = calls[f"{d}.0.attn"][0]
            mine["dec_blocks0_cross_attn"] = calls[f"{d}.0.cross_attn"][0]
            mine["dec_last_block_prenorm"] = calls[f"{d}.{L - 1}"][0]
            for i, t in enumerate(toks[v - 1]):
                mine[f"dec_tokens/{i:02d}"] = t
            hp = f"downstream_head{v}"
            for c, _call in enumerate(info["head_calls"][f"view{v}"]):
                if net.cfg.head_type == "dpt":
                    raw, feat = calls[f"{hp}.dpt"][c]
                    mine[f"head/call{c}/raw"] = raw
                    mine[f"head/call{c}/pre_final_conv"] = feat
                    for k in range(4):
                        mine[f"head/call{c}/act_postprocess/{k}"] = calls[f"{hp}.dpt.act_postprocess.{k}"][c]
                        mine[f"head/call{c}/layer_rn/{k}"] = calls[f"{hp}.dpt.scratch.layer{k + 1}_rn"][c]
                    for k in range(1, 5):
                        mine[f"head/call{c}/refinenet{k}"] = calls[f"{hp}.dpt.scratch.refinenet{k}"][c]
                else:
                    mine[f"head/call{c}/raw"] = calls[f"{hp}.proj"][c]
            # Intermediates are stored for one case (tests/parity_data.py TRIM), outputs for all.
            stored = [k for k in V if k.startswith(pre)]
            if stored:
                with_intermediates.add(case)
            for key in stored:
                name = key[len(pre) :]
                assert name in mine, f"intermediate {name} not produced"
                if V[key].dtype == torch.int64:
                    assert torch.equal(mine[name], V[key]), key
                else:
                    assert_close_rel(mine[name], V[key], name=key)
                checked += 1
    assert with_intermediates == {INTERMEDIATES_CASE}, with_intermediates
    # every output of every case, and every stored intermediate
    assert checked == 4 * len(meta["cases"]) + sum("/inter/" in k for k in V) > 40


def test_bitwise_repeatable_and_formats_agree():
    V, _ = _vectors("tiny_dpt")
    a, b = _net("tiny_dpt", "pth"), _net("tiny_dpt", "hf")
    x1, x2 = V["sq/view1/img"], V["sq/view2/img"]
    with torch.no_grad():
        o1, o2 = a(x1, x2), b(x1, x2)
    assert torch.equal(o1.pts1, o2.pts1) and torch.equal(o1.conf2, o2.conf2)


def test_dpt_feature_is_the_pre_final_conv_map():
    V, _ = _vectors("tiny_dpt")
    net = _net("tiny_dpt", "pth")
    with torch.no_grad():
        out = net(V["sq/view1/img"], V["sq/view2/img"])
    assert out.feat1.shape == (2, 16, 64, 64)
    assert_close_rel(out.feat2, V["sq/inter/view2/head/call0/pre_final_conv"], name="feat2")


def test_linear_head_has_no_feature():
    V, _ = _vectors("tiny_linear")
    net = _net("tiny_linear", "pth")
    with torch.no_grad():
        out = net(V["sq/view1/img"], V["sq/view2/img"])
    assert out.feat1 is None and out.pts1.shape == (2, 64, 64, 3)
