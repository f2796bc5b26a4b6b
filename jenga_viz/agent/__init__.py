"""The agent: one Deep Q-Network stack for solo and versus play, and the seed's SARSA baseline.

One idea per module: ``encoding`` (positions as network inputs, from the rules' tables),
``network`` (the one ``QNetwork`` and its head options), ``targets`` (the masked TD
target, solo or negamax), ``replay`` (n-step backups, the replay buffer), ``play`` (the
batched games, their rewards, the seats and the opponent pool), ``validate`` (the score a
checkpoint records), ``train`` (``TrainConfig`` and ``Trainer``), ``checkpoint`` (one
safetensors format for both kinds, every guard), ``api`` (``Agent``: position in,
Q-values and moves out; ``default_checkpoint``), ``evaluate`` (solo play vs the solver's
optimum), ``matches`` (two-player games vs opponents, on the rules or pybullet),
``sarsa`` and ``ablation`` (the seed's baseline and Table 1).
Nothing is imported here so that ``import jenga_viz.agent`` stays cheap.
"""
