# @package _global_
# Massively parallel training on one GPU (the default): 2048 envs per iteration, 12 gradient
# steps of each agent at batch 1024 (6 replayed samples per collected transition). Chosen
# from measurements: see docs/performance.md, section "Choosing the default preset".
preset: parallel
num_envs: 2048
grad_steps: 12
total_steps: 1000000
chunk_steps: 102400   # 50 iterations; 10 chunks cover 1,024,000 env steps
policy_agent:
  batch_size: 1024
reward_agent:
  batch_size: 1024
td3:
  batch_size: 1024      # as the SAC agents above
ppo:
  num_steps: 25         # 2048 envs x 25 steps = 51,200 transitions per update (2 per chunk), 32 minibatches of 1,600
