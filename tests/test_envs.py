"""make_env, the DMC adapter and the bagged-reward wrapper."""

import ast
import math
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for the DMC render check

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rlbr
from rlbr.bags import cut_episode
from rlbr.envs import BaggedReward, make_env
from rlbr.errors import RlbrError

PAPER_ENVS = [
    "dmc:cheetah-run",
    "dmc:quadruped-walk",
    "dmc:fish-upright",
    "dmc:cartpole-swingup",
    "dmc:ball_in_cup-catch",
    "dmc:reacher-hard",
    "Ant-v5",
    "Hopper-v5",
    "HalfCheetah-v5",
    "Walker2d-v5",
]
TILING = ["dense", "fixed:7", "range:3-9", "short", "traj"]
CHECKER_WARNINGS = [
    "ignore:.*is different from the unwrapped version",  # we check the wrapped env on purpose
    "ignore:.*Box observation space (minimum|maximum) value is",  # MuJoCo/DMC observations are unbounded
]


class Toy(gym.Env):
    """A cheap env with random rewards, truncated after `length` steps (NaN at step `nan_at`)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, length=50, nan_at=None):
        self.length, self.nan_at = length, nan_at
        self.rewards = np.zeros(length)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.rewards = self.np_random.normal(size=self.length)
        if self.nan_at is not None:
            self.rewards[self.nan_at] = np.nan
        return np.zeros(2, np.float32), {}

    def step(self, action):
        reward = self.rewards[self.t]
        self.t += 1
        return np.zeros(2, np.float32), reward, False, self.t == self.length, {}


def run_episode(env, seed=None):
    """Random actions to the episode's end; returns (step rewards, infos, returned rewards)."""
    env.reset(seed=seed)
    step_rewards, infos, rewards = [], [], []
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        done = terminated or truncated
        step_rewards.append(info["step_reward"])
        infos.append(info)
        rewards.append(reward)
    return np.array(step_rewards), infos, rewards


def closed_bags(infos):
    return [bag for info in infos for bag in info["bags"]]


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_check_env_wrapped_hopper():
    # The render check would open every mode of Hopper's metadata, 'human' included, which needs
    # a display; rendering is Gymnasium's own code here, so it is skipped.
    check_env(make_env("Hopper-v5", bags="fixed:100"), skip_render_check=True)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_check_env_wrapped_dmc():
    env = make_env("dmc:cartpole-swingup", bags="traj")
    check_env(env)  # includes rebuilding from env.spec and rendering 'rgb_array'
    assert type(env.spec.make()) is BaggedReward


@pytest.mark.parametrize("env_id", PAPER_ENVS)
def test_paper_envs_make_reset_step(env_id):
    env = make_env(env_id, bags="fixed:3", seed=1)
    space = env.observation_space
    assert space.dtype == np.float32 and len(space.shape) == 1
    assert isinstance(env.action_space, gym.spaces.Box)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    obs, _ = env.reset(seed=0)
    for _ in range(4):
        assert obs.dtype == np.float32 and obs.shape == space.shape and obs in space
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert math.isfinite(reward) and not truncated
    env.close()


def test_make_env_is_reexported():
    assert rlbr.make_env is make_env


@pytest.mark.parametrize("bags", TILING + ["narrow", "arbitrary:2-6:-1..3"])
def test_wrapper_rewards_are_the_bags_of_the_episode(bags):
    env = BaggedReward(Toy(length=120), bags, seed=4)
    env.action_space.seed(0)
    for episode, seed in enumerate([11, None, None]):
        step_rewards, infos, rewards = run_episode(env, seed=seed)
        assert closed_bags(infos) == cut_episode(bags, step_rewards, seed=11, episode=episode)
        for t, (info, reward) in enumerate(zip(infos, rewards)):
            assert info["episode_step"] == t
            assert all(bag.end == t for bag in info["bags"])
            assert reward == pytest.approx(sum(bag.reward for bag in info["bags"]))
            assert isinstance(reward, float) and isinstance(info["bags"], list)
        assert infos[-1]["settled"] == len(step_rewards)
        if env.bags.tiles:
            assert sum(rewards) == pytest.approx(step_rewards.sum())


@pytest.mark.parametrize("bags", TILING)
def test_hopper_bag_rewards_sum_to_the_hidden_return(bags):
    env = make_env("Hopper-v5", bags=bags, seed=0)
    for seed in (0, None):
        step_rewards, infos, rewards = run_episode(env, seed=seed)
        assert sum(bag.reward for bag in closed_bags(infos)) == pytest.approx(step_rewards.sum())
        assert sum(rewards) == pytest.approx(step_rewards.sum())


def test_seeded_reset_replays_the_bags_and_plain_reset_moves_on():
    env = BaggedReward(Toy(length=300), "range:5-40", seed=0)
    first, second, again = (closed_bags(run_episode(env, seed=s)[1]) for s in (3, None, 3))
    assert first == again != second
    assert env.bag_seed == 3 and env.episode == 0


def test_dmc_episode_is_truncated_at_step_1000():
    env = make_env("dmc:cartpole-balance", bags="traj")
    env.reset(seed=0)
    for t in range(1, 1001):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == 1000), t
    assert [tuple(bag[:2]) for bag in info["bags"]] == [(0, 999)]
    assert reward == pytest.approx(info["bags"][0].reward)


@pytest.mark.parametrize("discount, flags", [(0.0, (True, False)), (1.0, (False, True))])
def test_dmc_task_end_is_terminated_only_with_discount_zero(discount, flags):
    env = make_env("dmc:cartpole-balance")
    env.reset(seed=0)
    env.unwrapped._env.task.get_termination = lambda physics: discount
    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
    assert (terminated, truncated) == flags


def test_dmc_reset_seed_is_deterministic():
    env = make_env("dmc:reacher-hard")
    a, b, c = (env.reset(seed=s)[0] for s in (5, 5, 6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_actions_rescaled_and_dict_observations_flattened():
    class DictObs(gym.Env):
        observation_space = gym.spaces.Dict(
            {"a": gym.spaces.Box(-1, 1, (2,), np.float64), "b": gym.spaces.Box(0, 5, (3,), np.float64)}
        )
        action_space = gym.spaces.Box(np.array([0.0, -2.0]), np.array([10.0, 2.0]), dtype=np.float64)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action):
            self.last_action = action
            return self.observation_space.sample(), 1.0, False, False, {}

    env_id = "rlbr-test/DictObs-v0"
    gym.register(env_id, entry_point=DictObs, max_episode_steps=10)
    try:
        env = make_env(env_id, bags="fixed:2")
    finally:
        del gym.registry[env_id]
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (5,) and env.observation_space.shape == (5,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    env.step(np.array([-1.0, 1.0]))
    assert np.allclose(env.unwrapped.last_action, [0.0, 2.0])


def test_non_finite_reward_is_refused():
    env = BaggedReward(Toy(nan_at=2), "dense")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.step(env.action_space.sample())
    with pytest.raises(RlbrError, match="environment Toy returned a non-finite reward nan at episode step 2"):
        env.step(env.action_space.sample())


def test_non_finite_observation_is_refused():
    class NanObs(Toy):
        def step(self, action):
            obs, *rest = super().step(action)
            return (np.full(2, np.inf if self.t == 3 else 0.0, np.float32), *rest)

    env = BaggedReward(NanObs(), "fixed:5")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.step(env.action_space.sample())
    with pytest.raises(RlbrError, match="environment NanObs returned a non-finite observation "
                                        "at episode step 2$"):
        env.step(env.action_space.sample())


@pytest.mark.parametrize(
    "env_id, problem",
    [
        ("Foo-v0", "unknown environment 'Foo-v0'"),
        ("CartPole-v1", "'CartPole-v1' has a Discrete(2) action space; rlbr needs continuous (Box) actions"),
        ("dmc:nodomain-run", "unknown DMC domain 'nodomain'; domains: acrobot, ball_in_cup"),
        ("dmc:cheetah-fly", "unknown DMC task 'fly' for domain 'cheetah'; tasks: run"),
        ("dmc:cheetah", "expected dmc:DOMAIN-TASK"),
        ("Hopper-v2", "'Hopper-v2' cannot be built here"),
    ],
)
@pytest.mark.filterwarnings("ignore:.*is out of date")
def test_bad_env_ids_are_refused(env_id, problem):
    with pytest.raises(RlbrError) as err:
        make_env(env_id)
    assert problem in str(err.value) and "\n" not in str(err.value)


def test_actions_without_finite_bounds_are_refused():
    class Unbounded(Toy):
        action_space = gym.spaces.Box(np.array([-1.0, -np.inf], np.float32),
                                      np.array([1.0, 2.0], np.float32))

    env_id = "rlbr-test/Unbounded-v0"
    gym.register(env_id, entry_point=Unbounded)
    try:
        with pytest.raises(RlbrError) as err:
            make_env(env_id)
    finally:
        del gym.registry[env_id]
    assert "has actions without finite bounds" in str(err.value) and "\n" not in str(err.value)


def test_bad_bag_spec_is_refused_before_the_env_is_built():
    with pytest.raises(RlbrError, match="unknown bag spec"):
        make_env("Foo-v0", bags="sometimes")


def test_envs_never_import_learners():
    forbidden = ("rlbr.agents", "rlbr.methods", "rlbr.train", "rlbr.experiments", "rlbr.cli")
    for path in pathlib.Path(rlbr.envs.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.startswith(forbidden) for n in names), (path.name, names)
