"""Random-policy figures of the authors' tasks, measured on gymnasium's own environments.

The authors build their sparse tasks on gymnasium 0.29's MuJoCo `*-v4` environments (CPU
MuJoCo) and replace the reward by 1 when the task condition holds after the step. This
script runs those environments with uniform random actions and the authors' conditions, and
writes each task's mean return, mean episode length and fraction of episodes with any reward
to a JSON file that `experiments/calibrate_tasks.py` reads as the reference.

It imports neither jax nor this package, so it runs in an environment that has only
gymnasium 0.29 and its MuJoCo:

    python -m venv /tmp/gym29 && /tmp/gym29/bin/pip install "gymnasium[mujoco]==0.29.1" "mujoco==2.3.7" "numpy<2"
    /tmp/gym29/bin/python -m experiments.authors_tasks --episodes 1000

The two Fetch tasks (`FETCH_TASKS`) also need Gymnasium-Robotics, and write their own file:

    /tmp/gym29/bin/pip install "gymnasium-robotics==1.2.4"
    /tmp/gym29/bin/python -m experiments.authors_tasks --tasks robot_reach,robot_push --out experiments/results/authors_reference_fetch.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time

import numpy as np

# The authors' conditions on gymnasium's v4 environments, read from the data after the step.
TASKS = {
    "ant_stand": ("Ant-v4", lambda d, info: d.qpos[2] >= 0.9),
    "ant_speed": ("Ant-v4", lambda d, info: abs(info["x_velocity"]) > 4.0),
    "ant_far": ("Ant-v4", lambda d, info: np.linalg.norm(d.qpos[:2]) >= 3.0),
    "ant_very_far": ("Ant-v4", lambda d, info: np.linalg.norm(d.qpos[:2]) >= 4.0),
    "walker_keep": ("Walker2d-v4", lambda d, info: d.qpos[1] >= 1.3),
    "humanoid_keep": ("HumanoidStandup-v4", lambda d, info: d.qpos[2] >= 0.2),
    "humanoid_stand": ("Humanoid-v4", lambda d, info: d.qpos[2] >= 1.3),
    "mountain_car": ("MountainCarContinuous-v0", None),
}
DEFAULT_OUT = "experiments/results/authors_reference.json"
FETCH_OUT = "experiments/results/authors_reference_fetch.json"

# The authors' Fetch tasks (`RLEnvs/MyFetchRobot/`): Gymnasium-Robotics' FetchReach and FetchPush
# with their reward plus 1 (1 when the achieved goal is within 0.05 m of the goal). Their reset
# copies the settled start back without `mj_resetData`; their push is deterministic: the block
# starts at PUSH_OBJECT_START and the goal is PUSH_GOAL_OFFSET from the start grip position, at
# the block's settled height.
FETCH_TASKS = {"robot_reach": "MyFetchRobot/Reach-Jnt-Sparse-v0", "robot_push": "MyFetchRobot/Push-Jnt-Sparse-v0"}
PUSH_OBJECT_START = (1.2955407, 0.74902433)
PUSH_GOAL_OFFSET = (0.1, 0.0)


def fetch_env(task: str):
    """The authors' Fetch task on Gymnasium-Robotics' CPU MuJoCo environment, cut at 200 steps."""
    import gymnasium as gym
    from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv
    from gymnasium_robotics.envs.fetch.reach import MujocoFetchReachEnv

    base = MujocoFetchPushEnv if task == "robot_push" else MujocoFetchReachEnv

    class AuthorsFetch(base):
        def _reset_sim(self):
            self.data.time = self.initial_time
            self.data.qpos[:] = self.initial_qpos
            self.data.qvel[:] = self.initial_qvel
            if self.has_object:
                self._utils.set_joint_qpos(self.model, self.data, "object0:joint",
                                           [*PUSH_OBJECT_START, *self.initial_qpos[-5:]])
            self._mujoco.mj_forward(self.model, self.data)
            return True

        def _sample_goal(self):
            if not self.has_object:
                return super()._sample_goal()
            goal = self.initial_gripper_xpos[:3] + np.array([*PUSH_GOAL_OFFSET, 0.0])
            goal[2] = self.height_offset
            return goal

    return gym.wrappers.TimeLimit(AuthorsFetch(reward_type="sparse"), max_episode_steps=200)


ACTION_STREAM = 1  # tells the actions' SeedSequence from any other that (seed, episode) might key


def episode_seeds(seed: int, episode: int) -> tuple[int, int]:
    """The seeds of one episode's reset and of its actions, from independent streams.

    gymnasium turns an integer seed into the same generator for `env.reset(seed=s)` and for
    `env.action_space.seed(s)`, so one seed for both would make the first action a function of
    the reset's draws: on reach, of the goal's offset, so that the first step moves towards the
    goal. The action seed is drawn from its own `SeedSequence` instead."""
    reset_seed = seed * 1_000_000 + episode
    return reset_seed, int(np.random.SeedSequence([seed, episode, ACTION_STREAM]).generate_state(1)[0])


def run_task(task: str, episodes: int, seed: int) -> dict:
    """Uniform random actions; each episode starts from `reset(seed=seed * 1e6 + i)` and draws its
    actions from an independent stream (`episode_seeds`)."""
    import gymnasium as gym

    if task in FETCH_TASKS:
        env_id, condition, env = FETCH_TASKS[task], None, fetch_env(task)
    else:
        env_id, condition = TASKS[task]
        env = gym.make(env_id, max_episode_steps=999 if task == "mountain_car" else 200)
    start = time.time()
    returns, lengths, hits, terminations = [], [], [], []
    for i in range(episodes):
        reset_seed, action_seed = episode_seeds(seed, i)
        env.reset(seed=reset_seed)
        env.action_space.seed(action_seed)
        ret, length, hit, done, terminated = 0.0, 0, False, False, False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            if task in FETCH_TASKS:  # the authors' wrapper adds 1 to the {-1, 0} sparse reward
                r = float(reward) + 1.0
            else:
                r = float(reward) if condition is None else float(condition(env.unwrapped.data, info))
            # Mountain car's only positive signal is reaching the goal, which terminates.
            ret, length, hit = ret + r, length + 1, hit or (terminated if task == "mountain_car" else r > 0)
            done = terminated or truncated
        returns.append(ret), lengths.append(length), hits.append(hit), terminations.append(terminated)
    env.close()
    n = len(returns)
    return {
        "env_id": env_id,
        "episodes": n,
        "mean_return": float(np.mean(returns)),
        "return_se": float(np.std(returns, ddof=1) / np.sqrt(n)),
        "mean_length": float(np.mean(lengths)),
        "length_se": float(np.std(lengths, ddof=1) / np.sqrt(n)),
        "any_reward": float(np.mean(hits)),
        "terminated": float(np.mean(terminations)),
        "seconds": time.time() - start,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--tasks", default="all", help="comma-separated task names, or 'all'")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    import gymnasium
    import mujoco

    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    unknown = sorted(set(tasks) - set(TASKS) - set(FETCH_TASKS))
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; valid names: {', '.join([*TASKS, *FETCH_TASKS])}")
    results = {}
    for task in tasks:
        results[task] = run_task(task, args.episodes, args.seed)
        r = results[task]
        print(f"{task} ({r['env_id']}): return {r['mean_return']:.2f} ± {r['return_se']:.2f}, "
              f"length {r['mean_length']:.1f}, any reward {r['any_reward']:.3f}  ({r['seconds']:.0f} s)", flush=True)
    source = f"gymnasium {gymnasium.__version__}"
    if set(tasks) & set(FETCH_TASKS):
        import gymnasium_robotics

        source += f", gymnasium-robotics {gymnasium_robotics.__version__}"
    out = {
        "source": f"{source}, MuJoCo {mujoco.__version__}, CPU ({platform.machine()})",
        "date": datetime.date.today().isoformat(),
        "seed": args.seed,
        "tasks": results,
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
