"""Driving policies on sensor tokens: the decoder, trajectory tokens, the policy model, one registry entry per
variant, training, prediction, and the planning metrics, references and statistics that score them.

    decoder.py            LLaMA-style decoder (+ bidirectional token mixer), DecoderSize, SIZES
    trajectory_tokens.py  future ego trajectory <-> (acceleration, curvature) tokens per 0.5 s
    model.py              Policy and its sensors (none / patch / triplane / triplane-ft / Flex)
    variants.py           VARIANTS (the registry), SENSORS, build_policy
    samples.py            anchors: trajectories, targets, sensor inputs, scene splits
    training.py           PolicyConfig, train_policy, predict
    metrics.py            ADE / FDE / minADE_K, swept-footprint collisions
    references.py         constant velocity, nearest past, nearest-past hedge
    stats.py              scene bootstrap, paired differences
    anchor_scores.py      per-anchor metrics and group summaries

`tritool bench policy` (tritool/bench/policy.py) is the benchmark that drives them.
"""
