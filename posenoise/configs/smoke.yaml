# smoke: tests and CI, seconds per stage.
runtime:
  device: cpu  # the tests' pinned outputs are the CPU's, whatever the machine
sim:
  image_width: 32
  image_height: 32
vo:
  image_width: 32
  image_height: 32
  train_pairs_per_action: 64
  val_pairs_per_action: 16
  epochs: 1
  batch_size: 16
  joint_epochs: 1
  houses: 2
  base_width: 8  # a quarter of the half-width ResNet-18: the smoke run's numbers do not matter
memory:
  cell_size_m: 0.1
  crop_cells: 32
  feature_dim: 8
  memory_dim: 8
  temporal_segments: 4
ego:
  image_width: 32
  image_height: 32
  train_frames: 32
  val_frames: 8
  epochs: 1
  batch_size: 8
  houses: 2
  base_width: 8
qa:
  hidden: 16
  out_dim: 32
  min_instance_pixels: 3
study:
  train_houses: 2
  test_houses: 1
  short_tours: 3
  table2_max_steps: 40
  vo_sanity: true  # Table 2's sanity row (a VO on noiseless pairs): the path CI runs
  sweep_multipliers: "0,1"
  sweep_tours: 2
fig8:  # posenoise fig8 --profile smoke: the whole path (headline and ablation) in a few minutes
  crop_m: 3.2  # 32 cells of 10 cm
  train_houses: 3
  test_houses: 1
  short_tours: 3
  seeds: 2
  ablation_seeds: 2
  eval_draws: 2
  patience: 1
  max_epochs: 2
  ablation_cell_size_m: 0.2
  window_m: 1.6  # 16-cell training windows (8 at the ablation's 20 cm cells)
  regimes: scratch
  ablation: cells,oracle,fixed_draw,temporal,regime
table1:  # posenoise qa table --profile smoke: every row and stage in a few minutes
  train_houses: 2
  test_houses: 1
  short_tours: 3
  seeds: 2
  semmap_epochs: 1
  qa_epochs: 1
