"""Where the tensors live: device choice, mixed precision and loader settings for every trainer.

A device is named ``auto`` (CUDA when torch sees a GPU, else the CPU), ``cpu``, ``cuda`` (the current
CUDA device) or ``cuda:N``. :func:`resolve_device` turns the name into a ``torch.device`` and refuses
one the machine does not have, with a one-line reason (a CUDA device on a machine or a torch build
without CUDA, an index past the last GPU).

Mixed precision (:class:`Precision`) is for CUDA only: bfloat16 autocast where the GPU supports it
(Ampere and later), else float16 autocast with a gradient scaler (float16's range is too narrow for
the raw gradients). On the CPU every computation stays float32, so a CPU run is bit for bit what it
was before devices existed, and the tests' expected outputs hold.

What stays on the CPU whatever the device: every random draw (the trainers' ``torch.Generator`` s
are CPU generators; :class:`posenoise.seeding.Dropout` draws its masks there and moves them), and
everything written to disk (model files and training states are saved with CPU tensors, so a model
trained on a GPU loads on a machine without one).

The evaluations run in float32 on any device, inside :func:`exact_float32`: torch lets cuDNN's
convolutions use TF32 by default (10-bit mantissas: about 1e-3 relative), which would make one model
file score differently on a GPU than on the CPU by more than float rounding; training keeps TF32.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Iterator

import torch

from posenoise.errors import PosenoiseError

__all__ = ["DeviceError", "DEVICE_HELP", "resolve_device", "Precision", "to_device", "cpu_state", "exact_float32"]

DEVICE_HELP = "auto (CUDA when present, else the CPU), cpu, cuda or cuda:N"


class DeviceError(PosenoiseError, ValueError):
    """A device name that is not one, or a device this machine does not have."""


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """``torch.device`` of ``name`` (:data:`DEVICE_HELP`; None means ``auto``).

    Raises:
        DeviceError: an unknown name, CUDA asked for where torch sees none, or a GPU index past the
            last one.
    """
    if isinstance(name, torch.device):
        name = str(name)
    text = "auto" if name is None else str(name).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    head, sep, index = text.partition(":")
    if head != "cuda" or (sep and not index.isdigit()):
        raise DeviceError(f"device must be {DEVICE_HELP}. Got {name!r}", param="device")
    if not torch.cuda.is_available():
        build = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DeviceError(f"device {name!r}: CUDA is not available on this machine (torch {torch.__version__}, "
                          f"{build}); use cpu or auto", param="device")
    if sep:
        count = torch.cuda.device_count()
        if int(index) >= count:
            raise DeviceError(f"device {name!r}: this machine has {count} CUDA device(s) (cuda:0 to "
                              f"cuda:{count - 1})", param="device")
        return torch.device("cuda", int(index))
    return torch.device("cuda", torch.cuda.current_device())


@dataclass(frozen=True)
class Precision:
    """Mixed precision on ``device``: nothing on the CPU; bfloat16 autocast on a CUDA device that
    supports it, else float16 autocast with a gradient scaler (:meth:`scaler`)."""

    device: torch.device

    @property
    def dtype(self) -> torch.dtype | None:
        """The autocast dtype (None: float32 throughout)."""
        if self.device.type != "cuda":
            return None
        with torch.cuda.device(self.device):  # native bfloat16 (Ampere and later), not torch's emulation
            native = torch.cuda.is_bf16_supported(including_emulation=False)
        return torch.bfloat16 if native else torch.float16

    def autocast(self) -> contextlib.AbstractContextManager:
        """The context a forward pass and its loss run in."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type="cuda", dtype=self.dtype)

    def scaler(self) -> torch.amp.GradScaler:
        """A gradient scaler, enabled only for float16 (bfloat16 has float32's range)."""
        return torch.amp.GradScaler("cuda", enabled=self.dtype == torch.float16)

    def describe(self) -> str:
        return "float32" if self.dtype is None else f"autocast {str(self.dtype).removeprefix('torch.')}"


def to_device(batch: Any, device: torch.device) -> Any:
    """``batch`` (a tensor, or tuples / lists / dicts of them) on ``device``; asynchronous from pinned
    memory on CUDA. On the CPU the tensors are returned as they are (no copy)."""
    if device.type == "cpu":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def cpu_state(state: Any) -> Any:
    """A state dict (or nested dicts / lists of tensors, an optimiser's state) with every tensor on the
    CPU, for writing: a file written on a GPU then loads where there is none."""
    if isinstance(state, torch.Tensor):
        return state.detach().cpu()
    if isinstance(state, dict):  # an OrderedDict state_dict keeps its type and its modules' versions
        out = type(state)((k, cpu_state(v)) for k, v in state.items())
        if hasattr(state, "_metadata"):
            out._metadata = state._metadata
        return out
    if isinstance(state, (list, tuple)):
        return type(state)(cpu_state(v) for v in state)
    return state



@contextlib.contextmanager
def exact_float32(device: torch.device) -> Iterator[None]:
    """Inside, float32 on ``device`` is IEEE float32 (no TF32 in cuDNN's convolutions or in matmuls),
    as the CPU computes it, so an evaluation gives the CPU's numbers to float rounding; on the CPU
    nothing changes. The flags are restored on the way out."""
    if torch.device(device).type != "cuda":
        yield
        return
    matmul = torch.backends.cuda.matmul.allow_tf32
    with torch.backends.cudnn.flags(enabled=True, benchmark=torch.backends.cudnn.benchmark,
                                    deterministic=torch.backends.cudnn.deterministic, allow_tf32=False):
        torch.backends.cuda.matmul.allow_tf32 = False
        try:
            yield
        finally:
            torch.backends.cuda.matmul.allow_tf32 = matmul
