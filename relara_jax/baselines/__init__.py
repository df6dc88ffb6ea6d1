"""The baselines of the paper's Table 1, one file each, with CleanRL's defaults: TD3 (`td3`),
PPO (`ppo`) and RND on PPO (`rnd`). Each builds its trainer on `relara_jax.loop`, as ReLara does."""
