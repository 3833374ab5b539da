"""Training: the hierarchical PPO runner, the retrieval-augmented discriminator, configurations
and checkpoints. The environment it drives is :class:`racon_warp.task.env.RaconEnv`."""
