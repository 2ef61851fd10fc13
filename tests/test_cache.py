"""``reconstruct --cache``: a run killed part-way resumes without redoing finished work, and
ends with the same result as an uncached run."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest
from conftest import tiny_checkpoints

from mono3r.models import PairwiseNet
from mono3r.multiview import reconstruct


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    yy, xx = np.mgrid[0:48, 0:64]
    for k in range(4):
        rg = [np.sin(xx / 5 + k) * 120 + 128, np.cos(yy / 4 - k) * 120 + 128]
        img = np.stack([*rg, (xx + 3 * yy + 9 * k) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(d / f"v{k}.png")
    return d


def _kw():
    ck = tiny_checkpoints()
    # Mono3R (pairwise + monocular + refiner): the cache must hold the monocular results too
    return dict(checkpoint=ck["pairwise"], mono=ck["monocular"], size=64, progress=False, batch_size=2)


def test_killed_run_resumes_and_matches_an_uncached_run(photos, tmp_path, monkeypatch):
    ref = reconstruct(photos, **_kw())  # 12 pairs: 6 batches of 2
    calls = {"encode": 0, "decode": 0}
    real_encode, real_decode = PairwiseNet.encode, PairwiseNet.decode

    def encode(self, *a, **k):
        calls["encode"] += 1
        return real_encode(self, *a, **k)

    def decode(self, *a, **k):
        calls["decode"] += 1
        if calls["decode"] == 3 and kill["on"]:
            raise KeyboardInterrupt  # killed while decoding the third batch
        return real_decode(self, *a, **k)

    kill = {"on": True}
    monkeypatch.setattr(PairwiseNet, "encode", encode)
    monkeypatch.setattr(PairwiseNet, "decode", decode)
    cache = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        reconstruct(photos, cache=cache, **_kw())
    done = np.load(cache / "pairs" / "done.npy")
    assert done.tolist() == [1] * 4 + [0] * 8  # two batches finished before the kill
    assert calls["encode"] > 0
    kill["on"], calls["encode"], calls["decode"] = False, 0, 0
    res = reconstruct(photos, cache=cache, **_kw())
    assert calls == {"encode": 0, "decode": 4}  # no image re-encoded; only the 4 missing batches
    for name in ("cam2world", "K", "depth", "pts3d", "conf"):
        assert np.array_equal(getattr(res, name), getattr(ref, name)), name
    calls["decode"] = 0
    again = reconstruct(photos, cache=cache, **_kw())  # a finished cache recomputes nothing
    assert calls == {"encode": 0, "decode": 0} and np.array_equal(again.pts3d, ref.pts3d)


def test_a_cache_for_other_inputs_is_refused(photos, tmp_path):
    cache = tmp_path / "cache"
    reconstruct(photos, cache=cache, graph="swin-1", **_kw())
    with pytest.raises(ValueError, match=r"made for other inputs \(graph differ\)"):
        reconstruct(photos, cache=cache, graph="complete", **_kw())
    with pytest.raises(ValueError, match=r"pair_dtype differ"):
        reconstruct(photos, cache=cache, graph="swin-1", pair_dtype="fp16", **_kw())
    other = tmp_path / "other"
    other.mkdir()
    for k in range(4):
        img = np.asarray(PIL.Image.open(photos / f"v{k}.png")).copy()
        img[0, 0] ^= 1  # one pixel of one image differs
        PIL.Image.fromarray(img).save(other / f"v{k}.png")
    with pytest.raises(ValueError, match=r"images differ"):
        reconstruct(other, cache=cache, graph="swin-1", **_kw())
