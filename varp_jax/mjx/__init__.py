"""The MJX backend (``--backend mjx``): dm_control walker and cheetah batched on the accelerator, with
collection, replay insertion, reward prediction and SAC updates in one jitted loop
(:mod:`varp_jax.mjx.envs`, :mod:`varp_jax.mjx.loop`)."""
