"""The pose-noise robustness study: pose sources (ground truth, noise, VO, smoothed VO), the smoothers,
resumable stages, EMQA's Table 2 and Fig. 8, the noise sweep, ``posenoise reproduce`` and its report."""
