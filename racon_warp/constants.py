"""Constants that several layers share, named once (standard library only: the CLI imports it)."""

CONTROL_HZ = 30.0
"""Control rate [Hz] of the environment and of motion databases (the paper's clock): one control
step, one database frame, 1/30 s."""

DATABASE_SCHEMA_VERSION = 1
"""Layout version of motion database files (``racon db build``); a file of another version is
refused with a request to rebuild it. Here so that the database cache's file names can be known
without importing the database code (torch)."""

SEED_OFFSET_COMMANDS = 1
"""Offsets from a run's seed of its independent random streams: the environment's commands
(the environment's own generator takes the seed itself), ..."""
SEED_OFFSET_DEMO = 7
"""... the discriminator's demonstration sampling, ..."""
SEED_OFFSET_REPLAY = 11
"""... its replay sampling (the runner adds the rank to these two) ..."""
SEED_OFFSET_LATENTS = 13
"""... and ASE's skill-latent draws (:class:`racon_warp.learning.skills.SkillLatents`; the rank added too)."""
SEED_STRIDE_PER_RANK = 1000
"""Under torchrun, rank r's environments take seed + r * this, so ranks draw distinct streams."""
