experiment: fig8_eval
command:
- .venv/bin/posenoise
- fig8
- --profile
- fig8
- --part
- all
- --workers
- '2'
- --out
- /work/fig8_run
- --record
- results/fig8
params:
  mapper: fig8/models/c5cm-learned/fresh/s3/semmap_scratch
  lingunet: fig8/models/c5cm-learned/fresh/s3/lingunet_scratch
  seed: 3
config:
  profile: fig8
  seed: 0
  sim:
    image_width: 96
    image_height: 96
    hfov_deg: 90.0
    camera_height_m: 1.25
    agent_radius_m: 0.1
    max_depth_m: 10.0
    action_spec: emqa
  vo:
    image_width: 320
    image_height: 240
    train_pairs_per_action: 100000
    val_pairs_per_action: 20000
    epochs: 150
    batch_size: 128
    lr: 0.00025
    joint_epochs: 50
    houses: 20
  memory:
    cell_size_m: 0.02
    crop_cells: 250
    feature_dim: 16
    memory_dim: 16
    temporal_segments: 20
    decoder_width: 32
  ego:
    image_width: 96
    image_height: 96
    train_frames: 6000
    val_frames: 800
    epochs: 10
    batch_size: 16
    lr: 0.001
    houses: 20
    base_width: 16
    levels: 4
    augment: true
    schedule: onecycle
  qa:
    question_dim: 64
    hidden: 16
    out_dim: 16
    lr: 0.0002
    weight_decay: 0.0004
    grad_accumulation: 4
    focal_gamma: 2.0
    min_instance_pixels: 25
  study:
    train_houses: 20
    test_houses: 10
    short_tours: 50
    noise: ILQR:1.0
    smoother: gtsam
    vo_pairs_per_action: 0
    vo_epochs: 0
    vo_pretrained: true
    vo_pretrained_pairs_per_action: 0
    vo_models: ''
    vo_pretrained_models: ''
    table2_max_steps: 0
    sweep_multipliers: 0,0.5,1,1.5,2
    sweep_tours: 0
  fig8:
    crop_m: 5.0
    features: learned
    train_houses: 8
    test_houses: 4
    short_tours: 12
    seeds: 5
    noise: ILQR:1.0
    train_noise: fresh
    eval_draws: 2
    regimes: scratch
    full_tours: true
    temporal: false
    patience: 5
    max_epochs: 36
    lr_patience: 3
    lr_factor: 0.5
    min_epochs: 20
    semmap_lr: 0.001
    augment: true
    window_m: 0.0
    ablation: cells:5,oracle,fixed_draw,temporal,regime:5
    ablation_seeds: 3
    ablation_cell_size_m: 0.05
environment:
  python: 3.11.7
  platform: Linux-6.18.44-fc-v3296-x86_64-with-glibc2.36
  packages:
    posenoise: 0.1.0
    numpy: 2.4.6
    scipy: 1.17.1
    torch: 2.14.1
    torchvision: 0.29.1
    open3d-cpu: 0.20.0
    opencv-python-headless: 5.1.0.95
    gtsam: 4.3.0
    filterpy: 2.0.0
    matplotlib: 3.11.2
    evo: 1.38.1
  git_commit: 6e4d096057419a1aa1db858d5de127092732f71c-dirty
