"""``posenoise vo bench``: is the data pipeline the bottleneck of VO training?

Two rates, same model, batch size, image size and number of samples:

    loop_sps    samples/s of the real training loop (:func:`posenoise.vo.train.train_epoch`, the
                forward stage): pairs rendered on the fly with the frame cache (or read from a pair
                folder with ``pairs_dir``), batches collated, forward / backward / Adam step; over the
                profile's epochs, so the first epoch's rendering is amortised as in a real run
                (``first_epoch_sps`` reports it alone, ``later_epoch_sps`` the cached epochs). The
                houses' renderers are built before the clock starts (``setup_s``): a fixed cost
                per process, not per sample.
    model_sps   samples/s of forward / backward / Adam step alone on ready tensors (one epoch of
                distinct batches made beforehand, reused each epoch), on a second model.

The two are timed epoch by epoch in turn (loop epoch 1, model epoch 1, loop epoch 2, ...), so a
machine that speeds up or slows down during the run (shared hosts, thermal limits) moves both rates
alike; timed one after the other, the same code gave ratios of 0.73-0.86 on this 2-core machine.
``ratio = loop_sps / model_sps``; 1.0 means the data costs nothing.

Against what the cores can do:

    step_gflop     float operations of one training step per sample, forward and backward, as
                   ``torch.utils.flop_counter`` counts them (convolutions and matmuls; the
                   element-wise work and Adam's update, a few percent, are not counted).
    step_gflops    ``step_gflop * warm_model_sps`` (the model's rate after its first epoch, which
                   pays oneDNN's first-call set-up): the model's achieved rate.
    matmul_gflops  the best of a few large float32 matmuls (``2 n^3`` operations for ``n x n``
                   matrices, :func:`matmul_gflops`), on the same device and threads.
    conv_gflops    the best of a few large float32 3x3 convolutions (:func:`conv_gflops`: channels-last,
                   the VO's layout), on the same device and threads.
    peak_gflops    the host's own reference: the faster of the two. Each library reaches the cores'
                   peak on some hosts and not on others: on a 2-core AMD EPYC with AVX-512 (family 26,
                   2026-12-24) MKL's matmul ran at 142 GFLOP/s and oneDNN's convolution at 357-379 (MKL
                   dispatches its AVX-512 kernels on Intel CPUs only), so the matmul alone made the VO
                   step look 2.6x closer to the peak than it was.
    peak_fraction  ``step_gflops / peak_gflops``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from posenoise.config import Config
from posenoise.seeding import torch_generator, use_generator
from posenoise.training import Runtime
from posenoise.vo.losses import regression_loss
from posenoise.vo.model import VOModel
from posenoise.vo.train import TrainSettings, VOTrainError, settings_from_config, stage_datasets, train_epoch

__all__ = ["bench_vo", "conv_flop", "conv_gflops", "matmul_gflops", "step_gflop"]


def matmul_gflops(device: torch.device | str = "cpu", *, n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of the best of ``repeats`` float32 ``n x n`` matmuls (``2 n^3`` operations each) on
    ``device``, after one untimed: the practical peak of the matmul library."""
    dev = torch.device(device)
    g = torch.Generator().manual_seed(0)
    a, b = (torch.rand(n, n, generator=g).to(dev) for _ in range(2))
    return 2.0 * n**3 / _best_seconds(lambda: a @ b, dev, repeats) / 1e9


def _best_seconds(fn, dev: torch.device, repeats: int) -> float:
    """The shortest of ``repeats`` timed calls of ``fn`` on ``dev`` (synchronised on CUDA), after one untimed."""
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    with torch.no_grad():
        fn()
        sync()
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            sync()
            best = min(best, time.perf_counter() - t0)
    return best


def conv_gflops(device: torch.device | str = "cpu", *, channels: int = 512, hw: int = 32, batch: int = 4,
                repeats: int = 5) -> float:
    """GFLOP/s of the best of ``repeats`` float32 3x3 convolutions (``channels`` to ``channels // 2``,
    ``hw x hw``, padding 1, channels-last; ``2 * batch * hw^2 * channels * channels // 2 * 9`` operations
    each) on ``device``, after one untimed: the convolution library's practical peak."""
    dev = torch.device(device)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, channels, hw, hw, generator=g).to(dev).contiguous(memory_format=torch.channels_last)
    w = torch.rand(channels // 2, channels, 3, 3, generator=g).to(dev).contiguous(memory_format=torch.channels_last)
    best = _best_seconds(lambda: torch.nn.functional.conv2d(x, w, padding=1), dev, repeats)
    return conv_flop(channels, hw, batch) / best / 1e9


def conv_flop(channels: int, hw: int, batch: int) -> float:
    """Float operations of :func:`conv_gflops`'s convolution: ``2 * batch * hw^2 * channels *
    (channels // 2) * 9`` (a multiply and an add per weight and output pixel)."""
    return 2.0 * batch * hw * hw * channels * (channels // 2) * 9


def step_gflop(model: VOModel, x: torch.Tensor, target: torch.Tensor) -> float:
    """GFLOP per sample of one forward + backward of ``model`` on the batch ``x`` (counted by
    ``torch.utils.flop_counter``: convolutions and matmuls); the gradients are cleared after."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        regression_loss(model(x).delta.float(), target).backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / x.shape[0] / 1e9


def bench_vo(cfg: Config, *, pairs: int = 512, epochs: int | None = None, seed: int = 0,
             pairs_dir: str | None = None, workers: int = 0, runtime: Runtime | None = None) -> dict[str, Any]:
    """Measure ``loop_sps``, ``model_sps`` and their ratio (see the module docstring); ``workers``:
    DataLoader workers making the loop's batches from the pair folder (:func:`posenoise.vo.train.batches`);
    ``runtime``: the device both rates are measured on (None: the CPU; on CUDA, with its autocast and
    the clock read after the device has finished)."""
    rt = runtime if runtime is not None else Runtime.create("cpu")
    if workers and pairs_dir is None:
        raise VOTrainError("DataLoader workers read pair folders: give the bench a pair folder to use them",
                           param="workers")
    settings: TrainSettings = settings_from_config(cfg, "forward", train_pairs=pairs, val_pairs=min(pairs, 64),
                                                   houses=max(cfg.vo.houses, 2), seed=seed,
                                                   epochs=epochs or cfg.vo.epochs, pairs_dir=pairs_dir)
    data = stage_datasets(settings, ["forward"])  # pair tables (poses only) are set-up, not timed
    n_train = len(data["train"]["forward"])
    # so are the renderers (one Open3D scene per house and process, built once however many pairs
    # and epochs follow: 0.6 s for 8 houses here, 0.5 % of a quick-profile stage, but 5 % of this
    # bench's 512 x 8 samples); reported as setup_s
    t0 = time.perf_counter()
    ds = data["train"]["forward"]
    if hasattr(ds, "renderer"):
        for scene in np.unique(ds.pairs.scene):
            ds.renderer(int(scene))
    setup_s = time.perf_counter() - t0
    b = settings.batch_size

    def fresh() -> tuple[VOModel, torch.optim.Optimizer]:
        m = VOModel(settings.image_hw, base_width=settings.base_width, generator=torch_generator(seed))
        use_generator(m, torch_generator(seed + 1))
        m.to(rt.device).train()
        return m, torch.optim.Adam(m.parameters(), lr=settings.lr)

    loop_model, loop_opt = fresh()
    ref_model, ref_opt = fresh()
    # one epoch of distinct ready batches (as the loop's fresh tensors, not one cache-hot batch)
    g = torch.Generator().manual_seed(seed)
    batches = [(torch.rand(min(b, n_train - s), 8, *settings.image_hw, generator=g).to(rt.device),
                (torch.randn(min(b, n_train - s), 3, generator=g) * 0.1).to(rt.device)) for s in range(0, n_train, b)]
    loop_s, model_s = [], []
    for epoch in range(settings.epochs):
        t0 = time.perf_counter()
        train_epoch(settings, loop_model, loop_opt, data["train"], ["forward"], epoch, False, None, workers, rt)
        _sync(rt)
        loop_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for xb, tb in batches:
            with rt.precision.autocast():
                delta = ref_model(xb).delta
            rt.step(ref_opt, regression_loss(delta.float(), tb))
        _sync(rt)
        model_s.append(time.perf_counter() - t0)
    n = n_train * settings.epochs
    loop_sps, model_sps = n / sum(loop_s), n / sum(model_s)
    later = loop_s[1:]
    flop = step_gflop(fresh()[0], *batches[0])
    mm, conv = matmul_gflops(rt.device), conv_gflops(rt.device)
    peak = max(mm, conv)
    warm = n_train * (settings.epochs - 1) / sum(model_s[1:]) if settings.epochs > 1 else model_sps
    return {"loop_sps": loop_sps, "model_sps": model_sps, "ratio": loop_sps / model_sps,
            "warm_model_sps": warm, "step_gflop": flop, "step_gflops": flop * warm, "matmul_gflops": mm,
            "conv_gflops": conv, "peak_gflops": peak, "peak_fraction": flop * warm / peak,
            "first_epoch_sps": n_train / loop_s[0],
            "later_epoch_sps": n_train * len(later) / sum(later) if later else None,
            "later_epoch_ratio": sum(model_s[1:]) / sum(later) if later else None,
            "pairs": n_train, "epochs": settings.epochs, "batch_size": b, "image_hw": list(settings.image_hw),
            "source": "pair folder" if pairs_dir else "rendered, frame cache", "setup_s": setup_s,
            "threads": torch.get_num_threads(), "profile": cfg.profile, "workers": workers,
            "device": str(rt.device), "precision": rt.precision.describe()}


def _sync(rt: Runtime) -> None:
    if rt.device.type == "cuda":
        torch.cuda.synchronize(rt.device)
