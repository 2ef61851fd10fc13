"""``mono3r info`` describes a checkpoint from headers and shapes alone."""

from __future__ import annotations

import pytest
from conftest import parity_file

from mono3r.checkpoints import inspect_checkpoint


def test_info_reads_no_tensor_data(monkeypatch):
    import safetensors

    real = safetensors.safe_open

    class HeaderOnly:
        """A safe_open whose tensor data cannot be read."""

        def __init__(self, *a, **k):
            self._file = real(*a, **k)

        def __enter__(self):
            self._handle = self._file.__enter__()
            return self

        def __exit__(self, *exc):
            return self._file.__exit__(*exc)

        def get_tensor(self, name):
            raise AssertionError(f"info read the data of {name}")

        def __getattr__(self, name):
            return getattr(self._handle, name)

    monkeypatch.setattr(safetensors, "safe_open", HeaderOnly)
    monkeypatch.setattr("mono3r.checkpoints.state_dict.load_file", lambda *a, **k: pytest.fail("load_file called"))
    expected = {
        "mono3r-mini": 13_790_252,
        "dust3r-mini": 9_499_832,
        str(parity_file("dust3r", "models", "tiny_dpt_hf")): 1_575_480,
    }
    for name, n in expected.items():
        assert inspect_checkpoint(name).num_parameters == n, name
    # torch zip files are memory-mapped: only their pickled dict is read
    assert inspect_checkpoint(parity_file("dust3r", "models", "tiny_dpt.pth")).num_parameters == 1_575_480
    assert inspect_checkpoint(parity_file("moge", "tiny_v2", "model.pt")).kind == "monocular (MoGe)"
