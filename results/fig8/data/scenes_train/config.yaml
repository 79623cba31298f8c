experiment: scenes_make
command:
- .venv/bin/posenoise
- fig8
- --profile
- fig8
- --part
- headline
- --workers
- '2'
- --out
- /work/fig8_run
params:
  count: 8
  seed: 100
config: null
environment:
  python: 3.11.7
  platform: Linux-6.18.44-fc-v2836-x86_64-with-glibc2.36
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
  git_commit: cfc15488d976b4cf89482d255a748b6a63297e86-dirty
