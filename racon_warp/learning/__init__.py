"""Learning: the learners (networks, PPO, the retrieval-augmented discriminator, ASE's encoder)
built once (:mod:`.learners`), the trainer (:mod:`.trainer`) and the player (:mod:`.player`) that
take them, the learned rewards (:mod:`.rewards`), configurations and checkpoints (opened once,
:func:`.policy.open_checkpoint`). The environment they step is :class:`racon_warp.task.env.RaconEnv`."""
