"""``posenoise vo bench``: is the data pipeline the bottleneck of VO training?

Two rates, same model, batch size, image size and number of samples:

    loop_sps    samples/s of the real training loop (:func:`posenoise.vo.train._single_epoch`, the
                forward stage): pairs rendered on the fly with the frame cache, batches collated,
                forward / backward / Adam step; over the profile's epochs, so the first epoch's
                rendering is amortised as in a real run (``first_epoch_sps`` reports it alone).
    model_sps   samples/s of forward / backward / Adam step alone on ready tensors (one epoch of
                distinct batches made beforehand, reused each epoch).

``ratio = loop_sps / model_sps``; 1.0 means the data costs nothing.
"""

from __future__ import annotations

import time
from typing import Any

import torch

from posenoise.config import Config
from posenoise.vo.losses import regression_loss
from posenoise.vo.model import VOModel
from posenoise.vo.train import TrainSettings, stage_datasets, _single_epoch, settings_from_config

__all__ = ["bench_vo"]


def bench_vo(cfg: Config, *, pairs: int = 512, epochs: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Measure ``loop_sps``, ``model_sps`` and their ratio (see the module docstring)."""
    settings: TrainSettings = settings_from_config(cfg, "forward", train_pairs=pairs, val_pairs=min(pairs, 64),
                                                   houses=max(cfg.vo.houses, 2), seed=seed,
                                                   epochs=epochs or cfg.vo.epochs)
    data = stage_datasets(settings, ["forward"])  # pair tables (poses only) are set-up, not timed
    torch.manual_seed(seed)
    model = VOModel(settings.image_hw, base_width=settings.base_width)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    per_epoch = []
    t0 = time.perf_counter()
    for epoch in range(settings.epochs):
        te = time.perf_counter()
        _single_epoch(settings, model, opt, data["train"], ["forward"], epoch, False, None)
        per_epoch.append(time.perf_counter() - te)
    loop_s = time.perf_counter() - t0
    n = pairs * settings.epochs

    torch.manual_seed(seed)
    model = VOModel(settings.image_hw, base_width=settings.base_width)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    b = settings.batch_size
    # one epoch of distinct ready batches (as the loop's fresh tensors, not one cache-hot batch)
    g = torch.Generator().manual_seed(seed)
    batches = [(torch.rand(min(b, pairs - s), 8, *settings.image_hw, generator=g),
                torch.randn(min(b, pairs - s), 3, generator=g) * 0.1) for s in range(0, pairs, b)]
    t0 = time.perf_counter()
    for _ in range(settings.epochs):
        for xb, tb in batches:
            loss = regression_loss(model(xb).delta, tb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    model_s = time.perf_counter() - t0
    loop_sps, model_sps = n / loop_s, n / model_s
    return {"loop_sps": loop_sps, "model_sps": model_sps, "ratio": loop_sps / model_sps,
            "first_epoch_sps": pairs / per_epoch[0], "later_epoch_sps": pairs * (len(per_epoch) - 1) / sum(per_epoch[1:])
            if len(per_epoch) > 1 else None, "pairs": pairs, "epochs": settings.epochs, "batch_size": b,
            "image_hw": list(settings.image_hw), "threads": torch.get_num_threads(), "profile": cfg.profile}
