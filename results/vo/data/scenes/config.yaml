experiment: scenes_make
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
  count: 10
  seed: 0
config: null
environment:
  python: 3.11.7
  platform: Linux-6.18.44-fc-v4990-x86_64-with-glibc2.36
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
  git_commit: 608bd09176189e8bc9e14e083b7b8c83afcfe3a9
