"""TensorDictModules of the GaussMemory policy (import name ``gm_rl.modules``)."""
