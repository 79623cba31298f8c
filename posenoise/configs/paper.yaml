# paper: the paper's sizes, for a GPU / cluster (these are the dataclass defaults in
# posenoise/config.py, which cite the papers): 640x480 renders, 320x240 VO input,
# 100k / 20k VO pairs per action, 150 epochs, 2 cm cells, 250x250 crops, 256-d memory.
{}
