"""Test helpers: small contaminated-v1 datasets written directly in the documented format."""
import json

import gymnasium as gym
import numpy as np

# Tests wait for a condition (a process's exit, a line, a file), never for a time. HANG_GUARD_S only ends a wait
# that never would (a hung run), so it is far above any test run's cost on a loaded 2-core machine.
HANG_GUARD_S = 1800


def rollout(env_id, steps, seed, policy=None):
    """Transitions of `policy` (default: uniform random) in a real gymnasium env."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    for _ in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32) if policy is None else policy(obs)
        obs2, r, term, trunc, _ = env.step(a)
        for k, v in zip(out, (obs, a, r, obs2, term, trunc)):
            out[k].append(v)
        obs = obs2
        if term or trunc:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    out["timeouts"][-1] = not out["terminals"][-1]
    dt = {"terminals": bool, "timeouts": bool}
    return {k: np.asarray(v, dtype=dt.get(k, np.float32)) for k, v in out.items()}


def write_dataset(path, env_id="Hopper-v5", n=600, expert_fraction=0.5, seed=0, ref=(-20.272305, 3234.3), **overrides):
    """A contaminated-v1 .npz of random rollouts; the first part is labelled 'expert'."""
    data = rollout(env_id, n, seed)
    data["is_expert"] = np.arange(n) < int(n * expert_fraction)
    meta = {"format": "contaminated-v1", "env_id": env_id, "ref_min_score": ref[0], "ref_max_score": ref[1],
            "setting": "test-random"}
    data["metadata"] = np.array(json.dumps(meta))
    data.update(overrides)
    np.savez_compressed(path, **data)
    return path
