"""The EMQA paper's reported values, in one place: what the study reproduces and compares against.

Source: Datta et al., "Episodic Memory Question Answering", CVPR 2022, supplementary material,
section 6 ("robustness to pose noise"): Table 2 (per-axis RMSE of the pose estimates along whole
tours, metres) and Fig. 8 (the relative change of each downstream metric when the models trained on
ground-truth poses are evaluated on noisy ones, and after they are re-trained on noisy poses).

Also Table 1 of the supplementary material: EMQA on the 20-step "short" tours, IoU / recall /
precision in %, mean over questions (the paper gives each +- its spread), in the top-down map and
the egocentric pixel output spaces.

Also here: the labels the study's tables and figures use for these quantities. The values are
plain dicts so that they serialise into results files as they are; treat them as read-only.
"""

from __future__ import annotations

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "PAPER_TABLE2_BY_KEY", "PAPER_NOISE_NOTE", "PAPER_FIG8", "FIG8_METRICS", "FIG8_TITLES",
           "TRAIN_CONDITIONS", "SMOOTHER_LABELS"]

# Table 1 (short tours), by method: each output space's (IoU, recall, precision), in %.
PAPER_TABLE1 = {
    "LangOnly": {"top-down": (15.09, 22.36, 29.56), "pixels": (15.23, 23.19, 29.61)},
    "EgoSemSeg": {"top-down": (27.51, 39.24, 55.53), "pixels": (29.05, 39.45, 59.57)},
    "SMNetDecoder": {"top-down": (30.76, 45.06, 54.51), "pixels": (31.36, 45.86, 55.52)},
    "EgoBuffer-Avg": {"top-down": (2.46, 4.53, 8.10), "pixels": (2.18, 4.29, 7.98)},
    "EgoBuffer-GRU": {"top-down": (1.39, 2.02, 9.09), "pixels": (1.34, 2.08, 9.36)},
    "EgoBuffer-Attn": {"top-down": (2.18, 3.67, 10.08), "pixels": (2.01, 3.66, 10.15)},
    "LingUNet": {"top-down": (36.09, 48.03, 53.04), "pixels": (36.66, 49.64, 53.12)},
    "LingUNet (temporal)": {"top-down": (37.72, 49.88, 53.48), "pixels": (38.29, 51.47, 53.48)},
}

# Table 2, by the row names of the study's table (metres).
PAPER_TABLE2 = {
    "Noise 0.5x (independent)": {"rmse_x": 0.068, "rmse_z": 0.066},
    "Noise 1x (independent)": {"rmse_x": 0.090, "rmse_z": 0.088},
    "Egomotion (re-trained)": {"rmse_x": 1.448, "rmse_z": 1.346},
    "Egomotion (pre-trained)": {"rmse_x": 11.074, "rmse_z": 10.386},
}
# The same rows by the method keys of ``posenoise noise table``.
PAPER_TABLE2_BY_KEY = {
    "noise_0.5x_independent": PAPER_TABLE2["Noise 0.5x (independent)"],
    "noise_1x_independent": PAPER_TABLE2["Noise 1x (independent)"],
    "egomotion_retrained_vo": PAPER_TABLE2["Egomotion (re-trained)"],
    "egomotion_pretrained_vo_other_spec": PAPER_TABLE2["Egomotion (pre-trained)"],
}
PAPER_NOISE_NOTE = ("Under habitat-sim's semantics RMSE(0.5x)/RMSE(1x) = 0.5 exactly, while Table 2 has 0.75: some "
                    "error in the paper's pipeline does not scale with the multiplier. "
                    "The model is implemented faithfully and checked against its own closed form; it is not tuned "
                    "to the paper's numbers.")

# Fig. 8: drop = (GT-trained on Noise1x - GT-trained on GT) / GT-trained on GT, in %; gain = (Noise1x-
# trained on Noise1x - GT-trained on Noise1x) / GT-trained on Noise1x, in % (the paper's "% increase
# after retraining").
PAPER_FIG8 = {
    "semmap_miou": {"drop_pct": -43.0, "gain_pct": 6.0},
    "smnetdecoder_iou": {"drop_pct": -41.0, "gain_pct": 19.0},
    "lingunet_iou": {"drop_pct": -39.0, "gain_pct": 10.0},
}
FIG8_METRICS = ("semmap_miou", "smnetdecoder_iou", "lingunet_iou")
FIG8_TITLES = {"semmap_miou": "(a) semantic map mIoU", "smnetdecoder_iou": "(b) SMNetDecoder QA IoU",
                                "lingunet_iou": "(c) LingUNet QA IoU"}
TRAIN_CONDITIONS = ("GT", "Noise1x")
SMOOTHER_LABELS = {"gtsam": "VO + gtsam (LM)", "isam2": "VO + gtsam (iSAM2)", "ekf": "VO + EKF",
                                    "ukf": "VO + UKF"}
