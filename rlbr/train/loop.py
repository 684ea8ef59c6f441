"""The training loop: the paper's Algorithm 1 with a pluggable reward-redistribution stage.

Collect a step, store the transition and the bags that closed; every `update_every` steps let the
method label new bags and train its reward model, then run a burst of agent updates in one jitted
call. Evaluate, log and checkpoint on their own cadences. The loop is deterministic given the seed:
every random draw comes from keys and generators that the checkpoint saves, and each episode starts
from a reset seeded by (seed, episode index), so a resumed run lands where an uninterrupted one does.
"""

from __future__ import annotations

import importlib.util
import io
import json
import math
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from rlbr.bags import BagSpec, parse_bag_reward, parse_bags
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.envs import make_env
from rlbr.errors import RlbrError
from rlbr.fileio import write_atomic
from rlbr.pytrees import restore_pytree
from rlbr.methods import get_method
from rlbr.methods.diagnostics import episode_redistribution
from rlbr.train import checkpoint
from rlbr.train.config import (TrainConfig, build_method, check_values, own_settings,
                               resumed_config)
from rlbr.train.rundir import (LOCK, RESTARTED, CsvLog, ScalarLog, device, git_sha, hold,
                               run_path, spec_record, start_over, write_json)

EVAL_COLUMNS = ["env_step", "return_mean", "return_std", "returns"]
LOOP_COUNTERS = ("step", "episode", "episode_start", "label_cursor", "bag_cursor", "last_eval")
"""The Trainer's counters that a checkpoint saves as they are."""


class Interrupted(Exception):
    """SIGTERM or SIGINT arrived; a checkpoint was written."""

    def __init__(self, signum: int, step: int):
        super().__init__(f"interrupted by signal {signum} at step {step}")
        self.signum, self.step = signum, step


def episode_seed(seed: int, stream: int, index: int) -> int:
    """A reset seed per (run seed, stream, episode): train episodes are stream 0, eval 1."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


def check_reward_norm(reward_norm: str, method: str) -> None:
    """--reward-norm maps per-step labels for SAC; refuse it for methods without them."""
    from rlbr.methods import METHODS

    if reward_norm != "none" and not get_method(method).normalisable:
        takers = ", ".join(name for name, m in METHODS.items() if m.normalisable)
        raise RlbrError(f"--reward-norm {reward_norm} applies to methods that train SAC on "
                        f"per-step labels ({takers}), not {method}")


def check_bag_reward(bag_reward: str, method: str) -> None:
    """Refuse a --bag-reward the method cannot read (Method.bag_rewards)."""
    aggregate = parse_bag_reward(bag_reward)
    accepted = get_method(method).bag_rewards
    if aggregate.kind not in accepted:
        names = ", ".join("discounted:G" if a == "discounted" else a for a in accepted)
        raise RlbrError(f"--bag-reward {aggregate.text}: {method} assumes a weighted sum of step "
                        f"rewards and cannot learn from it (it accepts {names})")


def validate(config: TrainConfig) -> BagSpec:
    """Refuse bad input before anything is created on disk; returns the parsed bag spec."""
    own_settings(get_method(config.method), config.method_settings)
    check_values(config)
    check_reward_norm(config.reward_norm, config.method)
    check_bag_reward(config.bag_reward, config.method)
    if config.wandb and importlib.util.find_spec("wandb") is None:
        raise RlbrError("--wandb needs the wandb package: pip install 'rlbr[wandb]'")
    spec = parse_bags(config.bags)
    make_env(config.env, bags=spec).close()  # unknown env ids, discrete actions
    return spec


class Trainer:
    def __init__(self, config: TrainConfig, directory: Path, spec: BagSpec | None = None):
        """`spec` is config.bags parsed, where the caller has parsed it already."""
        self.config, self.dir = config, directory
        c = config
        self.spec = parse_bags(c.bags) if spec is None else spec
        self.env = make_env(c.env, bags=self.spec, seed=c.seed, bag_reward=c.bag_reward)
        self.eval_envs = evaluation_envs(c.env, c.seed, c.eval_episodes)
        obs_dim = int(np.prod(self.env.observation_space.shape))
        act_dim = int(np.prod(self.env.action_space.shape))
        self.buffer = ReplayBuffer(min(c.buffer_size, c.steps), obs_dim, act_dim)
        self.mirror = DeviceMirror(self.buffer)
        self.method = build_method(c, obs_dim, act_dim, self.spec)
        self.start_steps = c.start_steps if self.method.random_warmup else 0
        self.method.attach(self.buffer)
        key = jax.random.PRNGKey(c.seed)
        self.key, agent_key = jax.random.split(key)
        self.agent = self.method.create_agent(agent_key)
        self.explore_rng = np.random.default_rng([c.seed, 3])
        self.act_dim = act_dim
        # Counters, all saved in checkpoints.
        self.step = 0
        self.episode = 0
        self.episode_start = 0
        self.label_cursor = 0  # absolute transitions before this were handed to method.label
        self.bag_cursor = 0  # bag ids before this were handed to method.label
        self.wall_before = 0.0  # wall time of earlier sessions of this run
        self.last_eval = math.nan
        self.metrics: dict[str, float] = {}
        self.stop_signal: int | None = None
        self.next_checkpoint_s = time.perf_counter() + 60 * c.checkpoint_minutes

        self.eval_log = CsvLog(directory / "eval.csv", EVAL_COLUMNS)
        self.train_log = CsvLog(directory / "train.csv",
                                ["env_step", "wall_s", "steps_per_s", *self.method.metric_names])

    # --- one session of the run ----------------------------------------------------------
    def run(self, resume: bool) -> dict:
        if resume and checkpoint.exists(self.dir):
            self.load_state_dict(*checkpoint.restore(self.dir, self.buffer.capacity))
            self.method.attach(self.buffer)
            self._replay_current_episode()
        else:
            self.obs, _ = self.env.reset(seed=episode_seed(self.config.seed, 0, 0))
        self.scalars = ScalarLog(self.dir, self.config, {"eval": self.eval_log, "train": self.train_log})
        self.session_start, self.session_step0 = time.perf_counter(), self.step
        self.next_checkpoint_s = self.session_start + 60 * self.config.checkpoint_minutes
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        progress = self._progress()
        try:
            while self.step < self.config.steps:
                self._env_step()
                progress.update(1)
                self._on_step_done(progress)
                if self.stop_signal is not None:
                    self.save_checkpoint()
                    raise Interrupted(self.stop_signal, self.step)
            # The checkpoint comes first: the extra evaluation at an off-cadence end is no row of
            # a longer run, so a run extended from this checkpoint cuts it off again.
            self.save_checkpoint()
            if self.step % self.config.eval_every != 0:
                self._evaluate(progress)
        except RlbrError as e:
            # The failing step was never stored: the run up to it is consistent and kept.
            self.save_checkpoint()
            write_json(self.dir / "summary.json", {"status": "failed", "error": str(e),
                                                   "env_step": self.step})
            raise
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            progress.close()
            self.scalars.close()
        summary = {"status": "finished", "env_step": self.step, "final_return": self.last_eval,
                   "random_return": float(np.mean(random_returns(self.eval_envs, self.config.seed))),
                   "wall_s": self.wall_s(), "method": self.config.method, "env": self.config.env,
                   "bags": self.config.bags, "seed": self.config.seed}
        write_json(self.dir / "summary.json", summary)
        return summary

    def _on_signal(self, signum, frame):
        self.stop_signal = signum

    def wall_s(self) -> float:
        return self.wall_before + time.perf_counter() - self.session_start

    # --- acting and storing ----------------------------------------------------------------
    def _env_step(self) -> None:
        if self.step < self.start_steps:
            action = self.explore_rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
        else:
            action, self.key = self.method.act(self.agent, self.obs, self.key)
        self._store(action, *self.env.step(action))

    def _store(self, action, next_obs, reward, terminated, truncated, info) -> None:
        b = self.buffer
        b.add(self.obs, action, next_obs, info["step_reward"], terminated, truncated,
              self.episode, info["episode_step"])
        for bag in info["bags"]:
            b.add_bag(self.episode_start + bag.start, self.episode_start + bag.end, bag.reward)
        b.mark_settled(self.episode_start + info["settled"])
        self.step += 1
        if terminated or truncated:
            self.episode += 1
            self.episode_start = b.total
            self.obs, _ = self.env.reset(seed=episode_seed(self.config.seed, 0, self.episode))
        else:
            self.obs = next_obs

    def _replay_current_episode(self) -> None:
        """Bring the env back to where the checkpoint was: reset it as the episode began and
        replay the episode's stored actions, checking that it retraces the stored observations."""
        self.obs, _ = self.env.reset(seed=episode_seed(self.config.seed, 0, self.episode))
        rows = self.buffer.rows(np.arange(self.episode_start, self.buffer.total))
        for row in rows:
            if not np.array_equal(self.obs, self.buffer.obs[row]):
                raise RlbrError(f"environment {self.config.env} did not retrace its stored episode "
                                "on resume (non-deterministic reset or step); cannot resume mid-episode")
            self.obs, *_ = self.env.step(self.buffer.action[row])

    # --- cadences --------------------------------------------------------------------------
    def _on_step_done(self, progress) -> None:
        c, step = self.config, self.step
        if step % c.update_every == 0 and step >= self.start_steps:
            self._update()
        if step % c.eval_every == 0:
            self._evaluate(progress)
        if step % c.log_every == 0:
            self._log_train()
        if step < c.steps and (step % c.checkpoint_steps == 0
                               or time.perf_counter() >= self.next_checkpoint_s):
            self.save_checkpoint()

    def _label(self) -> None:
        b = self.buffer
        bags = b.bags(max(self.bag_cursor, b.oldest_bag), b.bags_total)
        lo = max(self.label_cursor, b.oldest)
        self.method.receive(b, bags, lo, b.settled)
        self.bag_cursor, self.label_cursor = b.bags_total, b.settled

    def _update(self) -> None:
        c, b = self.config, self.buffer
        self._label()
        self.key, model_key = jax.random.split(self.key)
        model_metrics = self.method.update(b, model_key, self.step)
        if b.settled <= b.oldest:
            return
        self.mirror.sync(b)
        num_updates = int(round(c.update_every * c.updates_per_step))
        if num_updates == 0:
            return
        self.agent, agent_metrics = self.method.update_agent(self.agent, self.mirror, b, num_updates)
        self.metrics = {k: float(v) for k, v in {**agent_metrics, **model_metrics}.items()}

    def _evaluate(self, progress) -> None:
        returns = evaluate(self.method, self.agent, self.eval_envs, self.config.seed)
        self.last_eval = float(np.mean(returns))
        row = {"env_step": self.step, "return_mean": self.last_eval,
               "return_std": float(np.std(returns)), "returns": " ".join(f"{r:.6g}" for r in returns)}
        self.scalars.write("eval", self.eval_log.append(row))
        progress.set_postfix_str(f"eval {self.last_eval:.1f}")
        if self.config.no_progress:
            rate = (self.step - self.session_step0) / max(time.perf_counter() - self.session_start, 1e-9)
            eta = (self.config.steps - self.step) / max(rate, 1e-9)
            print(f"step {self.step}/{self.config.steps}  eval {self.last_eval:.1f} "
                  f"± {row['return_std']:.1f}  {rate:.0f} steps/s  ETA {eta / 60:.1f} min", flush=True)

    def _log_train(self) -> None:
        rate = (self.step - self.session_step0) / max(time.perf_counter() - self.session_start, 1e-9)
        self.scalars.write("train", self.train_log.append(
            {"env_step": self.step, "wall_s": self.wall_s(), "steps_per_s": rate, **self.metrics}))

    def _progress(self):
        from tqdm import tqdm

        return tqdm(total=self.config.steps, initial=self.step, disable=self.config.no_progress,
                    unit="step", dynamic_ncols=True, desc=f"{self.config.method} {self.config.env}")

    # --- checkpointing ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything of the run but its replay buffer (which saves itself): the agent's and
        the method's state, and under "loop" the loop's counters, keys and log sizes (JSON)."""
        loop = {name: getattr(self, name) for name in LOOP_COUNTERS}
        loop.update(key=np.asarray(self.key).tolist(), explore_rng=self.explore_rng.bit_generator.state,
                    wall_s=self.wall_s(), metrics=self.metrics,
                    eval_csv_size=self.eval_log.size(), train_csv_size=self.train_log.size())
        return {"agent": serialization.to_state_dict(jax.device_get(self.agent)),
                "method": jax.device_get(self.method.state_dict()),
                "bag_rates": self.method.bag_rates.state_dict(), "loop": loop}

    def load_state_dict(self, state: dict, buffer: ReplayBuffer) -> None:
        """Continue from `state` (as state_dict gives it) and `buffer`; on a mismatch with this
        run it raises RlbrError, and nothing of the trainer has changed."""
        where = f"checkpoint {self.dir / 'checkpoint'}"
        if (buffer.obs_dim, buffer.act_dim) != (self.buffer.obs_dim, self.buffer.act_dim):
            raise RlbrError(f"{where}: buffer shapes do not match this run's environment")
        agent = restore_models(self.agent, self.method, state, where)
        loop = state["loop"]
        self.agent = agent
        self.buffer, self.mirror = buffer, DeviceMirror(buffer)
        for name in LOOP_COUNTERS:
            setattr(self, name, loop[name])
        self.metrics = dict(loop["metrics"])
        self.wall_before = loop["wall_s"]
        self.key = jax.numpy.asarray(np.asarray(loop["key"], dtype=np.uint32))
        self.explore_rng.bit_generator.state = loop["explore_rng"]
        # The logs' rows after the checkpoint are written again by the resumed run (and
        # TensorBoard's events are rebuilt from these files when the session starts).
        self.eval_log.truncate(loop["eval_csv_size"])
        self.train_log.truncate(loop["train_csv_size"])

    def save_checkpoint(self) -> None:
        """The checkpoint, then the case-study data of its model (a diagnostic, not state)."""
        checkpoint.save(self.dir, self.state_dict(), self.buffer)
        self.next_checkpoint_s = time.perf_counter() + 60 * self.config.checkpoint_minutes
        redistribution = episode_redistribution(self.method, self.buffer)
        if redistribution is not None:
            data = io.BytesIO()
            np.savez(data, env_step=self.step, **redistribution)
            write_atomic(self.dir / "redistribution.npz", data.getvalue())


def restore_models(template, method, state: dict, where: str):
    """The agent of a checkpoint's `state` (as Trainer.state_dict gives it), restored into the
    shape of `template`, with the method's state (its reward model, its bag rates) loaded into
    `method`; RlbrError naming `where` on a mismatch, raised before `method` is touched when the
    agent does not match. For a resumed run and for a run loaded for use (rlbr.load_run)."""
    try:
        agent = restore_pytree(template, state["agent"])
    except (KeyError, ValueError, TypeError) as e:
        raise RlbrError(f"{where}: agent state does not match this run's agent ({e})") from None
    try:
        method.load_state_dict(state["method"])
    except (KeyError, ValueError, TypeError) as e:
        raise RlbrError(f"{where}: reward model state does not match this run's "
                        f"{method.name} ({e})") from None
    if "bag_rates" in state:  # absent from checkpoints written before --reward-norm existed
        method.bag_rates.load_state_dict(state["bag_rates"])
    return agent


def evaluate(method, agent, envs, seed: int) -> np.ndarray:
    """True returns of one deterministic episode per env, all envs stepped in lockstep so that
    the policy runs once per step on the whole batch. The same reset seeds every time: each
    evaluation scores the policy from the same start states."""
    obs = np.stack([env.reset(seed=episode_seed(seed, 1, i))[0] for i, env in enumerate(envs)])
    returns = np.zeros(len(envs))
    alive = np.ones(len(envs), dtype=bool)
    while alive.any():
        actions = method.act_deterministic(agent, obs)
        for i in np.flatnonzero(alive):
            obs[i], _, terminated, truncated, info = envs[i].step(actions[i])
            returns[i] += info["step_reward"]
            alive[i] = not (terminated or truncated)
    return returns


def evaluation_envs(env: str, seed: int, episodes: int, render_mode: str | None = None) -> list:
    """The envs `evaluate` steps, one per episode, on the true dense reward."""
    return [make_env(env, bags="dense", seed=seed + 42, render_mode=render_mode)
            for _ in range(episodes)]


class RandomPolicy:
    """Uniform actions over a Box space, asked for as `evaluate` asks a method."""

    def __init__(self, space, seed: int):
        self.space, self.rng = space, np.random.default_rng([seed, 7])

    def act_deterministic(self, agent, obs: np.ndarray) -> np.ndarray:
        shape = (len(obs), *self.space.shape)
        return self.rng.uniform(self.space.low, self.space.high, shape).astype(np.float32)


def random_returns(envs, seed: int) -> np.ndarray:
    """`evaluate` of a uniformly random policy (its own action stream): the random-policy score
    that `rlbr report --aggregate` normalises by. Evaluation resets every env with its own seed,
    so this changes no log."""
    return evaluate(RandomPolicy(envs[0].action_space, seed), None, envs, seed)


def train(config: TrainConfig) -> dict:
    """Run, resume or extend one training run; returns its summary.

    A resumed run continues from its checkpoint with the config of its spec.json: a field that
    differs (beyond those of config.NOT_RESULTS) is refused, and a larger --steps extends the run,
    which then ends where a run given that budget from the start ends. Without a checkpoint it
    starts over: its logs are cleared, and it says so."""
    spec = validate(config)
    directory = run_path(config.out, config.env, config.bags, config.method, config.seed)
    lock = hold(directory)  # RunInUse while another process trains this run
    try:
        return _train(config, spec, directory)
    finally:
        lock.close()


def _train(config: TrainConfig, spec: BagSpec, directory: Path) -> dict:
    """train() with the run directory's lock held."""
    spec_file, summary_file = directory / "spec.json", directory / "summary.json"
    extend = False
    if any(p.name != LOCK for p in directory.iterdir()):
        if not config.resume:
            raise RlbrError(f"run directory {directory} exists; pass --resume to continue it "
                            "or choose another --out")
        saved = json.loads(spec_file.read_text())["config"] if spec_file.exists() else None
        if saved is not None:
            config = resumed_config(config, saved)
        summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
        if summary.get("status") == "finished":
            if config.steps <= summary["env_step"]:
                return summary
            if not checkpoint.exists(directory):
                raise RlbrError(f"{directory} holds no checkpoint to extend the run from")
        extend = saved is not None and config.steps > saved["steps"]
        if not checkpoint.exists(directory):
            if saved is not None or any((directory / name).exists() for name in RESTARTED):
                print(f"rlbr: {directory} holds no checkpoint: the run starts over from step 0 "
                      "with fresh logs", file=sys.stderr, flush=True)
            start_over(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not spec_file.exists():
        write_json(spec_file, spec_record(config))
    elif extend:
        record = json.loads(spec_file.read_text())
        record.setdefault("extended", []).append(
            {"steps": [record["config"]["steps"], config.steps], "git_sha": git_sha()})
        record["config"]["steps"] = config.steps
        write_json(spec_file, record)
        summary_file.unlink(missing_ok=True)
    print(f"rlbr: {directory} on device {device()}", flush=True)
    return Trainer(config, directory, spec).run(resume=config.resume)
