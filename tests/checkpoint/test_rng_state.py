"""A full checkpoint's random state restores on a host with another number of CUDA devices: the
devices both have get theirs back, with a warning that the continuation is not exact (it used
to refuse the resume)."""

import logging

import torch

from racon_warp.learning.checkpoint import restore_rng_state, rng_state


def test_cuda_states_of_another_device_count_restore_the_common_devices(monkeypatch, caplog):
    saved = rng_state({})
    saved["cuda"] = [torch.full((16,), k, dtype=torch.uint8) for k in range(3)]  # written on a 3-GPU host
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: restored.append((device, int(state[0]))))
    with caplog.at_level(logging.WARNING):
        restore_rng_state(saved, {}, "ckpt.pt")
    assert restored == [(0, 0), (1, 1)]
    assert "3 CUDA devices, this machine has 2" in caplog.text and "not exact" in caplog.text
    caplog.clear()
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 3)
    restored.clear()
    restore_rng_state(saved, {}, "ckpt.pt")
    assert restored == [(0, 0), (1, 1), (2, 2)] and "not exact" not in caplog.text  # the same host: exact, silent
