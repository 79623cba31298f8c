# quick: the README's main job on a 2-core laptop. Meant for 30 minutes end to end; measured 67.6 min
# for the study on a quiet 2-core AMD EPYC host (2026-12-21), 42.5 min of it Table 2's seven VO sets.
# Sized from measurements on 2 cores (VO step 230-330 samples/s at 64x64, docs/benchmarks.md).
sim:
  image_width: 96
  image_height: 96
vo:
  image_width: 64
  image_height: 64
  train_pairs_per_action: 5000
  val_pairs_per_action: 1000
  epochs: 8
  batch_size: 64
  joint_epochs: 2
  houses: 10
memory:
  cell_size_m: 0.05
  crop_cells: 128
  feature_dim: 16
  memory_dim: 32
ego:
  image_width: 96
  image_height: 96
  train_frames: 3000
  val_frames: 500
  epochs: 6
  batch_size: 16
  houses: 10
  base_width: 16
qa:
  hidden: 32
  out_dim: 64
  min_instance_pixels: 25  # our choice: a 5x5 patch of a 96x96 frame (EMQA never published its threshold)
study:  # posenoise reproduce --profile quick (see the header for its time)
  train_houses: 6
  test_houses: 3
  short_tours: 20  # 100 training crops an epoch: Fig. 8's models train until they stop improving (docs/fig8.md)
  vo_pairs_per_action: 1500
  vo_epochs: 4
  # PointNav-VO's per-action models, not vo.model's unified one: at these sizes (1,500 pairs x 4
  # epochs) the unified model's turns do not learn (val yaw 4.6 / 4.3 deg left / right, their targets'
  # spread; per-action 2.6 / 3.1) and Table 2's re-trained row was 3.45 / 2.52 m against 2.16 / 2.37 m
  # (docs/vo.md, "The defaults and why"); the unified one wins at the VO table's 5,000 x 8
  vo_model: per_action
  vo_pretrained_pairs_per_action: 500
  vo_seeds: 3  # Table 2's Egomotion rows over 3 training seeds of each VO recipe (mean +- std)
  vo_sanity: true  # Table 2's sanity row: the re-trained recipe on noiseless pairs (one seed)
  table2_max_steps: 233  # SMNet's tours: 233 poses on average (SMNet's tours)
  sweep_tours: 25
fig8:  # reproduce's Fig. 8: the fig8 study's protocol at 5 cm with oracle features (docs/fig8.md: what it leaves out)
  crop_m: 3.2  # 64 cells of 5 cm
  features: oracle
  seeds: 2  # a converged seed costs about twice a seed of the old fixed-epoch recipe (docs/fig8.md)
  eval_draws: 2
  regimes: scratch
  patience: 2
  max_epochs: 10
  augment: true
table1:  # make qa-table / posenoise qa table --profile quick. Sizes chosen for ~2 hours on 2 cores from the
  # per-epoch times of the single-seed table (docs/memory_qa.md), not yet measured as a whole study
  train_houses: 8
  test_houses: 4
  short_tours: 20
  seeds: 3
  semmap_epochs: 8
  qa_epochs: 4
  patience: 2
