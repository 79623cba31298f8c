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
- table2
- --out
- /work/vo_study/out
- --record
- results/vo
- --quiet
params:
  models:
    Egomotion (pre-trained):
    - spec: pointnav
      input_hw:
      - 64
      - 114
      actuation_noise: LoCoBot/Proportional:0.5
      trained_on:
        hfov_deg: 70.0
        camera_height_m: 0.88
        sensor_noise: gaussian:0.1,redwood:1
        agent_radius_m: 0.18
        house_stream: vo_houses_challenge2020
        texture_seed: 1
      tta: false
      files:
        forward: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        left: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        right: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
    Egomotion (pre-trained) + TTA:
    - spec: pointnav
      input_hw:
      - 64
      - 114
      actuation_noise: LoCoBot/Proportional:0.5
      trained_on:
        hfov_deg: 70.0
        camera_height_m: 0.88
        sensor_noise: gaussian:0.1,redwood:1
        agent_radius_m: 0.18
        house_stream: vo_houses_challenge2020
        texture_seed: 1
      tta: true
      files:
        forward: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        left: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        right: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
    Egomotion (pre-trained) + TTA (swap):
    - spec: pointnav
      input_hw:
      - 64
      - 114
      actuation_noise: LoCoBot/Proportional:0.5
      trained_on:
        hfov_deg: 70.0
        camera_height_m: 0.88
        sensor_noise: gaussian:0.1,redwood:1
        agent_radius_m: 0.18
        house_stream: vo_houses_challenge2020
        texture_seed: 1
      tta: true
      tta_mirror: false
      files:
        forward: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        left: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        right: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
    Egomotion (pre-trained) + TTA + Open3D:
    - spec: pointnav
      input_hw:
      - 64
      - 114
      actuation_noise: LoCoBot/Proportional:0.5
      trained_on:
        hfov_deg: 70.0
        camera_height_m: 0.88
        sensor_noise: gaussian:0.1,redwood:1
        agent_radius_m: 0.18
        house_stream: vo_houses_challenge2020
        texture_seed: 1
      tta: true
      refine: true
      files:
        forward: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        left: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
        right: /work/vo_study/out/models/challenge2020/s2/unified/model.pt
  tours: /work/vo_study/out/data/tours
  actuation_noise: null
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
  platform: Linux-6.18.44-fc-v5701-x86_64-with-glibc2.36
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
  git_commit: ba77ec052241a3b1368866e7e6ff08d5c7221a23-dirty
