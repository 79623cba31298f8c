# fig8: `make fig8` / `posenoise fig8 --profile fig8`, EMQA's Fig. 8 at the paper's geometry on a
# 2-core laptop (the headline in at most 3 hours, the ablation a second run of about the same size).
# The paper's geometry is kept: 2 cm cells, 5 m (250-cell) crops. What is scaled down, and why, is in
# docs/fig8.md: frames, houses, tours and the memory / decoder / LingUNet widths.
sim:
  image_width: 96
  image_height: 96
memory:
  cell_size_m: 0.02
  feature_dim: 16
  memory_dim: 16
  decoder_width: 32
ego:
  image_width: 96
  image_height: 96
  train_frames: 6000
  val_frames: 800
  epochs: 10
  batch_size: 16
  houses: 20
  base_width: 16
  levels: 4
  augment: true
  schedule: onecycle
qa:
  hidden: 16
  out_dim: 16  # LingUNet's last deconvolution at full resolution is its cost: 16 channels halve a step (docs/fig8.md)
  min_instance_pixels: 25  # a 5x5 patch of a 96x96 frame (as the quick profile)
fig8:
  crop_m: 5.0
  features: learned
  train_houses: 8
  test_houses: 4
  short_tours: 12  # 10 houses x 5 tours: the mapper stopped at 0.195 after 13 epochs (docs/fig8.md)
  seeds: 5
  ablation_seeds: 3
  eval_draws: 2
  patience: 5
  lr_patience: 3  # halve the learning rate after 3 epochs without a better validation score
  max_epochs: 36
  min_epochs: 20  # the seed-0 GT mapper sat near 0.2 val mIoU until about epoch 15, then rose (docs/fig8.md)
  augment: true  # the mappers see each crop turned / mirrored at random (docs/fig8.md: 0.226 -> 0.412 val mIoU)
  window_m: 0  # whole crops: a 2.5 m window costs 0.4 of a step but keeps 0.4 of the points, and learned less per epoch (docs/fig8.md)
  regimes: scratch  # the headline retrains from scratch (EMQA's "re-train"); fine-tuning is the ablation's `regime`
  # the two rows whose mean gain was positive on all three metrics on whole houses after 3 seeds get the
  # headline's 5 (their seeds 3-4 reuse the headline's GT models; docs/fig8.md, fourteenth session)
  ablation: cells:5,oracle,fixed_draw,temporal,regime:5
