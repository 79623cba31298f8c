"""The EMQA agent (Datta et al., "Episodic Memory Question Answering", CVPR 2022): egocentric features
projected into a top-down scene memory (SMNet, Cartillier et al., AAAI 2021), the semantic map decoded
from it, the questions and their answer maps, and the question-answering models (LingUNet, LangOnly,
SMNetDecoder, and the map-free EgoBuffer baselines), with their training jobs.

This package takes poses, never pose sources: an episode is built from a tour's frames and the true
and estimated poses handed in (the pose-source lookup lives in :mod:`posenoise.robustness`)."""
