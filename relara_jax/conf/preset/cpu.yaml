# @package _global_
# Sized for a CPU of two cores: 16 envs, 2 gradient steps of each agent at batch 256 per
# iteration, small networks (64-64; the reward agent's trunk 64 wide, 2 blocks), 160k env steps.
# It is the budget of tests/test_learning.py, which asks ReLara on mountain_car to reach the flag
# in 2 of 3 seeds, and recorded 249 s of training (18 s compile) on an idle 2-core CPU:
#   python -m relara_jax.train env=mountain_car preset=cpu seed=[0,1,2]
# The policy agent's alpha_lr is raised for its ~20k gradient steps (the paper's 1M take 1e-4),
# and the reward agent has no entropy term (the paper's Table 5).
preset: cpu
num_envs: 16
grad_steps: 2
total_steps: 160000
chunk_steps: 16000
policy_agent:
  batch_size: 256
  buffer_size: 400000
  hidden: [64, 64]
  alpha_lr: 3.0e-3
reward_agent:
  batch_size: 256
  buffer_size: 400000
  width: 64
  blocks: 2
  entropy: "off"
td3:
  batch_size: 256       # as the SAC agents above
ppo:
  num_steps: 1000       # 16 envs x 1000 steps = 16,000 transitions per update, one per chunk
