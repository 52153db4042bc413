"""Training precision by capability: bfloat16 only where the device computes it natively."""

from __future__ import annotations

import warnings

import pytest
import torch

from scim_ros.perception import precision


def _cpu(monkeypatch: pytest.MonkeyPatch, amx: bool, avx512_bf16: bool) -> None:
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)


@pytest.mark.parametrize("amx, avx512_bf16, amp", [(False, False, "none"), (False, True, "bf16"),
                                                   (True, False, "bf16"), (True, True, "bf16")])
def test_auto_takes_bfloat16_only_where_native(monkeypatch: pytest.MonkeyPatch, amx: bool, avx512_bf16: bool,
                                               amp: str) -> None:
    _cpu(monkeypatch, amx, avx512_bf16)
    p = precision.resolve("auto", "cpu")
    assert p.amp == amp and p.requested == "auto"
    assert (("CPU has AMX" if amx else "CPU has AVX512-BF16") if amp == "bf16" else "neither") in p.reason
    assert p.dtype == (torch.bfloat16 if amp == "bf16" else torch.float32)
    assert p.to_meta() == {"requested": "auto", "amp": amp, "reason": p.reason}


def test_explicit_choices_are_kept_and_bf16_without_native_support_warns(monkeypatch: pytest.MonkeyPatch) -> None:
    _cpu(monkeypatch, False, False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert precision.resolve("none").amp == "none"
    with pytest.warns(RuntimeWarning, match="10x slower"):
        assert precision.resolve("bf16").amp == "bf16"
    _cpu(monkeypatch, False, True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert precision.resolve("bf16").amp == "bf16"
    with pytest.raises(ValueError, match="amp='fp16'"):
        precision.resolve("fp16")


def test_unknown_device_type_takes_float32() -> None:
    assert precision.resolve("auto", "meta").amp == "none"


def test_cpu_name_names_the_instruction_sets() -> None:
    name = precision.cpu_name()
    assert "torch " + torch.backends.cpu.get_cpu_capability() in name
