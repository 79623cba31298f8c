"""The EMQA paper's reported values, in one place: what the study reproduces and compares against.

Source: Datta et al., "Episodic Memory Question Answering", CVPR 2022, supplementary material,
section 6 ("robustness to pose noise"): Table 2 (per-axis RMSE of the pose estimates along whole
tours, metres) and Fig. 8 (the relative change of each downstream metric when the models trained on
ground-truth poses are evaluated on noisy ones, and after they are re-trained on noisy poses).

Also here: the labels the study's tables and figures use for these quantities. The values are
plain dicts so that they serialise into results files as they are; treat them as read-only.
"""

from __future__ import annotations

__all__ = ["PAPER_TABLE2", "PAPER_TABLE2_BY_KEY", "PAPER_NOISE_NOTE", "PAPER_FIG8", "FIG8_METRICS", "FIG8_TITLES",
           "TRAIN_CONDITIONS", "SMOOTHER_LABELS"]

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
