experiment: vo_eval
command:
- .venv/bin/posenoise
- vo
- study
- --profile
- quick
- --seeds
- '3'
- --part
- ablation
- --out
- /work/vo_study/out
- --record
- results/vo
- --quiet
params:
  models:
    action embedding, 3x epochs:
    - spec: emqa
      input_hw:
      - 64
      - 64
      actuation_noise: ILQR:1.0
      trained_on:
        hfov_deg: 90.0
        camera_height_m: 1.25
        sensor_noise: null
        agent_radius_m: 0.1
        house_stream: vo_houses
        texture_seed: 0
      tta: false
      files:
        forward: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        left: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        right: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
    action embedding, 3x epochs + TTA:
    - spec: emqa
      input_hw:
      - 64
      - 64
      actuation_noise: ILQR:1.0
      trained_on:
        hfov_deg: 90.0
        camera_height_m: 1.25
        sensor_noise: null
        agent_radius_m: 0.1
        house_stream: vo_houses
        texture_seed: 0
      tta: true
      files:
        forward: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        left: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        right: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
    action embedding, 3x epochs + TTA (swap):
    - spec: emqa
      input_hw:
      - 64
      - 64
      actuation_noise: ILQR:1.0
      trained_on:
        hfov_deg: 90.0
        camera_height_m: 1.25
        sensor_noise: null
        agent_radius_m: 0.1
        house_stream: vo_houses
        texture_seed: 0
      tta: true
      tta_mirror: false
      files:
        forward: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        left: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        right: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
    action embedding, 3x epochs + TTA + Open3D:
    - spec: emqa
      input_hw:
      - 64
      - 64
      actuation_noise: ILQR:1.0
      trained_on:
        hfov_deg: 90.0
        camera_height_m: 1.25
        sensor_noise: null
        agent_radius_m: 0.1
        house_stream: vo_houses
        texture_seed: 0
      tta: true
      refine: true
      files:
        forward: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        left: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
        right: /work/vo_study/out/models/epochs3x/s0/unified/model.pt
  tours: /work/vo_study/out/data/tours
  actuation_noise: LoCoBot/ILQR:1
  seed: 0
  max_tours: null
  max_steps: null
  crop_steps: 233
  open3d: false
  open3d_sizes: []
  hfov_deg: 90.0
  tta: true
  sensor_noise: trained
  refine: true
  refine_hw:
  - 96
  - 96
  refine_depth: corrected
  tta_swap: true
config: null
environment:
  python: 3.11.7
  platform: Linux-7.3.0-fc-v793-x86_64-with-glibc2.36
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
  git_commit: 36124f0b6479e3077c7348e9375556260e36b80a
