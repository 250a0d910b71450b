"""The trained checkpoints marvel-swarm ships, one folder per planner name (`marvel/policy.pt`, ...), each with its
model card. A package only so that a wheel carries them: code finds them with `importlib.resources`
(`shared.policy.settings.WEIGHTS_DIR`)."""
