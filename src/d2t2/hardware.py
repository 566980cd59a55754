"""What the machine can do fast, decided once at start (docs/benchmarks.md, "Precision").

bf16 mixed precision pays where the hardware multiplies bf16 natively: CPUs with AMX or
AVX512-BF16 (a bf16 GEMM ~5-6x fp32 there) and CUDA GPUs that support bf16. Elsewhere (e.g. an
AVX512 CPU without BF16, where oneDNN emulates it) bf16 is several times *slower* than fp32, so
``precision: auto`` picks fp32 there. On a CPU it also needs matrices large enough to pay for
the casts around them: a transformer narrower than :data:`CPU_BF16_MIN_WIDTH` trains in fp32
under ``auto`` (on an AVX512-BF16 CPU a 32-wide update was up to 2x slower in bf16), so the
small default models train in the same fp32 on every CPU kind.
"""

from __future__ import annotations

from typing import Literal

# torch is imported inside the functions, once a precision is resolved: importing stays light.

Precision = Literal["bf16", "fp32"]
PRECISION_SETTINGS = ("auto", "bf16", "fp32")
#: the Lightning Trainer precision of each resolved setting, for the stages that take it
TRAINER_PRECISION = {"bf16": "bf16-mixed", "fp32": "32-true"}
#: the narrowest transformer (n_embd) that ``auto`` trains in bf16 on a CPU
CPU_BF16_MIN_WIDTH = 128


def native_bf16(accelerator: str = "auto") -> bool:
    """True when the device the Trainer will pick multiplies bf16 natively."""
    import torch

    if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return bool(torch.cuda.is_bf16_supported())
    cpu = torch.cpu
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def resolve_precision(setting: str, accelerator: str = "auto") -> Precision:
    """``auto`` -> bf16 where :func:`native_bf16`, else fp32; ``bf16`` / ``fp32`` as asked."""
    if setting not in PRECISION_SETTINGS:
        raise ValueError(f"precision must be one of {PRECISION_SETTINGS}, got {setting!r}")
    if setting == "auto":
        return "bf16" if native_bf16(accelerator) else "fp32"
    return setting  # type: ignore[return-value]


def accelerator_problem(accelerator: str) -> str | None:
    """Why this machine cannot train on ``accelerator`` (a Trainer's setting), else None."""
    import torch

    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        return f"{accelerator!r} asked for, but torch sees no CUDA device here; use auto or cpu"
    if accelerator == "mps" and not torch.backends.mps.is_available():
        return "'mps' asked for, but this machine has no Apple GPU; use auto or cpu"
    if accelerator not in ("auto", "cpu", "gpu", "cuda", "mps"):
        return f"must be one of auto, cpu, gpu, cuda, mps, got {accelerator!r}"
    return None


def bf16_pays(width: int, accelerator: str = "auto") -> bool:
    """Whether ``auto``'s bf16 pays for a transformer ``width`` wide: always on a CUDA GPU,
    from :data:`CPU_BF16_MIN_WIDTH` on a CPU."""
    import torch

    if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return True
    return int(width) >= CPU_BF16_MIN_WIDTH


__all__ = [
    "CPU_BF16_MIN_WIDTH",
    "accelerator_problem",
    "PRECISION_SETTINGS",
    "TRAINER_PRECISION",
    "bf16_pays",
    "native_bf16",
    "resolve_precision",
]
