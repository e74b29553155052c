"""Make the five D4RL datasets of one MuJoCo env by training online SAC on it.

    python -m experiments.collect --env=hopper --size=200000

No D4RL download works on this machine, so the project makes its own data, following
D4RL's protocol on Gymnasium v5 (DESIGN.md section 4). SAC here is the project's own agent
with the naive 2-member ensemble critic (clipped double Q), beta = 0, trained on a growing
replay buffer. Then, each in the D4RL hdf5 layout under ``--out`` (default: the D4RL cache
folder, where ``experiments.train --env=hopper-medium`` looks):

  random         a randomly initialised policy (stochastic actions)
  expert         the trained policy (stochastic actions, as D4RL)
  medium         the first policy snapshot whose evaluation return reaches
                 ``--medium_fraction`` (1/3) of the final policy's evaluation return
  medium-replay  the replay buffer up to that snapshot (at most --size rows)
  medium-expert  medium followed by expert

Policy snapshots are taken at every evaluation; since the final return is only known at
the end, the medium policy is picked afterwards. The SAC state, the snapshots and the replay
buffer are checkpointed atomically in ``--work_dir``: re-running the same command continues
training where the last checkpoint left it, and keeps dataset files this same run already
wrote. Dataset files are written under a temporary name and renamed.

Cost on the project's 2-core CPU machine (measured, shared with other jobs): SAC with
256x256 nets runs at about 100-200 updates/s, so the default --train_steps=300000 (where
SAC usually reaches a Hopper return of 2000-3000) takes 30-50 minutes; rollouts for the
datasets run at about 4000 env steps/s.
"""

from __future__ import annotations

import collections
import hashlib
import json
import math
import sys
import time
from pathlib import Path

from absl import app, flags

from experiments.cli import run_reporting

ENVS = ("halfcheetah", "hopper", "walker2d")
KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")

FLAGS = flags.FLAGS
def define_flags() -> None:
    """Declared only when run as a program: the tests import this module's functions
    beside other programs that declare flags of the same names (--hidden, --seed)."""
    flags.DEFINE_enum("env", None, list(ENVS), "MuJoCo env whose five datasets to make")
    flags.DEFINE_integer("size", 1_000_000, "transitions per dataset (as D4RL); medium-expert "
                         "holds 2x, medium-replay the buffer up to the medium policy (at most "
                         "--size, its most recent rows)")
    flags.DEFINE_integer("train_steps", 300_000, "SAC env steps; after --warmup, one gradient "
                         "update per env step (x --utd)")
    flags.DEFINE_integer("seed", 0, "seed of the SAC run, the envs and the rollouts")
    flags.DEFINE_string("out", None, "dataset folder; default the D4RL cache "
                        "($D4RL_DATASET_DIR, else ~/.d4rl/datasets)")
    flags.DEFINE_string("work_dir", None, "SAC checkpoint (state, snapshots, replay buffer); "
                        "default <out>/collect-<env>-s<seed>")
    flags.DEFINE_bool("resume", True, "continue from the checkpoint in --work_dir and keep "
                      "dataset files this run already wrote (--noresume: start over)")
    flags.DEFINE_integer("stop_after", None, "stop training at this many env steps: checkpoint "
                         "and exit without datasets (re-run to continue)")
    # --- SAC
    flags.DEFINE_integer("num_envs", 1, "training envs stepped together; num_envs * utd "
                         "updates per batched step")
    flags.DEFINE_integer("utd", 1, "gradient updates per env step")
    flags.DEFINE_integer("warmup", 5000, "env steps of uniformly random actions before the first "
                         "update")
    flags.DEFINE_list("hidden", ["256", "256"], "critic hidden sizes")
    flags.DEFINE_list("actor_hidden", None, "actor hidden sizes (default: --hidden)")
    flags.DEFINE_integer("batch_size", 256, "SAC mini-batch size")
    flags.DEFINE_float("lr", 3e-4, "actor, critic and temperature learning rate (Adam)")
    flags.DEFINE_integer("policy_freq", 1, "critic updates per actor + temperature update")
    flags.DEFINE_float("gamma", 0.99, "discount")
    flags.DEFINE_float("tau", 5e-3, "Polyak rate of the target critic")
    # --- evaluation, snapshots, logging
    flags.DEFINE_integer("eval_every", 5000, "env steps between evaluations; each keeps a policy "
                         "snapshot (the medium candidates)")
    flags.DEFINE_integer("eval_episodes", 10, "episodes per evaluation (stochastic actions)")
    flags.DEFINE_integer("checkpoint_every", 20_000, "env steps between checkpoints")
    flags.DEFINE_integer("log_every", 5000, "env steps between progress lines")
    flags.DEFINE_integer("max_episode_steps", 1000, "time limit (D4RL: 1000, stored as timeouts)")
    # --- datasets
    flags.DEFINE_float("medium_fraction", 1 / 3, "medium = first snapshot whose evaluation "
                       "return reaches this fraction of the final one")
    flags.DEFINE_integer("collect_envs", 20, "envs stepped together while writing a dataset "
                         "(one batched policy call per step)")

CHECKPOINT = "sac.npz"
BATCH_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")
ROW_KEYS = BATCH_KEYS + ("timeouts",)


class UsageError(Exception):
    """Bad flags or an unusable checkpoint: one line, exit status 2."""


def fmt_secs(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def project_version() -> str:
    from importlib import metadata
    try:
        return metadata.version("mimoq-jax")
    except metadata.PackageNotFoundError:
        return "unknown"


# ------------------------------------------------------------------------------- envs
class BatchedEnvs:
    """``n`` Gymnasium envs stepped together from one (n, act) action array.

    ``obs`` always holds what to act on next: after an episode ends, the env is reset and
    its row is the new first observation. Episode ends follow D4RL: ``terminals`` = true
    termination, ``timeouts`` = the time limit without termination.
    """

    def __init__(self, gym_id: str, n: int, max_episode_steps: int, seed: int):
        import gymnasium as gym
        import numpy as np
        self.envs = [gym.make(gym_id, max_episode_steps=max_episode_steps) for _ in range(n)]
        space = self.envs[0].action_space
        if not (np.all(space.low == -1.0) and np.all(space.high == 1.0)):
            raise UsageError(f"{gym_id}: actions must lie in [-1, 1], got {space}")
        self.obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)]
                            ).astype(np.float32)
        self.ep_return = np.zeros(n)

    def step(self, actions, active=None) -> tuple[dict, list[float]]:
        """One step of every active env: ``(rows, returns of the episodes that ended)``.
        Rows of inactive envs are left zero."""
        import numpy as np
        n = len(self.envs)
        actions = np.asarray(actions, dtype=np.float32)
        rows = {"observations": self.obs.copy(), "actions": actions,
                "rewards": np.zeros(n, np.float32),
                "next_observations": np.zeros_like(self.obs),
                "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
        finished = []
        for i, env in enumerate(self.envs):
            if active is not None and not active[i]:
                continue
            obs, reward, terminated, truncated, _ = env.step(actions[i])
            rows["rewards"][i] = reward
            rows["next_observations"][i] = obs
            rows["terminals"][i] = terminated
            rows["timeouts"][i] = truncated and not terminated
            self.ep_return[i] += reward
            if terminated or truncated:
                finished.append(float(self.ep_return[i]))
                self.ep_return[i] = 0.0
                obs, _ = env.reset()
            self.obs[i] = obs
        return rows, finished

    def close(self) -> None:
        for env in self.envs:
            env.close()


class HostBuffer:
    """The replay buffer on the host, in insertion order (row ``t * num_envs + e`` is env
    ``e``'s step ``t``). It is what gets checkpointed and what medium-replay is cut from."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, arrays: dict | None = None):
        import numpy as np
        shapes = {"observations": (obs_dim,), "actions": (act_dim,), "rewards": (),
                  "next_observations": (obs_dim,), "terminals": (), "timeouts": ()}
        self.size = 0 if arrays is None else int(arrays["rewards"].shape[0])
        capacity = max(capacity, self.size)
        self.data = {}
        for k, shape in shapes.items():
            dtype = bool if k in ("terminals", "timeouts") else np.float32
            self.data[k] = np.zeros((capacity,) + shape, dtype)
            if arrays is not None:
                self.data[k][:self.size] = arrays[k]

    def add(self, rows: dict) -> None:
        n = rows["rewards"].shape[0]
        for k, v in self.data.items():
            v[self.size:self.size + n] = rows[k]
        self.size += n

    def arrays(self) -> dict:
        return {k: v[:self.size] for k, v in self.data.items()}

    def to_device(self) -> dict:
        """The batch keys at full capacity (zeros past ``size``), float32 device arrays."""
        import jax.numpy as jnp
        return {k: jnp.asarray(self.data[k], jnp.float32) for k in BATCH_KEYS}


# ------------------------------------------------------------------------ jitted parts
def make_functions(agent, n_updates: int, seed: int):
    """``(train_call, act)``, compiled once each (shapes fixed, sizes and counters traced)."""
    import jax
    import numpy as np

    from mimoq_jax.agent import reduce_metrics

    act_key = jax.random.PRNGKey(seed + 7919)
    batch_size = agent.config.batch_size

    def act(params, obs, counter):
        return agent.act(params, obs, jax.random.fold_in(act_key, counter))

    def insert(buf, rows, size):
        """``rows`` written into the device buffer at ``size``, in place (donated)."""
        return {k: jax.lax.dynamic_update_slice_in_dim(buf[k], rows[k], size, axis=0)
                for k in buf}

    def train(state, buf, filled, next_obs, counter):
        """``n_updates`` updates on batches drawn uniformly from rows ``[0, filled)``, then
        the new policy's actions for ``next_obs``. (Kept apart from ``insert``: reading the
        buffer in the computation that updates it makes XLA copy it whole each call.)"""

        def body(state, _):
            key, sample_key = jax.random.split(state.key)
            idx = jax.random.randint(sample_key, (batch_size,), 0, filled)
            return agent.update(state.replace(key=key), {k: v[idx] for k, v in buf.items()})

        state, infos = jax.lax.scan(body, state, None, length=n_updates)
        return state, act(state.actor_params, next_obs, counter), reduce_metrics(infos)

    insert = jax.jit(insert, donate_argnums=(0,))
    train = jax.jit(train)

    def train_call(state, buf, size, rows, next_obs, counter):
        """Insert ``rows`` at ``size``, update, act: ``(state, buf, actions, metrics)``."""
        buf = insert(buf, rows, size)
        filled = np.int32(size + rows["rewards"].shape[0])
        state, actions, metrics = train(state, buf, filled, next_obs, counter)
        return state, buf, actions, metrics

    return train_call, jax.jit(act)


class Policies:
    """Stochastic actions of any actor params, for rollouts and evaluation."""

    def __init__(self, act_fn, evaluator, eval_seed: int):
        self.act_fn, self.evaluator, self.eval_seed = act_fn, evaluator, eval_seed
        self.counter = 0
        self.num_evals = 0

    def act(self, params, obs):
        import numpy as np
        self.counter += 1
        return np.asarray(self.act_fn(params, obs, np.int32(self.counter)))

    def evaluate(self, params) -> float:
        import numpy as np
        self.num_evals += 1
        result = self.evaluator.run(lambda obs: self.act(params, obs),
                                    seed=self.eval_seed * 1000 + self.num_evals)
        return float(np.mean(result.returns))


# ------------------------------------------------------------------------- checkpoints
def stack_snapshots(template, snapshots: list[dict]):
    import jax
    import numpy as np
    if not snapshots:
        return jax.tree.map(lambda x: np.zeros((0,) + np.shape(x), np.asarray(x).dtype),
                            template)
    return jax.tree.map(lambda *xs: np.stack(xs), *[s["params"] for s in snapshots])


def save_run(path: Path, state, buffer: HostBuffer, snapshots: list[dict], info: dict) -> None:
    import jax

    from mimoq_jax.checkpoint import save_checkpoint
    tree = {"state": jax.device_get(state), "buffer": buffer.arrays(),
            "snapshots": stack_snapshots(jax.device_get(state.actor_params), snapshots)}
    extra = {**info, "buffer_size": buffer.size,
             "snapshots": [{"step": s["step"], "eval_return": s["eval_return"]}
                           for s in snapshots]}
    save_checkpoint(path, tree, extra)


def load_run(path: Path, state_template, obs_dim: int, act_dim: int):
    """``(state, buffer arrays, snapshots, extra)`` of a checkpoint written by save_run."""
    import jax
    import numpy as np

    from mimoq_jax.checkpoint import CheckpointError, load_checkpoint
    try:
        with np.load(path) as f:
            extra = json.loads(bytes(f["extra_json"]).decode())
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same one-line error
        raise CheckpointError(f"{path}: unreadable checkpoint ({e})") from None
    n, rows = len(extra["snapshots"]), extra["buffer_size"]
    dims = {"observations": (obs_dim,), "actions": (act_dim,), "rewards": (),
            "next_observations": (obs_dim,), "terminals": (), "timeouts": ()}
    template = {
        "state": state_template,
        "buffer": {k: np.zeros((rows,) + d, bool if k in ("terminals", "timeouts")
                               else np.float32) for k, d in dims.items()},
        "snapshots": jax.tree.map(lambda x: np.zeros((n,) + np.shape(x), np.asarray(x).dtype),
                                  state_template.actor_params),
    }
    tree, extra = load_checkpoint(path, template)
    snapshots = [{"step": s["step"], "eval_return": s["eval_return"],
                  "params": jax.tree.map(lambda x, i=i: x[i], tree["snapshots"])}
                 for i, s in enumerate(extra["snapshots"])]
    return tree["state"], tree["buffer"], snapshots, extra


# ----------------------------------------------------------------------------- training
def settings_from_flags(spec) -> dict:
    """What fixes the SAC run: a checkpoint is only resumed under the same settings."""
    hidden = [int(h) for h in FLAGS.hidden]
    actor_hidden = [int(h) for h in FLAGS.actor_hidden] if FLAGS.actor_hidden else hidden
    return {"env": spec.env, "env_id": spec.gym_id, "seed": FLAGS.seed,
            "num_envs": FLAGS.num_envs, "utd": FLAGS.utd, "warmup": FLAGS.warmup,
            "hidden": hidden, "actor_hidden": actor_hidden, "batch_size": FLAGS.batch_size,
            "lr": FLAGS.lr, "policy_freq": FLAGS.policy_freq, "gamma": FLAGS.gamma,
            "tau": FLAGS.tau, "max_episode_steps": FLAGS.max_episode_steps,
            "critic": "ensemble", "num_members": 2, "beta": 0.0}


def make_agent(settings: dict, obs_dim: int, act_dim: int):
    from mimoq_jax.agent import MIMOQ
    from mimoq_jax.config import Config
    cfg = Config(critic="ensemble", num_members=2, beta=0.0,
                 hidden_dims=tuple(settings["hidden"]),
                 actor_hidden_dims=tuple(settings["actor_hidden"]),
                 batch_size=settings["batch_size"], gamma=settings["gamma"],
                 tau=settings["tau"], actor_lr=settings["lr"], critic_lr=settings["lr"],
                 alpha_lr=settings["lr"], policy_freq=settings["policy_freq"],
                 argmin_backward=False)
    try:
        return MIMOQ(cfg, obs_dim, act_dim)
    except ValueError as e:
        raise UsageError(str(e)) from None


def train_sac(agent, settings, spec, work: Path, policies: Policies):
    """Train (or continue training) SAC. Returns ``(state, buffer, snapshots, done)``;
    ``done`` is False when ``--stop_after`` stopped it first."""
    import jax
    import numpy as np

    E = settings["num_envs"]
    steps_target = FLAGS.train_steps
    capacity = -(-steps_target // E) * E
    init_state = jax.jit(agent.init)(jax.random.PRNGKey(FLAGS.seed))
    ckpt = work / CHECKPOINT
    snapshots: list[dict] = []
    recent = collections.deque(maxlen=10)
    step = updates = 0
    elapsed = 0.0
    if FLAGS.resume and ckpt.exists():
        from mimoq_jax.checkpoint import CheckpointError
        try:
            state, arrays, snapshots, extra = load_run(ckpt, init_state, agent.obs_dim,
                                                       agent.act_dim)
        except CheckpointError as e:
            raise UsageError(f"{e}; remove it or pass --noresume to start over") from None
        if extra["settings"] != settings:
            diff = sorted(k for k in settings if extra["settings"].get(k) != settings[k])
            raise UsageError(f"{ckpt}: made with other settings ({', '.join(diff)}); use "
                             f"the same flags, another --work_dir, or --noresume")
        buffer = HostBuffer(agent.obs_dim, agent.act_dim, capacity, arrays)
        step, updates, elapsed = buffer.size, extra["updates"], extra["elapsed_s"]
        recent.extend(extra.get("recent_returns", []))
        # The envs restart from fresh episodes: the interrupted ones end here (time-out).
        last = slice(max(step - E, 0), step)
        buffer.data["timeouts"][last] |= ~buffer.data["terminals"][last]
        print(f"resumed from step {step} ({ckpt}, {len(snapshots)} snapshots)", flush=True)
    else:
        state = init_state
        buffer = HostBuffer(agent.obs_dim, agent.act_dim, capacity)
    if step >= steps_target:
        if step > steps_target:
            print(f"the checkpoint is at step {step} > --train_steps={steps_target}: "
                  f"using it as it is", flush=True)
        return state, buffer, snapshots, True

    stop_at = min(steps_target, FLAGS.stop_after) if FLAGS.stop_after else steps_target
    train_call, _ = make_functions(agent, E * settings["utd"], FLAGS.seed)
    envs = BatchedEnvs(spec.gym_id, E, settings["max_episode_steps"],
                       seed=FLAGS.seed * 100_003 + step)
    rng = np.random.default_rng([FLAGS.seed, step])
    print(f"SAC on {spec.gym_id}: {step} -> {stop_at} env steps, {E} env(s), warm-up "
          f"{settings['warmup']}, hidden {settings['hidden']}", flush=True)

    def save() -> None:
        info = {"settings": settings, "step": step, "updates": updates,
                "elapsed_s": elapsed + time.monotonic() - t_begin,
                "recent_returns": list(recent), "version": project_version()}
        save_run(ckpt, state, buffer, snapshots, info)

    device_buf = pending = metrics = None
    t_begin = t_start = t_log = time.monotonic()
    step_start, step_log, updates_log = step, step, updates
    while step < stop_at:
        if step >= settings["warmup"] and device_buf is None:
            device_buf = buffer.to_device()
            t_start, step_start = time.monotonic(), step  # the eta counts from the updates
        if step < settings["warmup"]:
            actions = rng.uniform(-1.0, 1.0, (E, agent.act_dim)).astype(np.float32)
        elif pending is not None:
            actions = pending
        else:
            actions = policies.act(state.actor_params, envs.obs)
        rows, finished = envs.step(actions)
        before = step
        buffer.add(rows)
        step += E
        recent.extend(finished)
        if device_buf is not None:
            state, device_buf, acts, metrics = train_call(
                state, device_buf, np.int32(before),
                {k: np.asarray(rows[k], np.float32) for k in BATCH_KEYS}, envs.obs,
                np.int32(step))
            pending = np.asarray(acts)
            updates += E * settings["utd"]
        if step // FLAGS.eval_every > before // FLAGS.eval_every or step >= steps_target:
            ret = policies.evaluate(state.actor_params)
            snapshots.append({"step": step, "eval_return": ret,
                              "params": jax.device_get(state.actor_params)})
        if step // FLAGS.log_every > before // FLAGS.log_every or step >= stop_at:
            now = time.monotonic()
            rate = (step - step_log) / max(now - t_log, 1e-9)
            upd_rate = (updates - updates_log) / max(now - t_log, 1e-9)
            overall = (step - step_start) / max(now - t_start, 1e-9)
            ep = f"{np.mean(recent):8.1f}" if recent else "       -"
            last_eval = (f"{snapshots[-1]['eval_return']:7.1f} @{snapshots[-1]['step']}"
                         if snapshots else "-")
            extra = ""
            if metrics is not None:
                m = jax.device_get(metrics)
                extra = (f"  alpha {float(m['alpha']):.3f}  critic_loss "
                         f"{float(m['critic_loss']):.3g}  q {float(m['q_mean']):.1f}")
            print(f"[train] step {step}/{steps_target}  {rate:6.0f} env steps/s  "
                  f"{upd_rate:5.0f} upd/s  episode return {ep}  eval {last_eval}{extra}  "
                  f"eta {fmt_secs((steps_target - step) / max(overall, 1e-9))}", flush=True)
            t_log, step_log, updates_log = now, step, updates
        if (step // FLAGS.checkpoint_every > before // FLAGS.checkpoint_every
                or step >= stop_at):
            save()
    envs.close()
    if step < steps_target:
        print(f"stopped at step {step} (--stop_after={FLAGS.stop_after}); checkpoint in "
              f"{ckpt}; re-run without --stop_after to continue", flush=True)
        return state, buffer, snapshots, False
    return state, buffer, snapshots, True


# ----------------------------------------------------------------------------- datasets
def rollout(policies: Policies, params, gym_id: str, size: int, num_envs: int,
            max_episode_steps: int, seed: int, label: str) -> dict:
    """``size`` transitions of ``params``'s stochastic policy, env by env in the file (each
    env's stream is contiguous; its last, cut-off episode ends in a time-out)."""
    import numpy as np
    n = max(1, min(num_envs, size // max_episode_steps))
    quota = np.array([size // n + (i < size % n) for i in range(n)])
    start = np.concatenate([[0], np.cumsum(quota)[:-1]])
    envs = BatchedEnvs(gym_id, n, max_episode_steps, seed)
    data = {"observations": np.zeros((size, envs.obs.shape[1]), np.float32),
            "actions": None, "rewards": np.zeros(size, np.float32),
            "next_observations": np.zeros((size, envs.obs.shape[1]), np.float32),
            "terminals": np.zeros(size, bool), "timeouts": np.zeros(size, bool)}
    count = np.zeros(n, np.int64)
    t0 = t_print = time.monotonic()
    while (count < quota).any():
        active = count < quota
        actions = policies.act(params, envs.obs)
        if data["actions"] is None:
            data["actions"] = np.zeros((size, actions.shape[1]), np.float32)
        rows, _ = envs.step(actions, active)
        where = start[active] + count[active]
        for k in ROW_KEYS:
            data[k][where] = rows[k][active]
        count[active] += 1
        now = time.monotonic()
        if now - t_print > 30:
            done = int(count.sum())
            rate = done / (now - t0)
            print(f"[collect {label}] {done}/{size} transitions  {rate:6.0f} steps/s  "
                  f"eta {fmt_secs((size - done) / max(rate, 1e-9))}", flush=True)
            t_print = now
    envs.close()
    last = start + quota - 1
    data["timeouts"][last] |= ~data["terminals"][last]
    return data


def replay_dataset(arrays: dict, upto: int, num_envs: int, cap: int) -> dict:
    """Buffer rows ``[0, upto)`` reordered env by env into contiguous episodes; each env's
    stream keeps at most ``ceil(cap / num_envs)`` of its most recent rows, from an episode
    start where one exists, and ends in a time-out unless it ends in a termination."""
    import numpy as np
    length = upto // num_envs
    keep = -(-cap // num_envs)
    ends = arrays["terminals"] | arrays["timeouts"]
    parts = []
    for e in range(num_envs):
        idx = np.arange(length) * num_envs + e
        if length > keep:
            first = length - keep
            starts = np.flatnonzero(ends[idx[:-1]]) + 1
            later = starts[starts >= first]
            idx = idx[later[0]:] if later.size else idx[first:]
        parts.append(idx)
    idx = np.concatenate(parts)
    out = {k: arrays[k][idx].copy() for k in ROW_KEYS}
    last = np.cumsum([len(p) for p in parts]) - 1
    out["timeouts"][last] |= ~out["terminals"][last]
    return out


def complete_returns(data: dict, max_episode_steps: int):
    """Returns of the episodes that ended by termination or by the full time limit (cut-off
    stream ends are left out). ``data`` must start at an episode start."""
    import numpy as np
    terminals = np.asarray(data["terminals"]) != 0
    ends = terminals | (np.asarray(data["timeouts"]) != 0)
    ends[-1] = True
    end_idx = np.flatnonzero(ends)
    starts = np.concatenate([[0], end_idx[:-1] + 1])
    returns = np.add.reduceat(np.asarray(data["rewards"], np.float64), starts)
    complete = terminals[end_idx] | (end_idx - starts + 1 >= max_episode_steps)
    return returns[complete]


def concat(a: dict, b: dict) -> dict:
    import numpy as np
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in ROW_KEYS}


def pick_medium(snapshots: list[dict], threshold: float) -> dict:
    """The snapshot before the final one whose evaluation return is closest to
    ``threshold`` (the earliest on a tie); the final one only if it is the only one.

    Not "the first to reach it": SAC's return can jump from below the threshold to twice
    it between two evaluations (seen on Hopper: 369 -> 970 for a threshold of 470), and the
    first snapshot past it is then far from a third of the expert."""
    earlier = snapshots[:-1] or snapshots
    return min(earlier, key=lambda s: abs(s["eval_return"] - threshold))


def make_datasets(agent, settings, spec, buffer: HostBuffer, snapshots, policies,
                  out: Path) -> list[dict]:
    import jax
    import numpy as np

    from mimoq_jax.data import d4rl_filename, load_d4rl, normalized_score, parse_env_name, write_d4rl

    env, size, max_t = spec.env, FLAGS.size, settings["max_episode_steps"]
    final = snapshots[-1]
    threshold = FLAGS.medium_fraction * final["eval_return"]
    medium = pick_medium(snapshots, threshold)
    if medium is final:
        print("warning: only the final snapshot exists; medium is the expert policy",
              flush=True)
    run_id = hashlib.sha1(json.dumps(
        {"settings": settings, "size": size, "final_step": final["step"],
         "medium_fraction": FLAGS.medium_fraction, "collect_envs": FLAGS.collect_envs,
         "medium_rule": "closest"},
        sort_keys=True).encode()).hexdigest()[:12]
    random_params = jax.jit(agent.init)(
        jax.random.PRNGKey(FLAGS.seed + 104_729)).actor_params
    random_eval = None
    common = {"env": env, "env_id": spec.gym_id, "seed": FLAGS.seed,
              "version": project_version(),
              "command": "python -m experiments.collect " + " ".join(sys.argv[1:]),
              "settings": settings, "train_steps": final["step"],
              "medium_fraction": FLAGS.medium_fraction, "medium_threshold": threshold,
              "medium_rule": "evaluation return closest to the threshold",
              "medium_step": medium["step"], "medium_eval_return": medium["eval_return"],
              "expert_step": final["step"], "expert_eval_return": final["eval_return"],
              "collect_id": run_id}
    made = {}
    rows = []
    seeds = {k: FLAGS.seed * 100_003 + 10_000 * (i + 1) for i, k in enumerate(KINDS)}

    def produce(kind: str, build, policy_step, eval_return):
        d_spec = parse_env_name(f"{env}-{kind}")
        path = out / d4rl_filename(d_spec)
        data = None
        if FLAGS.resume and path.exists():
            import h5py
            try:
                with h5py.File(path, "r") as f:
                    same = f.attrs.get("collect_id") == run_id
            except OSError:
                same = False
            if same:
                data = load_d4rl(path)
                print(f"{d_spec.name}: up to date ({path})", flush=True)
        if data is None:
            t0 = time.monotonic()
            data = build()
            rets = complete_returns(data, max_t)
            mean_ret = float(np.mean(rets)) if rets.size else float("nan")
            attrs = {**common, "dataset": kind, "d4rl_name": d_spec.d4rl_name,
                     "policy_step": policy_step, "evaluation_return": eval_return,
                     "normalized_score": normalized_score(env, np.asarray(eval_return)),
                     "dataset_return": mean_ret, "dataset_episodes": int(rets.size),
                     "dataset_normalized_score": normalized_score(env, mean_ret),
                     "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            write_d4rl(path, data, attrs)
            print(f"{d_spec.name}: wrote {data['rewards'].shape[0]} transitions, "
                  f"{rets.size} complete episodes, return {mean_ret:.1f} "
                  f"({time.monotonic() - t0:.0f}s) -> {path}", flush=True)
        made[kind] = data
        rets = complete_returns(data, max_t)
        mean_ret = float(np.mean(rets)) if rets.size else float("nan")
        rows.append({"name": d_spec.name, "rows": int(data["rewards"].shape[0]),
                     "episodes": int(rets.size), "return": mean_ret,
                     "score": float(normalized_score(env, mean_ret)),
                     "policy_step": policy_step, "path": str(path)})

    def collect(kind, params):
        return lambda: rollout(policies, params, spec.gym_id, size, FLAGS.collect_envs,
                               max_t, seeds[kind], f"{env}-{kind}")

    def random_eval_return():
        nonlocal random_eval
        if random_eval is None:
            random_eval = policies.evaluate(random_params)
        return random_eval

    produce("random", collect("random", random_params), 0, random_eval_return())
    produce("medium", collect("medium", medium["params"]), medium["step"],
            medium["eval_return"])
    produce("medium-replay",
            lambda: replay_dataset(buffer.arrays(), medium["step"], settings["num_envs"],
                                   size), medium["step"], medium["eval_return"])
    produce("expert", collect("expert", final["params"]), final["step"],
            final["eval_return"])
    produce("medium-expert", lambda: concat(made["medium"], made["expert"]),
            [medium["step"], final["step"]], [medium["eval_return"], final["eval_return"]])
    return rows


def print_table(rows: list[dict], threshold_line: str) -> None:
    print(threshold_line)
    print(f"{'dataset':<28}{'transitions':>12}{'episodes':>10}{'return':>10}"
          f"{'normalised':>12}  policy step")
    order = {f"{r['name']}": r for r in rows}
    for r in sorted(order.values(), key=lambda r: KINDS.index(r["name"].split("-", 1)[1])):
        step = r["policy_step"]
        step = "+".join(str(s) for s in step) if isinstance(step, list) else str(step)
        print(f"{r['name']:<28}{r['rows']:>12}{r['episodes']:>10}{r['return']:>10.1f}"
              f"{r['score']:>12.1f}  {step}")


def check_flags() -> None:
    if FLAGS.env is None:
        raise UsageError(f"--env is required (one of {', '.join(ENVS)})")
    for name in ("size", "train_steps", "num_envs", "utd", "eval_every", "eval_episodes",
                 "checkpoint_every", "log_every", "max_episode_steps", "collect_envs",
                 "batch_size"):
        if getattr(FLAGS, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(FLAGS, name)}")
    if FLAGS.warmup < 0:
        raise UsageError(f"--warmup must be >= 0, got {FLAGS.warmup}")
    if FLAGS.stop_after is not None and FLAGS.stop_after < 1:
        raise UsageError(f"--stop_after must be >= 1, got {FLAGS.stop_after}")
    if not 0 < FLAGS.medium_fraction < 1:
        raise UsageError(f"--medium_fraction must lie in (0, 1), got {FLAGS.medium_fraction}")
    try:
        [int(h) for h in FLAGS.hidden + (FLAGS.actor_hidden or [])]
    except ValueError:
        raise UsageError("--hidden / --actor_hidden: expected integers") from None


def main(argv):
    del argv
    from mimoq_jax.checkpoint import CheckpointError
    from mimoq_jax.data import DatasetError
    def body() -> None:
        check_flags()
        from mimoq_jax.data import d4rl_cache_dir, parse_env_name
        from mimoq_jax.evaluation import Evaluator
        spec = parse_env_name(f"{FLAGS.env}-random")
        out = Path(FLAGS.out).expanduser() if FLAGS.out else d4rl_cache_dir()
        work = (Path(FLAGS.work_dir).expanduser() if FLAGS.work_dir
                else out / f"collect-{spec.env}-s{FLAGS.seed}")
        work.mkdir(parents=True, exist_ok=True)
        settings = settings_from_flags(spec)
        agent = make_agent(settings, spec.obs_dim, spec.act_dim)
        _, act_fn = make_functions(agent, 1, FLAGS.seed)
        with Evaluator(spec.gym_id, 1, FLAGS.eval_episodes,
                       settings["max_episode_steps"]) as evaluator:
            policies = Policies(act_fn, evaluator, FLAGS.seed)
            t0 = time.monotonic()
            _, buffer, snapshots, done = train_sac(agent, settings, spec, work, policies)
            if not done:
                return
            print(f"training done ({fmt_secs(time.monotonic() - t0)} in this process); "
                  f"writing {len(KINDS)} datasets of {FLAGS.size} transitions to {out}",
                  flush=True)
            rows = make_datasets(agent, settings, spec, buffer, snapshots, policies, out)
        final = snapshots[-1]
        threshold = FLAGS.medium_fraction * final["eval_return"]
        medium = pick_medium(snapshots, threshold)
        print_table(rows, f"expert (step {final['step']}) evaluation return "
                          f"{final['eval_return']:.1f}; medium target {threshold:.1f}, closest "
                          f"snapshot at step {medium['step']} "
                          f"(evaluation return {medium['eval_return']:.1f})")

    run_reporting(body, (UsageError, DatasetError, CheckpointError, OSError),
                  FLAGS.verbosity,
                  "interrupted: re-run the same command to continue from the last checkpoint")


if __name__ == "__main__":
    define_flags()
    app.run(main)
