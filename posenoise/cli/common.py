"""What the command groups share: the profile options and the noise-spec option."""

from __future__ import annotations

import argparse

from posenoise.config import PROFILES, Config, load_config
from posenoise.errors import PosenoiseError
from posenoise.noise.actuation import LoCoBotNoise

__all__ = ["add_profile_args", "add_device_arg", "load_profile", "optional_noise", "parse_sizes"]


def add_profile_args(p: argparse.ArgumentParser) -> None:
    """``--profile``, ``--config`` and ``--set`` (see :func:`posenoise.config.load_config`)."""
    p.add_argument("--profile", choices=PROFILES, default="quick",
                   help="sizes: smoke (tests), quick (2-core laptop), fig8 (the Fig. 8 study on 2 cores), paper (default quick)")
    p.add_argument("--config", metavar="FILE", help="a YAML file of overrides")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key, e.g. --set vo.epochs=3 (repeatable)")


def add_device_arg(p: argparse.ArgumentParser, *, profile: bool = True) -> None:
    """``--device``: overrides the configuration's ``runtime.device`` (``profile``), or, for a command
    that reads no profile, stands alone with default auto."""
    where = ("the profile's runtime.device: auto, cpu at smoke" if profile else "auto")
    p.add_argument("--device", metavar="NAME", default=None if profile else "auto",
                   help=f"auto (CUDA when present, else the CPU), cpu, cuda or cuda:N (default: {where}). Under "
                        "torchrun each process takes the GPU of its LOCAL_RANK")


def load_profile(args: argparse.Namespace) -> Config:
    """The resolved configuration of ``--profile`` / ``--config`` / ``--set`` (and ``--device``, where the
    command has it: it sets ``runtime.device``)."""
    overrides = list(args.set)
    if getattr(args, "device", None):
        overrides.append(f"runtime.device={args.device}")
    return load_config(args.profile, file=args.config, overrides=overrides)


def optional_noise(text: str | None) -> LoCoBotNoise | None:
    """A ``[ROBOT/]CTRL[:MULT]`` option: None (or ``none``) for no noise."""
    if text is None or str(text).strip().lower() in ("", "none"):
        return None
    return LoCoBotNoise.parse(text)


def parse_sizes(items: list[str], flag: str) -> list[tuple[int, int]]:
    """``flag``'s values (``WxH`` or ``N`` pixels) as ``(H, W)`` pairs."""
    out = []
    for item in items:
        parts = item.lower().split("x")
        if len(parts) > 2 or not all(p.strip().isdigit() for p in parts):
            raise PosenoiseError(f"{flag} takes WxH or N (pixels). Got {item!r}")
        w, h = (int(parts[0]), int(parts[-1]))
        out.append((h, w))
    return out
