"""Training precision chosen by what the hardware computes natively.

Why: bfloat16 autocast is about 1.4x faster than float32 on a CPU with native bfloat16 (AVX512-BF16,
AMX) and about 10x slower on one without (AVX2 only: oneDNN falls back to reference kernels). A recipe
that asks for ``auto`` gets bfloat16 only where it pays and float32 elsewhere; an explicit ``bf16`` on
a CPU without native support still runs, with a warning that says why it is slow.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

AMP_CHOICES: tuple[str, ...] = ("auto", "none", "bf16")


@dataclass(frozen=True)
class Precision:
    """The resolved precision of a run: ``amp`` is ``"bf16"`` or ``"none"`` (float32)."""

    requested: str
    amp: str
    reason: str

    @property
    def dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.amp == "bf16" else torch.float32

    def to_meta(self) -> dict[str, str]:
        return {"requested": self.requested, "amp": self.amp, "reason": self.reason}


def native_bf16(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether ``device`` computes bfloat16 natively, and what said so."""
    dev = torch.device(device)
    if dev.type == "cuda":
        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False))
        return ok, f"CUDA device {'supports' if ok else 'does not support'} bfloat16 natively"
    if dev.type != "cpu":
        return False, f"device type {dev.type!r}: bfloat16 support unknown"
    cap = torch.backends.cpu.get_cpu_capability()
    if torch.cpu._is_amx_tile_supported():
        return True, f"CPU has AMX (torch CPU capability {cap})"
    if torch.cpu._is_avx512_bf16_supported():
        return True, f"CPU has AVX512-BF16 (torch CPU capability {cap})"
    return False, f"CPU has neither AVX512-BF16 nor AMX (torch CPU capability {cap})"


def resolve(requested: str, device: str | torch.device = "cpu") -> Precision:
    """``auto`` -> bfloat16 where native, else float32; ``none`` / ``bf16`` as asked (``bf16`` warns
    where it is emulated)."""
    if requested not in AMP_CHOICES:
        raise ValueError(f"amp={requested!r}: choose one of {', '.join(AMP_CHOICES)}")
    if requested == "none":
        return Precision(requested, "none", "float32 as requested")
    ok, why = native_bf16(device)
    if requested == "auto":
        return Precision(requested, "bf16" if ok else "none",
                         f"{why}: {'bfloat16 autocast' if ok else 'float32'}")
    if not ok:
        warnings.warn(f"amp=bf16 on a device without native bfloat16 ({why}): expect about 10x slower "
                      "training than float32; use amp 'auto' or 'none'", RuntimeWarning, stacklevel=2)
    return Precision(requested, "bf16", f"bfloat16 as requested ({why})")


def cpu_name() -> str:
    """The CPU's model name and the instruction sets that decide the kernels (for a checkpoint's meta)."""
    import platform

    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() == "model name":
                    name = val.strip()
                elif key.strip() == "flags":
                    flags = set(val.split())
                    break
    except OSError:
        pass
    has = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{name} ({', '.join(has) or 'no AVX2'}; torch {torch.backends.cpu.get_cpu_capability()})"
