"""The agent: the seed's Deep Q-Network and SARSA baseline, their trainer and checkpoints.

``network`` (Q-network), ``dqn`` (config, environments, replay, TD target, ``Trainer``),
``checkpoint`` (safetensors + metadata), ``api`` (``Agent``, ``AgentHolder``,
``default_checkpoint``: what the web app uses), ``evaluate``, ``sarsa``, ``ablation``.
Nothing is imported here so that ``import jenga_viz.agent`` stays cheap.
"""
