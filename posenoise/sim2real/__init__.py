"""Sim2Real on real RGB-D frames (TUM): odometry of several methods against motion capture, and
top-down scene memories built from GT and from noisy poses (EMQA's section 5).

Methods, each chained from the first ground-truth pose ``P_0 = G_0``, ``P_t+1 = P_t M_t``:

- **Open3D RGB-D odometry** (:func:`posenoise.vo.classical.rgbd_odometry_se3`), 6-DoF, on the
  full-resolution preprocessed frames with the TUM intrinsics. Each kept-to-kept motion is chained
  over the full-rate stream between the two kept frames, with FPFH + RANSAC registration where a
  step fails its gate (:mod:`posenoise.sim2real.fullrate`, which also names each pair's path).
- **Learned VO** (the per-action models of ``posenoise vo train``), 3-DoF. Two adaptations of
  the real frames to the models' input (``input_hw``, square pixels, the training camera's HFOV
  from the models' ``config.yaml``):

  - ``focal`` (the default): the frame is resampled so that its focal length in pixels equals the
    training camera's (``(W / 2) / tan(hfov / 2)``: 32 px for 64 px at 90 degrees), principal
    point at the centre: the geometry the model knows. TUM's 63-degree field of view then fills
    the centre (40 x 30 px of 64 x 64); the border has RGB 0 and depth 0 (invalid). RGB is
    area-averaged first, then sampled bilinearly; depth is sampled nearest (no mixed depths).
  - ``stretch``: the whole frame resized to ``input_hw`` (a wider, anisotropic focal length the
    model never saw), for comparison.

  The models need the action of each pair, which a hand-held camera does not have: each pair
  gets the discrete action (forward, left, right; ``stop`` is not offered since the camera always
  moves) nearest to its true planar motion in the normalised distance
  ``|dx - x_a| / step + |dz - z_a| / step + |dyaw - yaw_a| / turn`` (an oracle). The predicted
  ``(dx, dz, dyaw)`` is a motion in the camera's own x-z plane (the model assumes a level camera),
  lifted to SE(3) about the camera's vertical axis.
- **DVO** (a shipped estimate, ``--dvo FILE``, TUM format, stamped by depth frame): its poses at
  the kept frames' depth stamps (0.02 s), re-anchored at ``G_0``.
- **Zero motion**: ``P_t = G_0``, the floor any method must beat.

Each row (:func:`trajectory_row`): ``ate_rmse`` (m, SE(3) Umeyama alignment, evo's ``-a``),
``rpe_trans`` (m, consecutive frames), ``rpe_rot_deg`` (RMSE of the per-frame rotation error),
``end_rot_err_deg`` and ``end_trans_err_m`` (the error of the first-to-last motion).

Memories (:func:`real_memories`): the kept frames projected with full 6-DoF poses
(:func:`posenoise.emqa.memory.project_frames_se3`) into a top-down grid in posenoise's world
(mocap z up -> y up) shared by both pose sets: an RGB memory (mean colour of the highest point
per cell, frames at half resolution) and, given a learned egocentric encoder and a trained
semantic mapper, the semantic map (zero-shot, frames adapted as for the VO's ``focal`` mode at
the encoder's training size). The noisy poses are EMQA's independent noise at 1x: each GT pose
but the first is moved on the ground plane, in its own frame, by the LoCoBot noise of the
(oracle) action that led to it (:func:`independent_noise`; the ``perturb`` protocol: there is
no navigation grid to collide with); roll, pitch and height are kept.
"""
