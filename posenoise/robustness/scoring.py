"""Scoring one (mapper, QA model) pair on episodes: the three metrics of EMQA's Fig. 8.

(a) the semantic map's mIoU over the observed cells, (b) SMNetDecoder's answers (read off the
decoded map, :func:`posenoise.emqa.qa.smnet_decoder_answer`) and (c) LingUNet's, each as the mean
IoU of the answer maps against the ground truth (:func:`posenoise.metrics.answer_scores`).
"""

from __future__ import annotations

import numpy as np
import torch

from posenoise.emqa.qa import smnet_decoder_answer
from posenoise.emqa.qa_train import episode_memory, predict_answer
from posenoise.emqa.semmap_train import score_semmaps
from posenoise.metrics import answer_scores

__all__ = ["score_episodes"]


def score_episodes(mapper, qa_model, qa_rec, episodes) -> tuple[dict[str, float], dict]:
    """semmap mIoU, SMNetDecoder and LingUNet mean IoU of one (mapper, QA model) on episodes; plus one
    example for the qualitative figure."""
    sem, obs, smd, lu, gts, example = [], [], [], [], [], {}
    with torch.no_grad():
        for ep in episodes:
            mem = episode_memory(mapper, ep, temporal=qa_rec["temporal"], segments=qa_rec["segments"])
            sem.append(mem["semantic"].numpy())
            obs.append(mem["observed"].numpy())
            for q in range(len(ep.questions)):
                smd.append(smnet_decoder_answer(mem["semantic"], mem["temporal"], ep.questions[q]).float().numpy())
                lu.append(predict_answer(qa_model, mem, ep, q).numpy())
                gts.append(ep.answers[q])
                if not example:
                    example = {"tour_id": ep.tour_id, "question": ep.questions[q].text, "semantic": sem[-1],
                               "observed": obs[-1], "answer": ep.answers[q], "lingunet": lu[-1], "gt_semantic": ep.gt_semantic}
    s = score_semmaps(sem, episodes, obs)
    out = {"semmap_miou": s["miou"], "semmap_bf1": s["bf1"]}
    for name, preds in (("smnetdecoder", smd), ("lingunet", lu)):
        a = answer_scores(preds, gts)
        out.update({f"{name}_iou": a.mean_iou, f"{name}_recall": a.mean_recall, f"{name}_precision": a.mean_precision})
    out["questions"] = len(gts)
    out["episodes"] = len(episodes)
    out["pose_rmse_m"] = float(np.mean([e.pose_rmse_m for e in episodes]))
    return out, example
